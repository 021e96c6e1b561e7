"""Executing validated steps on a physical backend: the twin, emulated drives or the robot.

:class:`PhysicalEnvironment` implements the runner's :class:`~drma_agents.environment.Environment`
protocol on a :class:`drma_hw.backend.Backend` behind the shared control loop. A step's
:class:`~drma_agents.validation.Keyframes` become motions exactly as the validator checked
them: each phase is planned with the improved attractor (:func:`drma_hw.motion.plan_cartesian`,
``orientation="axis"``) from the *measured* configuration to the tool poses of the phase's
key configuration, timed by the ruckig limit stage and streamed by the loop through the
safety supervisor; an arm going home (``Reset``) moves by :func:`drma_hw.motion.plan_joint_move`.
Suction rides on the trajectory: on during the descent to a grasp pose (``contact`` without
``attached``) and a dwell to seal, off at a place pose (``contact == attached``) with a dwell
to let the part settle.

A phase the planner cannot plan at execution, or a motion the loop does not complete
(refused setpoint, drive fault, Ctrl-C), ends the step as failed with the reason — never a
silent fallback. Without validation (the no-feedback ablation, ``keyframes is None``) the
environment's own safety layer (a second :class:`Validator`) decides first, as the
symbolic environment does.

This module imports ``drma_hw`` only (dependency direction ``drma_agents → drma_hw ←
drma_sim``): what the scene looks like and whether the task is done come in as injected
callables (the twin's physics in simulation). Without a scene observer (a real robot with
no perception) object positions follow the skill model and what each cup holds comes from
its vacuum switch.
"""

from __future__ import annotations

import dataclasses
import logging
import time
from dataclasses import dataclass, field
from typing import Any, Callable

import numpy as np

from drma_hw.backend import Backend, Lifecycle
from drma_hw.description import SIDES, RobotDescription
from drma_hw.errors import DrmaError
from drma_hw.kinematics import build_model, tool_poses
from drma_hw.loop import ControlLoop, ExecutionResult
from drma_hw.scene import SceneLayout
from drma_hw.trajectory import JointTrajectory

from .environment import StepOutcome
from .skills import StepPlan, apply_step
from .validation import Keyframes, Validator, Waypoint
from .world import HOME, Observation, WorldState, goal_reached, initial_state, locate, state_from_observation

log = logging.getLogger(__name__)

#: ``observe_scene() -> Observation`` with object centres and held objects (``q`` and
#: ``arms_at`` are filled in by the environment from the backend and its own record).
SceneObserver = Callable[[], Observation]
#: ``progress(kind, fields)``: events for a progress display (``phase``, ``motion``, ``step``, ``homing``).
ProgressSink = Callable[[str, dict[str, Any]], None]


@dataclass(frozen=True)
class ExecutionSettings:
    """How validated steps become motions."""

    params: Any = None  # drma_hw.motion.AttractorParams; None: the paper's defaults
    dwell_s: float = 0.3  # s held at a touch pose after sealing / releasing
    progress_every_s: float = 5.0  # s of motion between two ``motion`` progress events
    home_tolerance: float = 0.02  # rad: an arm this close to home counts as home
    settle_s: float = 0.5  # s holding the end of a step's last motion (see _run_keyframes)


@dataclass
class MotionRecord:
    """One motion that ran: what was planned and what the loop reported."""

    round: int
    label: str
    trajectory: JointTrajectory
    result: ExecutionResult
    planning_s: float  # wall time of the motion planner for this motion
    t_start: float  # s of motion time before this one (for plots)

    def summary(self) -> dict[str, Any]:
        return {"round": self.round, "label": self.label, "duration_s": self.trajectory.duration, "planning_s": round(self.planning_s, 4),
                "status": self.result.status, "clamped_ticks": self.result.clamped_ticks, "clamp_notes": list(self.result.clamp_notes),
                "fault": None if self.result.fault is None else f"{self.result.fault.code}: {self.result.fault.message}",
                "final_error_rad": self.result.final_error, "loop": self.result.stats.summary()}


class StepFailed(DrmaError):
    """A step could not be executed (planner or loop), with the reason for the agents."""


class ExecutionAborted(DrmaError):
    """The loop stopped the robot (Ctrl-C, refused setpoint, drive fault): the backend is no
    longer enabled, so the run ends here instead of planning the next round."""


@dataclass
class PhysicalEnvironment:
    """The runner's environment on a real or simulated backend (see the module docstring).

    ``backend`` must be enabled (ACTIVE) and ``loop`` built on it. ``success_check`` says
    whether the task is done (the twin's physics predicate); without one the skill model's
    goal on the tracked state decides.
    """

    layout: SceneLayout
    desc: RobotDescription
    backend: Backend
    loop: ControlLoop
    safety: Validator
    observe_scene: SceneObserver | None = None
    success_check: Callable[[], bool] | None = None
    settings: ExecutionSettings = field(default_factory=ExecutionSettings)
    progress: ProgressSink | None = None
    motions: list[MotionRecord] = field(default_factory=list)
    refused: list[tuple[StepPlan, str]] = field(default_factory=list)
    round: int = 0  # the runner's round, set by the caller (labels the motion records)
    samples: list[tuple[float, np.ndarray, np.ndarray]] = field(default_factory=list, repr=False)  # (t, q measured, q setpoint) per tick

    def __post_init__(self) -> None:
        self.robot = build_model(self.desc)
        self._data = self.robot.create_data()
        self.state: WorldState = initial_state(self.layout)  # the skill model's view (arms' `at`, objects without perception)
        self._suction = {s: False for s in SIDES}
        self.motion_time_s = 0.0
        self.execute_wall_s = 0.0
        self.planning_wall_s = 0.0

    # ------------------------------------------------------------------ protocol
    def observe(self) -> Observation:
        q = self.backend.read().q.copy()
        if self.observe_scene is not None:
            obs = self.observe_scene()
            objects, holding = dict(obs.objects), dict(obs.holding)
            # A held object is reported where it was picked up, as the skill model (and the
            # symbolic world) keeps it: the validator moves an *attached* object under the cup
            # itself, but in the phase after a release it poses the object at its recorded
            # position — the measured one (right under the lifting cup) would be a phantom
            # collision with the arm's own links.
            for side, name in holding.items():
                if name is not None and name in objects:
                    objects[name] = self.state.obj(name).position
        else:
            objects = {o.name: o.position for o in self.state.objects}
            vac = self.backend.read().vacuum_ok
            holding = {s: (self.state.arm(s).holding if vac.get(s, False) else None) for s in SIDES}
        return Observation(objects=objects, holding=holding, q=q, arms_at={a.side: a.at for a in self.state.arms})

    def success(self) -> bool:
        if self.success_check is not None:
            return bool(self.success_check())
        return goal_reached(self.layout, self.state)

    def execute(self, plan: StepPlan, keyframes: Keyframes | None) -> StepOutcome:
        """Run one step; refused or failed steps say why."""
        t0 = time.perf_counter()
        try:
            before = self.state_now()
            if keyframes is None:  # unvalidated (no-feedback ablation): the safety layer decides
                verdict = self.safety.validate_plan(plan, before, self.backend.read().q.copy())
                if not verdict.ok:
                    reason = str(verdict.failure)
                    self.refused.append((plan, reason))
                    self._emit("step", ok=False, reason=f"refused by the safety layer: {reason}")
                    return StepOutcome(False, f"refused by the safety layer: {reason}", time.perf_counter() - t0)
                keyframes = verdict.keyframes
            motion0 = self.motion_time_s
            try:
                self._run_keyframes(keyframes, {a.side for a in before.arms if a.at == HOME})
            except StepFailed as exc:
                self._track_after_failure(before)
                self._emit("step", ok=False, reason=str(exc))
                return StepOutcome(False, str(exc), time.perf_counter() - t0)
            self.state = apply_step(self.layout, before, plan)
            self._emit("step", ok=True, reason="", motion_s=self.motion_time_s - motion0)
            return StepOutcome(True, "", time.perf_counter() - t0)
        finally:
            self.execute_wall_s += time.perf_counter() - t0

    # ------------------------------------------------------------------ motions
    def go_home(self, label: str = "homing") -> None:
        """Joint move from the measured configuration to home, cups off (before a run)."""
        q = self._measured()
        if np.all(np.abs(q - self.desc.home) <= 1e-4):
            return
        from drma_hw.motion import plan_joint_move

        t0 = time.perf_counter()
        traj = plan_joint_move(self.desc, q, self.desc.home, self.loop.period, label=label)
        if self.settings.settle_s > 0:
            # 4× the step settle: the emulated drives power up 0.15 rad off home and the torso
            # (lowest acceleration limit, whole upper body on it) takes longest to come to rest
            hold = JointTrajectory.hold(traj.q[-1], traj.dt, 4 * self.settings.settle_s, label="settle")
            traj = JointTrajectory.concatenate([traj, hold], label=label)
        traj = self._with_suction(traj, {s: False for s in SIDES})
        self._emit("homing", duration_s=traj.duration)
        self._play(traj, label, time.perf_counter() - t0)

    def state_now(self) -> WorldState:
        """The symbolic state the current observation implies (arms' ``at`` from the record)."""
        return state_from_observation(self.layout, self.observe(), self.state)

    def _run_keyframes(self, kf: Keyframes, at_home: set[str]) -> None:
        at_home = set(at_home)
        q_prev_cfg = kf.q_start
        for k, (q_to, label) in enumerate(zip(kf.configs, kf.labels)):
            wps = {s: (kf.waypoints.get(s) or []) for s in SIDES}
            phase = {s: (wps[s][min(k, len(wps[s]) - 1)] if wps[s] else None) for s in SIDES}
            moving = [s for s in SIDES if not np.allclose(q_prev_cfg[self.desc.arm_indices(s)], q_to[self.desc.arm_indices(s)], atol=1e-6)]
            self._emit("phase", index=k + 1, phases=len(kf.configs), label=label)
            t0 = time.perf_counter()
            traj = self._phase_trajectory(q_to, moving, phase, label, at_home)
            if k == len(kf.configs) - 1 and self.settings.settle_s > 0:
                # Hold the last sample a while inside the same stream (no re-seeding of the
                # supervisor on a still-moving arm): the loop stops streaming once the joints
                # are within its settle tolerance, still creeping; a scene's "arms home" and
                # "object at rest" predicates want them still.
                hold = JointTrajectory.hold(traj.q[-1], traj.dt, self.settings.settle_s, traj.suction_at(len(traj) - 1), "settle")
                traj = JointTrajectory.concatenate([traj, hold], label=label)
            self._play(traj, label, time.perf_counter() - t0)
            self._touch(phase, label)
            q_prev_cfg = q_to

    def _phase_trajectory(self, q_to: np.ndarray, moving: list[str], phase: dict[str, Waypoint | None], label: str,
                          at_home: set[str]) -> JointTrajectory:
        """One phase as a trajectory from the measured configuration.

        Arms with a Cartesian goal follow the attractor plan; an arm going home follows a joint
        move; an arm at home that has nothing to do keeps its joints where they are — the
        attractor would hold its *tool pose* and let the joints drift when the shared torso
        turns under it, so it would no longer be at home. When every arm is (going) home the
        torso goes home too. ``at_home`` is updated."""
        from drma_hw.motion import plan_cartesian, plan_joint_move

        period = self.loop.period
        q0 = self._measured()
        homing = [s for s in moving if phase[s] is not None and phase[s].xyz is None]
        cartesian = [s for s in moving if s not in homing]
        resting = [s for s in SIDES if s not in moving and s in at_home and (phase[s] is None or phase[s].xyz is None)]
        at_home.difference_update(cartesian)
        at_home.update(homing)
        parts: dict[str, JointTrajectory] = {}
        if cartesian:
            poses = tool_poses(self.robot, self._data, q_to)
            plan = plan_cartesian(self.robot, q0, {s: poses[s] for s in cartesian}, self.settings.params, orientation="axis")
            if not plan.success:
                raise StepFailed(f"the motion planner found no motion to {label} from the measured configuration ({plan.reason})")
            parts["cartesian"] = plan.trajectory(period, label=label)
        if homing:
            goal = q0.copy()
            for s in homing:
                goal[self.desc.arm_indices(s)] = q_to[self.desc.arm_indices(s)]
            if not cartesian:
                torso = self.desc.index(self.desc.torso_joint)
                goal[torso] = self.desc.home[torso]
            parts["home"] = plan_joint_move(self.desc, q0, goal, period, label=label)
        if not parts:  # nothing moves in this phase: hold (suction may still change)
            traj = JointTrajectory.hold(q0, period, 0.0, label=label)
        elif len(parts) == 1:
            traj = next(iter(parts.values()))
        else:
            traj = _merge(parts["cartesian"], parts["home"], np.concatenate([self.desc.arm_indices(s) for s in homing]), label)
        if cartesian and resting:
            q, dq = traj.q.copy(), (traj.dq.copy() if traj.dq is not None else np.zeros_like(traj.q))
            for s in resting:
                idx = self.desc.arm_indices(s)
                q[:, idx] = q0[idx]
                dq[:, idx] = 0.0
            traj = JointTrajectory(traj.dt, q, dq, None, label)
        # Suction during the move into this phase's pose: on when descending to a grasp (the cup
        # seals at contact), as before otherwise.
        for s in SIDES:
            wp = phase[s]
            if wp is not None and wp.contact and not wp.attached:
                self._suction[s] = True
        return self._with_suction(traj, self._suction)

    def _measured(self) -> np.ndarray:
        """The measured configuration once the previous motion's last feedback is in: on a bus
        the drives answer the final SYNC after the loop has stopped reading, and a plan that
        starts from the stale value would start a step away from where the supervisor is
        seeded (measured: 1e-4 rad on the torso after homing, clamped twice)."""
        time.sleep(2 * self.loop.period)
        return self.backend.read().q.copy()

    def _touch(self, phase: dict[str, Waypoint | None], label: str) -> None:
        """At grasp poses dwell with vacuum on (seal); at place poses switch it off and dwell."""
        grasps = []
        dwell = False
        for s in SIDES:
            wp = phase[s]
            if wp is None or not wp.contact:
                continue
            if wp.attached == wp.contact:
                self._suction[s] = False
            else:
                grasps.append((s, wp.contact))
            dwell = True
        if dwell:
            q = self._measured()
            hold = JointTrajectory.hold(q, self.loop.period, self.settings.dwell_s, dict(self._suction), "seal/release")
            self._play(hold, f"{label}: dwell", 0.0)
        # The vacuum switch is the only word on whether the part is held: a cup that did not
        # seal must not lift and carry "nothing" as if the grasp had worked.
        vac = self.backend.read().vacuum_ok
        missed = [(s, name) for s, name in grasps if not vac.get(s, False)]
        if missed:
            for s, _ in missed:
                self._suction[s] = False
            # valves off now (through the loop, one sample), not whenever the next motion starts
            self._play(JointTrajectory.hold(self._measured(), self.loop.period, 0.0, dict(self._suction), "vacuum off"), f"{label}: vacuum off", 0.0)
            raise StepFailed(" and ".join(f"the {s} suction cup did not seal on {name} (no vacuum after {self.settings.dwell_s:.1f} s)"
                                          for s, name in missed))

    def _with_suction(self, traj: JointTrajectory, suction: dict[str, bool]) -> JointTrajectory:
        s = np.repeat(np.array([[bool(suction[side]) for side in SIDES]]), len(traj), axis=0)
        return JointTrajectory(traj.dt, traj.q, traj.dq, s, traj.label, traj.meta)

    def _play(self, traj: JointTrajectory, label: str, planning_s: float) -> None:
        self.planning_wall_s += planning_s
        t_start = self.motion_time_s
        every = max(1, int(round(self.settings.progress_every_s / traj.dt)))
        n = len(traj)
        samples = self.samples
        dt = traj.dt

        def on_tick(tick: int, state, verdict) -> None:
            samples.append((t_start + tick * dt, state.q.copy(), verdict.q.copy() if verdict.q is not None else state.q.copy()))
            if tick % every == 0 and tick:
                self._emit("motion", label=label, t_s=min(tick, n - 1) * dt, duration_s=traj.duration)

        traj = _rebase(traj, self.backend.read().q)
        result = self.loop.execute(traj, on_tick=on_tick)
        self.motion_time_s += result.stats.ticks * dt
        self.motions.append(MotionRecord(self.round, label, traj, result, planning_s, t_start))
        if not result.ok:
            why = result.stop_reason or (f"{result.fault.code}: {result.fault.message}" if result.fault else result.status)
            if self.backend.lifecycle != Lifecycle.ACTIVE:
                raise ExecutionAborted(f"the motion to {label} was stopped ({result.status}: {why}); the robot is stopped and its drives "
                                       f"are {self.backend.lifecycle.value} — check it, then start a new run")
            raise StepFailed(f"the motion to {label} did not complete ({result.status}: {why})")

    def _track_after_failure(self, before: WorldState) -> None:
        """After a step broke off mid-way, where is each arm? Home if at the home posture,
        else above the location under its cup (or where it was)."""
        q = self.backend.read().q
        poses = tool_poses(self.robot, self._data, q)
        arms = []
        for a in before.arms:
            idx = self.desc.arm_indices(a.side)
            if np.all(np.abs(q[idx] - self.desc.home[idx]) <= self.settings.home_tolerance):
                at = HOME
            else:
                x, y = poses[a.side][:3, 3][:2]
                at = locate(self.layout, float(x), float(y)) or a.at
            arms.append(dataclasses.replace(a, at=at))
        self.state = dataclasses.replace(before, arms=tuple(arms))

    def _emit(self, kind: str, **fields: Any) -> None:
        if self.progress is not None:
            self.progress(kind, {"round": self.round, **fields})

    # ------------------------------------------------------------------ figures
    def safety_violations(self) -> dict[str, int]:
        """Supervisor interventions over the run: clamped ticks, refused setpoints, faults."""
        clamped = sum(m.result.clamped_ticks for m in self.motions)
        faults = sum(1 for m in self.motions if m.result.fault is not None and m.result.fault.source != "supervisor")
        refused = sum(1 for m in self.motions if m.result.fault is not None and m.result.fault.source == "supervisor")
        return {"clamped_ticks": clamped, "refused_setpoints": refused, "faults": faults, "total": clamped + refused + faults}


REBASE_S = 0.5  # s over which a trajectory's start is blended onto the measured position
REBASE_MAX = 0.005  # rad: larger gaps are not blended (the loop refuses a start 0.02 rad off)


def _rebase(traj: JointTrajectory, q_now: np.ndarray) -> JointTrajectory:
    """Blend the start of ``traj`` onto ``q_now`` when they differ by a hair.

    A motion is planned from a reading taken before it is streamed; meanwhile the drives
    settle a little further (1e-4 rad on the torso on the emulated bus), and the supervisor,
    seeded from the newer reading, would have to clamp the first setpoints. The offset fades
    out with a smoothstep over ``REBASE_S`` (acceleration ~ 6·gap/REBASE_S², negligible)."""
    gap = np.asarray(q_now, dtype=float) - traj.q[0]
    if not np.any(np.abs(gap) > 1e-9) or np.any(np.abs(gap) > REBASE_MAX):
        return traj
    n = min(len(traj), max(2, int(round(REBASE_S / traj.dt))))
    s = np.linspace(0.0, 1.0, n)
    w = np.ones(len(traj))
    w[:n] = 1.0 - (3 * s**2 - 2 * s**3)
    w[n:] = 0.0
    q = traj.q + w[:, None] * gap[None, :]
    return JointTrajectory(traj.dt, q, traj.dq, traj.suction, traj.label, traj.meta)


def _merge(main: JointTrajectory, other: JointTrajectory, idx: np.ndarray, label: str) -> JointTrajectory:
    """``main`` with the joints ``idx`` taken from ``other``; the shorter one holds its last
    sample (both end at rest, so the pad is at rest and inside every limit)."""
    n = max(len(main), len(other))
    q = _pad(main.q, n)
    dq = _pad(main.dq if main.dq is not None else np.zeros_like(main.q), n, rest=True)
    q[:, idx] = _pad(other.q, n)[:, idx]
    dq[:, idx] = _pad(other.dq if other.dq is not None else np.zeros_like(other.q), n, rest=True)[:, idx]
    return JointTrajectory(main.dt, q, dq, None, label)


def _pad(a: np.ndarray, n: int, rest: bool = False) -> np.ndarray:
    if len(a) >= n:
        return a.copy()
    tail = np.zeros((n - len(a), a.shape[1])) if rest else np.repeat(a[-1:], n - len(a), axis=0)
    return np.concatenate([a, tail])
