"""Validation feedback (paper §2.4, Table 1): format → task–capability → safety.

1. **Format** — the reply parses, has the keywords, one action per arm, for this round
   (:func:`drma_agents.parse.parse_plan`).
2. **Task–capability** — skill preconditions, the object/location exists, it is in the
   agent's workspace and the task lets that arm handle it (:func:`drma_agents.skills.check_step`);
   then an inverse-kinematics solution inside the joint limits for every key pose of the skill
   (above the object, at grasp height, above the target, at place height), suction cup
   pointing down, torso held still.
3. **Safety** — arm–arm and arm–object (and table, torso, self) collisions at every key
   configuration of both arms (phases run in parallel) and along the motion between them
   (one injected :data:`MotionCheck`; the default samples the straight joint-space segment,
   the motion layer's own planner can be plugged in instead).

The first stage that fails gives the verdict; its sentence is prompt element 5. A plan that
passes comes with its :class:`Keyframes` — the only thing the motion layer is given.
"""

from __future__ import annotations

import time
import zlib
from dataclasses import dataclass, field
from typing import Any, Callable

import numpy as np

from drma_hw.collision import CollisionChecker, CollisionReport, Obstacle
from drma_hw.description import SIDES, RobotDescription
from drma_hw.kinematics import RobotModel, build_model, solve_ik, tool_poses
from drma_hw.scene import SceneLayout

from .parse import FormatError, parse_plan
from .skills import Failure, Skill, StepPlan, check_step, place_slots
from .world import AGENT_OF, HOME, WorldState, free_slot

APPROACH = 0.10  # m above an object top / a place pose: where approach and lift start and end
TOOL_DOWN = np.diag([1.0, -1.0, -1.0])  # tool z axis along −world z (yaw about the cup is free)

#: ``check(q_from, q_to, collides) -> reason or None``: is the motion between two key
#: configurations free? ``collides(q)`` returns the collision report at a configuration
#: (objects and ignores already set for this segment). The reason completes the sentence
#: "on the way to <phase>, ...".
MotionCheck = Callable[[np.ndarray, np.ndarray, Callable[[np.ndarray], CollisionReport]], str | None]
#: Builds a :data:`MotionCheck` for a robot model (what :class:`SceneKinematics` is given).
MotionCheckFactory = Callable[[RobotModel], MotionCheck]


def straight_joint_motion(samples: int = 8) -> MotionCheck:
    """Motion check along the straight joint-space segment (both arms move in lockstep), at
    ``samples`` interior points. A stand-in until the executing planner is injected."""

    def check(q_from: np.ndarray, q_to: np.ndarray, collides: Callable[[np.ndarray], CollisionReport]) -> str | None:
        for s in np.linspace(0.0, 1.0, samples + 2)[1:-1]:
            report = collides((1 - s) * q_from + s * q_to)
            if report.colliding:
                return f"the robot would be in {_pairs(report)}"
        return None

    return check


def attractor_motion_check(robot: RobotModel, params: Any = None, stride: int = 20) -> MotionCheck:
    """Motion check along the path the executor will take: Algorithm 2 (improved attractor,
    :func:`drma_hw.motion.plan_cartesian`) from one key configuration to the tool poses of the
    next for an arm going to a pose, and the straight joint-space line for an arm going home
    (the executor's ``plan_joint_move``), merged joint by joint as the executor merges them.
    Every ``stride``-th sample and the last are checked; a path that does not converge fails."""
    from drma_hw.motion import plan_cartesian

    data = robot.create_data()
    desc = robot.description
    torso = desc.index(desc.torso_joint)

    def check(q_from: np.ndarray, q_to: np.ndarray, collides: Callable[[np.ndarray], CollisionReport]) -> str | None:
        moving = [s for s in SIDES if not np.allclose(q_from[desc.arm_indices(s)], q_to[desc.arm_indices(s)], atol=1e-6)]
        if not moving:
            return None
        homing = [s for s in moving if np.allclose(q_to[desc.arm_indices(s)], desc.home[desc.arm_indices(s)], atol=1e-9)]
        cartesian = [s for s in moving if s not in homing]
        path = q_from[None, :]
        if cartesian:
            poses = tool_poses(robot, data, q_to)
            plan = plan_cartesian(robot, q_from, {s: poses[s] for s in cartesian}, params, orientation="axis")
            if not plan.success:
                return f"the motion planner finds no motion that gets there ({plan.reason})"
            path = plan.q
        if homing:
            n = max(len(path), 2 * stride)
            u = np.linspace(0.0, 1.0, n)
            path = path[np.round(u * (len(path) - 1)).astype(int)].copy()
            joints = [j for s in homing for j in desc.arm_indices(s)]
            if not cartesian:  # nothing else moves the torso: it goes straight to its target too
                joints.append(torso)
            path[:, joints] = (1 - u)[:, None] * q_from[joints] + u[:, None] * q_to[joints]
        for q in list(path[::stride]) + [path[-1]]:
            report = collides(q)
            if report.colliding:
                return f"the robot would be in {_pairs(report)}"
        return None

    return check


@dataclass
class Waypoint:
    """One key pose of one arm: label for feedback, tool position (None: home posture)."""

    label: str
    xyz: tuple[float, float, float] | None
    contact: str | None = None  # object the cup touches here (grasp/place height)
    attached: str | None = None  # object carried under the cup here


@dataclass
class Keyframes:
    """A validated step as motion targets: the combined 15-vector of every phase (both arms in
    parallel) from the current configuration on, and what each phase is."""

    q_start: np.ndarray
    configs: list[np.ndarray]
    labels: list[str]
    waypoints: dict[str, list[Waypoint]] = field(default_factory=dict)

    @property
    def q_final(self) -> np.ndarray:
        return self.configs[-1] if self.configs else self.q_start

    def as_dict(self) -> dict[str, Any]:
        return {"labels": self.labels, "configs": [c.round(5).tolist() for c in self.configs]}


@dataclass
class Verdict:
    """Outcome of validating one plan."""

    ok: bool
    plan: StepPlan | None
    failure: Failure | None = None
    keyframes: Keyframes | None = None
    elapsed_s: float = 0.0

    def as_dict(self) -> dict[str, Any]:
        return {
            "ok": self.ok, "plan": self.plan.as_dict() if self.plan else None,
            "stage": self.failure.stage if self.failure else None, "reason": self.failure.reason if self.failure else None,
            "keyframes": self.keyframes.as_dict() if self.keyframes else None, "elapsed_s": round(self.elapsed_s, 4),
        }


class SceneKinematics:
    """IK and collision queries of the robot in one scene (objects as obstacles)."""

    def __init__(
        self,
        desc: RobotDescription,
        layout: SceneLayout,
        *,
        approach: float = APPROACH,
        margin: float = 0.005,
        ik_seeds: int = 6,
        motion_check: MotionCheckFactory | None = None,
    ) -> None:
        self.desc = desc
        self.layout = layout
        self.approach = approach
        self.ik_seeds = ik_seeds
        self.robot = build_model(desc)
        self.data = self.robot.create_data()
        obstacles = [Obstacle(o.name, o.shape, o.size, _pose(o.position)) for o in layout.objects]
        self.checker = CollisionChecker(self.robot, obstacles, margin=margin)
        self.motion_check = motion_check(self.robot) if motion_check is not None else straight_joint_motion()

    # ------------------------------------------------------------------ key poses
    def waypoints(self, layout: SceneLayout, state: WorldState, plan: StepPlan) -> dict[str, list[Waypoint]]:
        """Key poses of each arm's skill (tool positions, world frame)."""
        slots = place_slots(layout, state, plan)
        out: dict[str, list[Waypoint]] = {}
        for side in SIDES:
            act, arm = plan.action(side), state.arm(side)
            wps: list[Waypoint] = []
            if act.skill is Skill.GRASP:
                o = state.obj(act.target)
                top = o.position[2] + layout.object(o.name).height / 2
                wps = [Waypoint(f"above {o.name}", (o.position[0], o.position[1], top + self.approach)),
                       Waypoint(f"at {o.name} (grasp)", (o.position[0], o.position[1], top), contact=o.name),
                       Waypoint(f"lifting {o.name}", (o.position[0], o.position[1], top + self.approach), attached=o.name)]
            elif act.skill is Skill.MOVE_TO:
                loc = layout.location(act.target)
                if arm.holding:
                    slot = free_slot(layout, state, act.target, arm.holding, side) or loc.center
                    h = layout.object(arm.holding).height
                    z = loc.center[2] + h + self.approach
                else:
                    slot, z = loc.center, loc.center[2] + self.approach
                wps = [Waypoint(f"above {act.target}", (slot[0], slot[1], z), attached=arm.holding)]
            elif act.skill is Skill.PLACE:
                slot = slots[side]
                h = layout.object(arm.holding).height
                bottom_z = slot[2] - h / 2
                wps = [Waypoint(f"placing {arm.holding} in {arm.at}", (slot[0], slot[1], bottom_z + h), contact=arm.holding, attached=arm.holding),
                       Waypoint(f"above {arm.at}", (slot[0], slot[1], bottom_z + h + self.approach))]
            elif act.skill is Skill.RESET:
                wps = [Waypoint("home posture", None)]
            out[side] = wps
        return out

    def solve(self, side: str, wps: list[Waypoint], q: np.ndarray) -> tuple[list[np.ndarray], Failure | None]:
        """Joint configurations reaching each waypoint in turn, or the first one that has none."""
        configs = []
        idx = self.desc.arm_indices(side)
        for k, wp in enumerate(wps):
            if wp.xyz is None:
                qn = q.copy()
                qn[idx] = self.desc.home[idx]
            else:
                T = np.eye(4)
                T[:3, :3] = TOOL_DOWN
                T[:3, 3] = wp.xyz
                # Seeded from the query itself (not Python's per-process hash): same plan, same
                # IK restarts, so a replay reproduces every verdict.
                rng = np.random.default_rng(zlib.crc32(f"{side}|{k}|{wp.xyz[0]:.4f}|{wp.xyz[1]:.4f}|{wp.xyz[2]:.4f}".encode()))
                res = solve_ik(self.robot, self.data, side, T, q, orientation="axis", lock_torso=True, seeds=self.ik_seeds, rng=rng)
                if not res.success:
                    x, y, z = wp.xyz
                    return configs, Failure(
                        "capability",
                        f"{AGENT_OF[side]} cannot reach the pose {wp.label} at ({x:.2f}, {y:.2f}, {z:.2f}) m with the suction cup "
                        f"pointing down: no inverse-kinematics solution inside the joint limits (closest {res.position_error * 100:.1f} cm away).",
                        side,
                    )
                qn = res.q
            configs.append(qn)
            q = qn
        return configs, None

    def _collides_factory(self, state: WorldState, phase: dict[str, Waypoint | None], prev: dict[str, Waypoint | None],
                          placed: dict[str, tuple[float, float, float]] | None = None):
        """``collides(q)`` with objects posed and contacts ignored for one phase. ``placed``:
        objects released earlier in this step, at the centre where they were set down."""
        ignore: set[tuple[str, str]] = set()
        attached: dict[str, str] = {}
        for side in SIDES:
            for wp in (phase[side], prev[side]):
                if wp is None:
                    continue
                for name in (wp.contact, wp.attached):
                    if name:
                        ignore |= {(f"{side}_link_7", name), (f"{side}_link_6", name)}
                if wp.contact:
                    # The cup capsule's round end overhangs the tip by its radius; at a contact
                    # pose that overhang is where the object is, not the table.
                    ignore.add((f"{side}_link_7", "table"))
            if phase[side] is not None and phase[side].attached:
                attached[side] = phase[side].attached
        rest = {o.name: o.position for o in state.objects}
        rest.update(placed or {})

        def collides(q: np.ndarray) -> CollisionReport:
            poses = tool_poses(self.robot, self.data, q) if attached else {}
            for o in state.objects:
                pos = rest[o.name]
                for side, name in attached.items():
                    if name == o.name:
                        tip = poses[side][:3, 3]
                        pos = (tip[0], tip[1], tip[2] - self.layout.object(name).height / 2)
                self.checker.set_object_pose(o.name, _pose(pos))
            return self.checker.check(q, ignore)

        return collides

    def keyframes(self, layout: SceneLayout, state: WorldState, plan: StepPlan, q: np.ndarray) -> tuple[Keyframes | None, Failure | None]:
        """Key configurations of a step that passed the symbolic checks, or the IK/safety failure."""
        wps = self.waypoints(layout, state, plan)
        per_side: dict[str, list[np.ndarray]] = {}
        for side in SIDES:
            configs, fail = self.solve(side, wps[side], q)
            if fail:
                return None, fail
            per_side[side] = configs
        n = max(1, max(len(c) for c in per_side.values()))
        combined, labels = [], []
        prev_wp: dict[str, Waypoint | None] = {s: None for s in SIDES}
        placed: dict[str, tuple[float, float, float]] = {}  # released in this step: where it now rests
        q_prev = q
        for k in range(n):
            qk = q.copy()
            phase_wp: dict[str, Waypoint | None] = {}
            words = []
            for side in SIDES:
                cs = per_side[side]
                idx = self.desc.arm_indices(side)
                if cs:
                    qk[idx] = cs[min(k, len(cs) - 1)][idx]
                    wp = wps[side][min(k, len(cs) - 1)]
                else:
                    wp = Waypoint("holding still", None, attached=state.arm(side).holding)
                phase_wp[side] = wp
                words.append(f"{AGENT_OF[side]} {wp.label}")
            label = " while ".join(words)
            collides = self._collides_factory(state, phase_wp, prev_wp, placed)
            report = collides(qk)
            if report.colliding:
                return None, Failure("safety", f"unsafe plan: with {label}, the robot would be in {_pairs(report)}.")
            reason = self.motion_check(q_prev, qk, collides)
            if reason:
                return None, Failure("safety", f"unsafe plan: on the way to {label}, {reason}.")
            combined.append(qk)
            labels.append(label)
            for wp in phase_wp.values():
                if wp is not None and wp.xyz is not None and wp.contact and wp.contact == wp.attached:
                    # Released at this pose: from the next phase on the object stands under the
                    # cup's last position, not where the step started from.
                    h = self.layout.object(wp.contact).height
                    placed[wp.contact] = (wp.xyz[0], wp.xyz[1], wp.xyz[2] - h / 2)
            prev_wp = phase_wp
            q_prev = qk
        return Keyframes(q, combined, labels, wps), None


def _pose(xyz: tuple[float, float, float]) -> np.ndarray:
    T = np.eye(4)
    T[:3, 3] = xyz
    return T


def _pairs(report: CollisionReport) -> str:
    pairs = ", ".join(f"{a}–{b}" for a, b in report.colliding[:4])
    return f"collision ({', '.join(report.groups)}): {pairs}"


class Validator:
    """Runs the three stages in order for one scene."""

    def __init__(self, layout: SceneLayout, kinematics: SceneKinematics | None) -> None:
        self.layout = layout
        self.kinematics = kinematics  # None: symbolic stages only (search sanity checks, fast replays)

    def validate(self, plan_fields: dict[str, Any] | None, round_no: int, state: WorldState, q: np.ndarray) -> Verdict:
        """Validate the plan fields of a parsed reply."""
        t0 = time.perf_counter()
        try:
            plan = parse_plan(plan_fields, round_no)
        except FormatError as exc:
            return Verdict(False, None, Failure("format", str(exc)), elapsed_s=time.perf_counter() - t0)
        verdict = self.validate_plan(plan, state, q)
        verdict.elapsed_s = time.perf_counter() - t0
        return verdict

    def validate_plan(self, plan: StepPlan, state: WorldState, q: np.ndarray) -> Verdict:
        """Task–capability and safety stages of an already well-formed plan."""
        t0 = time.perf_counter()
        fails = check_step(self.layout, state, plan)
        if fails:
            return Verdict(False, plan, Failure("capability", " ".join(f.reason for f in fails[:3]), fails[0].side), elapsed_s=time.perf_counter() - t0)
        if self.kinematics is None:
            return Verdict(True, plan, None, Keyframes(q, [], []), elapsed_s=time.perf_counter() - t0)
        keyframes, fail = self.kinematics.keyframes(self.layout, state, plan, q)
        if fail:
            return Verdict(False, plan, fail, elapsed_s=time.perf_counter() - t0)
        return Verdict(True, plan, None, keyframes, elapsed_s=time.perf_counter() - t0)


__all__ = ["Validator", "Verdict", "Keyframes", "SceneKinematics", "MotionCheck", "MotionCheckFactory", "straight_joint_motion",
           "attractor_motion_check", "HOME"]
