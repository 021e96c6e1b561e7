"""One step's trajectory: the single builder both the validator and the executor use.

A step of the dual-arm robot is a list of phases (both arms in parallel: approach, touch,
lift, carry, ...). :func:`build_step` turns them, from one start configuration, into the
setpoint stream the control loop plays — the phases chained from each other's planned end,
the two arms and the torso merged the same way every time, timed by one
:class:`MotionTiming`. The validator collision-checks exactly this object
(:func:`drma_hw.motion.clearance.first_collision`) and the executor streams exactly it, so
what is checked is what runs.

Per phase (a :class:`PhaseSpec`):

- arms with a tool goal (``poses``) move by Algorithm 2 (:func:`plan_cartesian`, the
  improved attractor, ``orientation="axis"``); the torso is free, and an arm without a goal
  is held at its tool pose by the attractor while the torso turns;
- ``joints`` (e.g. an arm going home) move on the straight joint-space line
  (:func:`plan_joint_move`); together with an attractor motion they are merged joint by
  joint, the shorter part holding its end (both end at rest);
- ``pinned`` arms keep their joint angles (an idle arm at home stays in its home posture and
  swings with the torso instead of letting its joints drift to hold its tool pose);
- ``suction`` rides on every sample of the move; ``dwell_suction`` adds a hold of
  ``timing.dwell_s`` at the phase's end with new cup commands (seal / release).

The last phase's move ends with ``timing.settle_s`` of holding its last sample (inside the
same segment, so the supervisor is not re-seeded on a creeping arm).

The mapping from skills to phases (which arm goes where, when the cup switches) is agent
knowledge and lives in :mod:`drma_agents.validation`; this module only does the motion math.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass, field
from typing import Literal, Mapping

import numpy as np
from ruckig import RuckigError

from ..description import SIDES
from ..errors import PlanningError
from ..kinematics import RobotModel
from ..trajectory import JointTrajectory
from .limits import DEFAULT_PERIOD, plan_joint_move
from .planner import AttractorParams, plan_cartesian
from .timescale import TimeScaling

log = logging.getLogger(__name__)

SegmentKind = Literal["move", "dwell"]


class PhasePlanningError(PlanningError):
    """A phase of a step has no motion (the attractor did not converge); ``phase`` is its
    index, ``reason`` the planner's words."""

    def __init__(self, phase: int, label: str, reason: str) -> None:
        self.phase, self.label, self.reason = phase, label, reason
        super().__init__(f"the motion planner finds no motion to {label} ({reason})")


@dataclass(frozen=True)
class MotionTiming:
    """How a step's motions are timed: the seam where time scaling of the attractor plugs in.

    ``attractor`` None: the paper's parameters (:class:`AttractorParams`). ``period``: the
    control period every sample is spaced by (s). ``dwell_s``: hold at a touch pose after
    sealing / releasing (s). ``settle_s``: hold at the end of a step's last motion (s).
    ``scaling``: how each attractor path is timed (:class:`~drma_hw.motion.timescale.TimeScaling`:
    to a fraction of the joint limits, or the paper's clock); None: the robot description's
    ``[motion]``.
    """

    attractor: AttractorParams | None = None
    period: float = DEFAULT_PERIOD
    dwell_s: float = 0.3
    settle_s: float = 0.5
    scaling: TimeScaling | None = None

    def validate(self) -> None:
        for name in ("period", "dwell_s", "settle_s"):
            v = getattr(self, name)
            if not (isinstance(v, (int, float)) and np.isfinite(v) and v >= 0) or (name == "period" and v <= 0):
                raise PlanningError(f"motion timing {name} must be a {'positive' if name == 'period' else 'non-negative'} number, got {v!r}")
        if self.attractor is not None:
            self.attractor.validate()
        if self.scaling is not None:
            self.scaling.validate()


@dataclass(frozen=True)
class PhaseSpec:
    """One phase of a step, both arms at once (see the module docstring)."""

    label: str
    poses: Mapping[str, np.ndarray] = field(default_factory=dict)  # arm -> 4×4 world tool goal (attractor)
    joints: Mapping[int, float] = field(default_factory=dict)  # joint index -> target (rad), straight joint line
    pinned: tuple[str, ...] = ()  # arms whose joints stay put while the attractor moves the torso
    suction: tuple[bool, bool] = (False, False)  # cup commands during the move, SIDES order
    dwell_suction: tuple[bool, bool] | None = None  # hold timing.dwell_s after the move with these (None: no dwell)


@dataclass(frozen=True)
class Segment:
    """A stretch of the step the executor plays as one loop execution (it checks the cups'
    vacuum switches between two segments). ``phase``: index of the phase it belongs to."""

    phase: int
    kind: SegmentKind
    label: str
    trajectory: JointTrajectory


@dataclass(frozen=True)
class StepTrajectory:
    """What :func:`build_step` returns: the segments in order, from ``q_start``."""

    q_start: np.ndarray
    segments: tuple[Segment, ...]
    phases: tuple[PhaseSpec, ...] = field(repr=False)
    timing: MotionTiming = field(default_factory=MotionTiming)
    planning_s: float = 0.0  # wall time of the planners

    @property
    def q_final(self) -> np.ndarray:
        return self.segments[-1].trajectory.q[-1] if self.segments else self.q_start

    @property
    def duration(self) -> float:
        return sum(s.trajectory.duration for s in self.segments)

    def stream(self) -> JointTrajectory:
        """Every segment end to end: the setpoint stream of the whole step."""
        if not self.segments:
            return JointTrajectory.hold(self.q_start, self.timing.period, 0.0)
        return JointTrajectory.concatenate([s.trajectory for s in self.segments], label="step")

    def summary(self) -> dict:
        return {
            "segments": [{"phase": s.phase, "kind": s.kind, "label": s.label, "samples": len(s.trajectory)} for s in self.segments],
            "duration_s": round(self.duration, 4),
        }


def _with_suction(traj: JointTrajectory, suction: tuple[bool, bool]) -> JointTrajectory:
    s = np.repeat(np.array([suction], dtype=bool), len(traj), axis=0)
    return JointTrajectory(traj.dt, traj.q, traj.dq, s, traj.label, traj.meta)


def _pad(a: np.ndarray, n: int, rest: bool = False) -> np.ndarray:
    if len(a) >= n:
        return a.copy()
    tail = np.zeros((n - len(a), a.shape[1])) if rest else np.repeat(a[-1:], n - len(a), axis=0)
    return np.concatenate([a, tail])


def _merge(main: JointTrajectory, other: JointTrajectory, idx: np.ndarray, label: str) -> JointTrajectory:
    """``main`` with the joints ``idx`` taken from ``other``; the shorter one holds its last
    sample (both end at rest, so the pad is at rest and inside every limit)."""
    n = max(len(main), len(other))
    q = _pad(main.q, n)
    dq = _pad(main.dq if main.dq is not None else np.zeros_like(main.q), n, rest=True)
    q[:, idx] = _pad(other.q, n)[:, idx]
    dq[:, idx] = _pad(other.dq if other.dq is not None else np.zeros_like(other.q), n, rest=True)[:, idx]
    return JointTrajectory(main.dt, q, dq, None, label)


def phase_motion(robot: RobotModel, q0: np.ndarray, phase: PhaseSpec, timing: MotionTiming, index: int = 0) -> JointTrajectory:
    """The move of one phase from rest at ``q0`` (no suction, no dwell, no settle).

    Raises :class:`PhasePlanningError` when the attractor does not converge."""
    desc = robot.description
    period = timing.period
    q0 = np.asarray(q0, dtype=float)
    joint_idx = np.array(sorted(phase.joints), dtype=int)
    overlap = [s for s in phase.poses if np.isin(desc.chain_indices(s)[1:], joint_idx).any()]
    if overlap:
        raise PlanningError(f"phase {phase.label!r}: the {overlap[0]} arm has a tool goal and joint targets at once")
    parts: dict[str, JointTrajectory] = {}
    if phase.poses:
        plan = plan_cartesian(robot, q0, dict(phase.poses), timing.attractor, orientation="axis")
        if not plan.success:
            raise PhasePlanningError(index, phase.label, plan.reason)
        try:
            parts["cartesian"] = plan.trajectory(period, label=phase.label, timing=timing.scaling)
        except RuckigError as exc:  # ruckig refusing a limit-stage profile: this phase cannot be timed, a refusal, not a crash
            raise PhasePlanningError(index, phase.label, f"the limit stage cannot time the path ({str(exc).strip().splitlines()[0]})") from exc
    if len(joint_idx):
        goal = q0.copy()
        goal[joint_idx] = [phase.joints[int(j)] for j in joint_idx]
        parts["joints"] = plan_joint_move(desc, q0, goal, period, label=phase.label)
    if not parts:  # nothing moves in this phase: one sample (suction may still change)
        traj = JointTrajectory.hold(q0, period, 0.0, label=phase.label)
    elif len(parts) == 1:
        traj = next(iter(parts.values()))
    else:
        traj = _merge(parts["cartesian"], parts["joints"], joint_idx, phase.label)
    if phase.poses and phase.pinned:
        q, dq = traj.q.copy(), (traj.dq.copy() if traj.dq is not None else np.zeros_like(traj.q))
        for s in phase.pinned:
            idx = desc.arm_indices(s)
            q[:, idx] = q0[idx]
            dq[:, idx] = 0.0
        traj = JointTrajectory(traj.dt, q, dq, None, phase.label)
    return traj


def build_step(
    robot: RobotModel, q_start: np.ndarray, phases: list[PhaseSpec] | tuple[PhaseSpec, ...], timing: MotionTiming | None = None, *, first_phase: int = 0
) -> StepTrajectory:
    """Build the whole step from ``q_start``: each phase planned from the planned end of the
    previous one (see the module docstring). ``first_phase``: start at that phase (the
    executor re-planning the rest of a step from where the robot is); segment ``phase``
    indices stay those of ``phases``.

    Raises :class:`PhasePlanningError` when a phase cannot be planned."""
    import time

    timing = timing or MotionTiming()
    timing.validate()
    t0 = time.perf_counter()
    q = np.array(q_start, dtype=float)
    segments: list[Segment] = []
    last = len(phases) - 1
    for k in range(first_phase, len(phases)):
        phase = phases[k]
        traj = phase_motion(robot, q, phase, timing, k)
        if k == last and timing.settle_s > 0:
            hold = JointTrajectory.hold(traj.q[-1], traj.dt, timing.settle_s, label="settle")
            traj = JointTrajectory.concatenate([traj, hold], label=phase.label)
        segments.append(Segment(k, "move", phase.label, _with_suction(traj, phase.suction)))
        q = traj.q[-1]
        if phase.dwell_suction is not None:
            hold = JointTrajectory.hold(q, timing.period, timing.dwell_s, dict(zip(SIDES, phase.dwell_suction)), f"{phase.label}: dwell")
            segments.append(Segment(k, "dwell", f"{phase.label}: dwell", hold))
    return StepTrajectory(np.array(q_start, dtype=float), tuple(segments), tuple(phases), timing, time.perf_counter() - t0)


__all__ = ["MotionTiming", "PhasePlanningError", "PhaseSpec", "Segment", "StepTrajectory", "build_step", "phase_motion"]
