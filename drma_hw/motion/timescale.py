"""Time scaling of a planned joint path: the same path, timed so the robot moves as fast as
a chosen fraction of its limits allows.

The improved attractor with the paper's gains (α = 4, β = 0.25) is strongly over-damped: its
tools reach most of the way in a few seconds, then creep towards the goal on the slow pole
(0.27 s⁻¹) for another fifteen; the paper grasp takes 21.9 s with the fastest joint at
0.16 rad/s, 13 % of its velocity limit. Scaling time uniformly keeps that profile exactly
but cannot shorten the creep by much before the start (an acceleration step) breaks the
acceleration limit (measured: the grasp 1.41× faster at most, 15.5 s, 14.7× the time-optimal
bound).

So :func:`time_scale_path` keeps the *path* (every output sample lies on the planned joint
path, to interpolation error) and replaces the *time law* along it: the path parameter (arc
length with each joint divided by its velocity limit) follows a jerk-limited rest-to-rest
profile from ruckig — a smooth rise, a bounded peak, a smooth fall, no sudden changes, which
is what the paper's constraint term is for — and the profile is then stretched uniformly in
time (velocity ∝ 1/k, acceleration ∝ 1/k², jerk ∝ 1/k³) by exactly the factor at which the
tightest joint reaches ``speed`` × its velocity or acceleration limit or the jerk fraction
× its jerk limit, whichever comes first. The jerk fraction is chosen per path
(:func:`time_scale_path_adapted`): the least in [``speed × jerk_ratio``, ``speed``] that keeps
the motion within ``jerk_slack`` of its duration at ``speed`` — short moves are mostly jerk
ramps and get more, long ones barely gain from it and keep the gentle one. The result is meant
for the limit stage (:func:`~drma_hw.motion.limits.limit_trajectory`), which then only tracks
it (``speed`` ≤ its 0.85 headroom: no further stretching; its ruckig targets are the spline's
own states, so it follows the reference exactly up to the full jerk fraction).

Why hand-written: ruckig times a path's *parameter*, not a multi-joint path; TOPP-RA (toppra)
does the latter time-optimally but without a jerk limit, and its bang-bang acceleration is
exactly what a nursing robot should not do. It is used as the reference bound instead
(:func:`time_optimal_duration`). Measured and dropped (docs/motion.md, "Path-dependent time
laws"): TOPP-RA's own timing at the fractions smoothed by moving averages of s(t) (the path
kept, the jerk bounded) — 1.52–1.87× the bound on the bottles-1 moves where this law gives
1.35–1.49 at the same jerk; a reparameterisation of the path by its per-joint velocity demand
(a path-dependent speed limit under the 1-D profile) — slower, its changing density is jerk;
a jerk-limited TOPP by sequential LPs (b = ṡ², the jerk linearised at the last b) — 0.2 s per
LP, several per path, and stuck at the rest ends. On these short, curved moves the jerk, not the
speed limit, is what binds (a third of it is the path's curvature, 3 q″ ṡ s̈), and among 1-D
profiles the fixed-point limits below are already the fastest (a grid search over the three
1-D limits found none shorter).

``TimeScaling`` is what callers pass around (``drma_hw.motion.step.MotionTiming.scaling``): ``"limits"`` (this module) or ``"paper"`` (the
planner's own time, the paper's gains: the reference of the paper's comparison).
"""

from __future__ import annotations

import logging
import math
from dataclasses import dataclass
from typing import Literal

import numpy as np
from ruckig import InputParameter, Result, Ruckig, RuckigError, Trajectory
from scipy.interpolate import CubicSpline

from ..description import RobotDescription
from ..errors import PlanningError
from ..trajectory import JointTrajectory
from .limits import DEFAULT_PERIOD, SCALE_HEADROOM, limit_trajectory

TimingMode = Literal["limits", "paper"]
TIMING_MODES: tuple[str, ...] = ("limits", "paper")
MAX_SPEED = SCALE_HEADROOM  # above this the limit stage would stretch the path again
DEFAULT_JERK_SLACK = 0.05  # the calibration file's default; see TimeScaling
MAX_JERK_SLACK = 1.0
TRACKING_MARGIN = 0.99  # timed_trajectory aims 1 % under the fractions (see there)
_KNOTS = 400  # resampled knots of the path curve (the planner's samples cluster at the goal)
_ITERATIONS = 4  # fixed-point passes adjusting the 1-D limits to the path (then one exact stretch)
_JERK_BISECTIONS = 4  # resolution of the per-path jerk fraction: (speed − floor) / 16


@dataclass(frozen=True)
class TimeScaling:
    """How planned paths are timed.

    ``mode``: ``"limits"`` — the time scaling of this module, the tightest joint at ``speed``
    × its velocity/acceleration/jerk limit; ``"paper"`` — the planner's own timing (the
    paper's gains), only slowed where it would exceed the limits.
    ``speed``: fraction of the velocity and acceleration limits, 0 < speed ≤ 0.85 (the limit
    stage keeps the rest as headroom for ruckig). ``jerk_ratio``: the least jerk fraction is
    ``speed × jerk_ratio``, 0 < jerk_ratio ≤ 1; ``jerk_slack`` ≥ 0: a path is timed with a
    higher one (up to ``speed``) where the least would make it more than ``1 + jerk_slack``
    times as long as at ``speed`` (:func:`time_scale_path_adapted`; 0: always the least). Why
    not simply ``speed``: a time-optimal jerk-limited profile spends most of its rise and fall
    at the jerk limit, so the jerk fraction is the RMS jerk of the motion; long moves barely
    get faster with more of it, short ones do.
    """

    mode: TimingMode = "limits"
    speed: float = 0.85
    jerk_ratio: float = 0.3
    jerk_slack: float = DEFAULT_JERK_SLACK

    def validate(self) -> "TimeScaling":
        """Return self, or raise :class:`PlanningError` naming the bad field."""
        if self.mode not in TIMING_MODES:
            raise PlanningError(f"timing must be one of {', '.join(TIMING_MODES)}, got {self.mode!r}")
        if not (isinstance(self.speed, (int, float)) and math.isfinite(self.speed) and 0 < self.speed <= MAX_SPEED):
            raise PlanningError(f"speed must be a fraction of the joint limits in (0, {MAX_SPEED}], got {self.speed!r}")
        if not (isinstance(self.jerk_ratio, (int, float)) and math.isfinite(self.jerk_ratio) and 0 < self.jerk_ratio <= 1):
            raise PlanningError(f"jerk_ratio must be in (0, 1], got {self.jerk_ratio!r}")
        if not (isinstance(self.jerk_slack, (int, float)) and math.isfinite(self.jerk_slack) and 0 <= self.jerk_slack <= MAX_JERK_SLACK):
            raise PlanningError(f"jerk_slack must be in [0, {MAX_JERK_SLACK}] (a fraction of the motion's duration), got {self.jerk_slack!r}")
        return self

    @property
    def jerk(self) -> float:
        """The least fraction of the jerk limit a path is timed with."""
        return self.speed * self.jerk_ratio

    @staticmethod
    def of(desc: RobotDescription) -> "TimeScaling":
        """The timing the calibration file's ``[motion]`` table asks for."""
        m = desc.motion
        # the file's timing is a str; validate() refuses one that is not one of the modes
        return TimeScaling(m.timing, m.speed, m.jerk_ratio, m.jerk_slack).validate()  # type: ignore[arg-type]  # (see above)

    def as_dict(self) -> dict:
        """The fields as a transcript records them."""
        return {"timing": self.mode, "speed": self.speed, "jerk_ratio": self.jerk_ratio, "jerk_slack": self.jerk_slack}


@dataclass(frozen=True)
class TimeScaled:
    """A path retimed at the control period: ``q`` (M×nq), rest to rest."""

    period: float
    q: np.ndarray
    stretch: float  # the final uniform stretch of the 1-D profile (1: the profile was exact)
    jerk: float  # the fraction of the jerk limit the path was timed with

    @property
    def duration(self) -> float:
        return (len(self.q) - 1) * self.period


def _path_curve(desc: RobotDescription, q: np.ndarray) -> tuple[CubicSpline, np.ndarray, float]:
    """A C² curve q(s) through the path over its normalised arc length s (Δs = ‖Δq / v_max‖),
    through a subset of the planned samples at least length/_KNOTS apart; its knots; the length.

    Why a subset: the planner's samples crowd near the goal (it creeps), where a spline through
    every one of them would turn float noise into curvature; interpolating between samples
    instead would put kinks into the curve (jerk spikes once it is timed fast)."""
    ds = np.linalg.norm(np.diff(q, axis=0) / desc.velocity_limit, axis=1)
    s = np.concatenate([[0.0], np.cumsum(ds)])
    length = float(s[-1])
    spacing = length / _KNOTS
    keep = [0]
    for i in range(1, len(s) - 1):
        if s[i] - s[keep[-1]] >= spacing:
            keep.append(i)
    if s[-1] - s[keep[-1]] < 0.5 * spacing and len(keep) > 1:
        keep.pop()  # the last knot is the path's end; keep the one before it a full spacing away
    keep.append(len(s) - 1)
    idx = np.array(keep)
    return CubicSpline(s[idx], q[idx], axis=0), s[idx], length


def _profile(length: float, limits: tuple[float, float, float]) -> Trajectory:
    """Ruckig's time-optimal jerk-limited rest-to-rest profile of s from 0 to ``length``."""
    inp = InputParameter(1)
    inp.current_position, inp.target_position = [0.0], [length]
    inp.current_velocity = inp.current_acceleration = inp.target_velocity = inp.target_acceleration = [0.0]
    traj = Trajectory(1)
    # As in plan_joint_move: an input exactly on a boundary between two profile shapes can
    # make ruckig raise; slightly lower limits move it off and are always safe.
    for scale in (1.0, 0.999, 0.99):
        inp.max_velocity, inp.max_acceleration, inp.max_jerk = [limits[0] * scale], [limits[1] * scale], [limits[2] * scale]
        try:
            if Ruckig(1).calculate(inp, traj) in (Result.Working, Result.Finished):
                return traj
        except RuckigError:
            continue
    raise PlanningError(f"ruckig could not time a path of normalised length {length:.4g} with limits {limits}")


def _sample(traj: Trajectory, stretch: float, period: float) -> np.ndarray:
    """s at every tick of the profile stretched by ``stretch`` (ends exactly at its end)."""
    duration = traj.duration * stretch
    m = max(1, int(math.ceil(duration / period - 1e-9)))
    return np.array([traj.at_time(min(i * period, duration) / stretch)[0][0] for i in range(m + 1)])


def _peak_ratios(desc: RobotDescription, q: np.ndarray, period: float) -> np.ndarray:
    """Largest |q̇|/v_max, |q̈|/a_max, |q⃛|/j_max over joints and ticks (finite differences of
    the samples held at rest at both ends — what the limit stage measures)."""
    padded = np.concatenate([q[:1], q[:1], q[:1], q, q[-1:], q[-1:], q[-1:]])
    out = np.empty(3)
    for k, limit in enumerate((desc.velocity_limit, desc.acceleration_limit, desc.jerk_limit)):
        out[k] = float(np.max(np.abs(np.diff(padded, n=k + 1, axis=0)) / period ** (k + 1) / limit))
    return out


def _check_path(desc: RobotDescription, q_path: np.ndarray, dt_in: float, period: float) -> np.ndarray:
    for name, value in (("input sample time", dt_in), ("control period", period)):
        if not (value > 0 and math.isfinite(value)):
            raise PlanningError(f"{name} must be a positive number of seconds, got {value}")
    q = np.asarray(q_path, dtype=float)
    if q.ndim != 2 or q.shape[1] != desc.n_joints or not np.all(np.isfinite(q)):
        raise PlanningError(f"joint path must be a finite N×{desc.n_joints} array, got shape {q.shape}")
    return q


def _ratio(jerk: float, speed: float) -> float:
    """jerk / speed as a jerk_ratio to validate; float noise at jerk = speed is not a bad input."""
    r = jerk / speed
    return 1.0 if 1.0 < r <= 1.0 + 1e-12 else r


def _still(q: np.ndarray) -> bool:
    return len(q) < 2 or float(np.ptp(q, axis=0).max()) < 1e-12


def _scale(desc: RobotDescription, q: np.ndarray, path: tuple[CubicSpline, np.ndarray, float], fractions: np.ndarray, period: float) -> TimeScaled:
    """The 1-D time law along the curve ``path`` (from :func:`_path_curve`), stretched so the
    tightest joint reaches exactly ``fractions`` (velocity, acceleration, jerk) of its limits."""
    curve, grid, length = path
    # First guess of the 1-D limits from the path's direction alone (|q'_j| ≤ v_max_j by the
    # normalisation); the passes below correct them for what the curve really does.
    d1 = np.abs(curve(grid, 1))
    limits = np.array([f / float(np.max(d1 / lim)) for f, lim in zip(fractions, (desc.velocity_limit, desc.acceleration_limit, desc.jerk_limit))])
    for _ in range(_ITERATIONS):
        profile = _profile(length, tuple(limits))
        ratios = _peak_ratios(desc, curve(_sample(profile, 1.0, period)), period)
        limits *= fractions / np.maximum(ratios, 1e-12)
    profile = _profile(length, tuple(limits))
    ratios = _peak_ratios(desc, curve(_sample(profile, 1.0, period)), period) / fractions
    # The continuous profile scales exactly (v ∝ 1/k, a ∝ 1/k², j ∝ 1/k³); sampling moves the
    # finite differences a little, so measure again after each stretch, and finish on the safe side.
    stretch = 1.0
    for _ in range(6):
        k = max(ratios[0], math.sqrt(ratios[1]), math.cbrt(ratios[2]))
        if abs(k - 1.0) < 1e-3:
            break
        stretch *= k
        ratios = _peak_ratios(desc, curve(_sample(profile, stretch, period)), period) / fractions
    while np.max(ratios) > 1.0:
        stretch *= 1.0 + 2.0 * float(np.max(ratios) - 1.0)
        ratios = _peak_ratios(desc, curve(_sample(profile, stretch, period)), period) / fractions
    x = curve(_sample(profile, stretch, period))
    x[0], x[-1] = q[0], q[-1]
    x = np.clip(x, np.minimum(desc.lower, q.min(axis=0)), np.maximum(desc.upper, q.max(axis=0)))
    return TimeScaled(period, x, stretch, float(fractions[2]))


def time_scale_path(
    desc: RobotDescription, q_path: np.ndarray, dt_in: float, speed: float, period: float = DEFAULT_PERIOD, *, jerk: float | None = None
) -> TimeScaled:
    """Retime the planned joint path ``q_path`` (N×nq, one sample per ``dt_in`` s) along the
    same path: rest to rest, sampled every ``period`` s, the tightest joint at exactly
    ``speed`` × its velocity or acceleration limit or ``jerk`` × its jerk limit (default
    ``speed``), as finite differences of the samples measure them; none above.

    The first and last samples are ``q_path[0]`` and ``q_path[-1]``. Raises
    :class:`PlanningError` for a bad ``speed``, ``dt_in`` or ``period``.
    """
    TimeScaling("limits", speed, 1.0 if jerk is None else _ratio(jerk, speed)).validate()
    q = _check_path(desc, q_path, dt_in, period)
    if _still(q):  # nothing moves
        return TimeScaled(period, q[:1].copy(), 1.0, speed if jerk is None else jerk)
    fractions = np.array([speed, speed, speed if jerk is None else jerk])
    return _scale(desc, q, _path_curve(desc, q), fractions, period)


def time_scale_path_adapted(
    desc: RobotDescription, q_path: np.ndarray, dt_in: float, speed: float, period: float = DEFAULT_PERIOD, *, jerk: float, slack: float
) -> TimeScaled:
    """:func:`time_scale_path` with the jerk fraction chosen for this path: the lowest in
    [``jerk``, ``speed``] at which the motion takes at most ``1 + slack`` times as long as at
    ``speed`` × the jerk limit (``slack`` 0: always ``jerk``).

    Why per path: how much a lower jerk costs depends on the path. A long move spends little of
    its time on the jerk ramps (the paper grasp: 18 % longer at 0.3 × speed than at speed), a
    short one mostly ramps (the bottles-1 moves of 8–16 cm: 45–48 %). One fixed fraction is either
    slow on the short moves or needlessly jerky on the long ones; this keeps each move within
    ``slack`` of its fastest jerk-limited timing at the least jerk that allows.
    Bisection (the duration falls monotonically with the jerk fraction), ≤ 6 timings per path.
    """
    TimeScaling("limits", speed, _ratio(jerk, speed), slack).validate()
    q = _check_path(desc, q_path, dt_in, period)
    if _still(q):
        return TimeScaled(period, q[:1].copy(), 1.0, jerk)
    path = _path_curve(desc, q)

    def at(fraction: float) -> TimeScaled:
        return _scale(desc, q, path, np.array([speed, speed, fraction]), period)

    low = at(jerk)
    if slack <= 0.0 or jerk >= speed:
        return low
    fastest = at(speed)
    budget = (1.0 + slack) * fastest.duration
    if low.duration <= budget:
        return low
    best, lo, hi = fastest, jerk, speed
    for _ in range(_JERK_BISECTIONS):
        mid = 0.5 * (lo + hi)
        trial = at(mid)
        if trial.duration <= budget:
            best, hi = trial, mid
        else:
            lo = mid
    return best


def timed_trajectory(
    desc: RobotDescription, q_path: np.ndarray, dt_in: float, timing: TimeScaling | None = None, period: float = DEFAULT_PERIOD, *, label: str = ""
) -> JointTrajectory:
    """A planned joint path as the stream the loop plays: timed by ``timing`` (None: the
    calibration file's ``[motion]``), then through the ruckig limit stage. ``meta`` records the
    timing (``timing``, ``speed``, ``jerk_fraction`` — the fraction of the jerk limit this path
    was timed with) next to the limit stage's entries."""
    timing = (timing or TimeScaling.of(desc)).validate()
    jerk = None
    if timing.mode == "paper":
        traj = limit_trajectory(desc, q_path, dt_in, period, label=label)
    else:
        # 1 % under the fractions: the limit stage's spline peaks a little between the samples,
        # and at the 0.85 headroom it would otherwise re-time or smooth the stream again.
        scaled = time_scale_path_adapted(
            desc, q_path, dt_in, TRACKING_MARGIN * timing.speed, period, jerk=TRACKING_MARGIN * timing.jerk, slack=timing.jerk_slack
        )
        traj = limit_trajectory(desc, scaled.q, period, period, label=label)
        traj.meta["retime_stretch"] = scaled.stretch
        jerk = scaled.jerk / TRACKING_MARGIN
    limits = timing.mode == "limits"
    traj.meta.update(timing=timing.mode, speed=timing.speed if limits else None, jerk_fraction=jerk)
    return traj


def time_optimal_duration(desc: RobotDescription, q_path: np.ndarray) -> float:
    """Duration of the time-optimal rest-to-rest motion along the same path (the curve
    :func:`time_scale_path` follows) under the joint velocity and acceleration limits —
    TOPP-RA (``toppra``, optional: ``pip install drma[bench]``). No jerk limit: a lower bound
    for every jerk-limited timing of the path."""
    try:
        import toppra
        import toppra.algorithm
        import toppra.constraint
    except ImportError as exc:  # optional dependency of the benchmarks and tests
        raise PlanningError("the time-optimal bound needs toppra: pip install 'drma[bench]'") from exc
    logging.getLogger("toppra").setLevel(logging.WARNING)  # it logs every solver pass at INFO
    q = np.asarray(q_path, dtype=float)
    curve, grid, length = _path_curve(desc, q)
    path = toppra.SplineInterpolator(grid, curve(grid))
    vlim = np.stack([-desc.velocity_limit, desc.velocity_limit], axis=1)
    alim = np.stack([-desc.acceleration_limit, desc.acceleration_limit], axis=1)
    constraints = [toppra.constraint.JointVelocityConstraint(vlim), toppra.constraint.JointAccelerationConstraint(alim)]
    gridpoints = np.linspace(0.0, length, 2001)
    instance = toppra.algorithm.TOPPRA(constraints, path, gridpoints=gridpoints, parametrizer="ParametrizeConstAccel")
    traj = instance.compute_trajectory(0.0, 0.0)
    if traj is None:
        raise PlanningError("TOPP-RA found no feasible parameterisation of the path")
    return float(traj.duration)
