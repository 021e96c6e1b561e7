"""The limit stage at the drive edge: every joint stream the control loop plays comes out of here.

Two entry points, both on ruckig (jerk-limited, time-optimal trajectory generation):

- :func:`limit_trajectory` turns any planned joint path (attractor, RRT, replay) into a
  stream sampled at the control period that starts and ends at rest and never exceeds the
  per-joint velocity, acceleration and jerk limits of the calibration file. Ruckig is used as
  an online tracking filter: each tick its target is the (time-scaled) planned state, and
  ruckig's output state is what we emit. Ruckig keeps every output inside the kinematic
  limits by construction, whatever the input does; the path is first stretched in time so
  that a feasible input is tracked almost exactly instead of merely chased.
- :func:`plan_joint_move` is a point-to-point move (e.g. ``home``) from rest to rest,
  phase-synchronised so the joints move on a straight line in joint space.

Ruckig's community edition does not enforce position limits, so both functions check the
emitted positions against them and refuse (``PlanningError``) rather than emit a sample
outside. Inputs inside the limits never trigger that in practice: the time scaling leaves
the filter nothing to overshoot.
"""

from __future__ import annotations

import logging
import math

import numpy as np
from scipy.interpolate import CubicSpline, PchipInterpolator
from ruckig import InputParameter, Result, Ruckig, RuckigError, Trajectory

from ..description import RobotDescription
from ..errors import PlanningError
from ..trajectory import JointTrajectory

log = logging.getLogger(__name__)

DEFAULT_PERIOD = 0.004  # s; 250 Hz control loop
# Fraction of each limit the time scaling aims the input at: leaves ruckig headroom to catch
# up with the small lag it has when the input starts moving.
SCALE_HEADROOM = 0.85
POSITION_TOLERANCE = 1e-9  # rad; float noise at a position limit, clamped away; more is refused
LIMIT_CLEARANCE = 1e-4  # rad; the limited reference keeps this far from the position limits
SETTLED_GAP = 1e-7  # rad: a tracking residue this small at the end is noise, not motion ...
SETTLED_SPEED = 1e-6  # rad/s, rad/s²: ... at this little speed and acceleration


def _check_path(desc: RobotDescription, q_path: np.ndarray, what: str) -> np.ndarray:
    q = np.asarray(q_path, dtype=float)
    if q.ndim == 1:
        q = q[None, :]
    n = desc.n_joints
    if q.ndim != 2 or q.shape[1] != n or q.shape[0] < 1:
        raise PlanningError(f"{what} must be an N×{n} array of joint positions, got shape {np.shape(q_path)}")
    if not np.all(np.isfinite(q)):
        bad = np.argwhere(~np.isfinite(q))[0]
        raise PlanningError(f"{what} has a non-finite value at sample {bad[0]}, joint {desc.joint_names[bad[1]]}")
    return _check_positions(desc, q, what)


def _check_positions(desc: RobotDescription, q: np.ndarray, what: str) -> np.ndarray:
    """``q`` with float noise at the limits clamped away; refuses anything further out."""
    lo, hi = desc.lower - POSITION_TOLERANCE, desc.upper + POSITION_TOLERANCE
    bad = np.argwhere((q < lo) | (q > hi))
    if bad.size:
        i, j = bad[0]
        raise PlanningError(
            f"{what}: joint {desc.joint_names[j]} at sample {i} is {q[i, j]:.4f} rad, outside its limits [{desc.lower[j]:.4f}, {desc.upper[j]:.4f}]"
        )
    return np.clip(q, desc.lower, desc.upper)


def _reference(desc: RobotDescription, q: np.ndarray, dt_in: float) -> tuple[CubicSpline | PchipInterpolator, float]:
    """A smooth curve through the samples and the time stretch s ≥ 1 that keeps its velocity
    and acceleration under SCALE_HEADROOM × the limits.

    Why two kinds of curve: a C² cubic spline at rest at both ends adds no jerk of its own
    (linear or Hermite pieces would, at every knot), but it can bulge past a position limit
    that samples touch; PCHIP never leaves the range of neighbouring samples, so it is used
    whenever the spline would leave the limits."""
    t = np.arange(len(q)) * dt_in
    dense = np.linspace(0.0, t[-1], 8 * (len(q) - 1) + 1)
    curve: CubicSpline | PchipInterpolator = CubicSpline(t, q, axis=0, bc_type="clamped")
    xs = curve(dense)
    if np.any(xs < desc.lower) or np.any(xs > desc.upper):
        curve = PchipInterpolator(t, q, axis=0)
    v, a = np.abs(curve(dense, 1)), np.abs(curve(dense, 2))
    s = max(1.0, float(np.max(v / (SCALE_HEADROOM * desc.velocity_limit))), math.sqrt(float(np.max(a / (SCALE_HEADROOM * desc.acceleration_limit)))))
    return curve, s


def _smoothing_length(x: np.ndarray, period: float, limit: np.ndarray, order: int) -> int:
    """Moving-average length (samples) that brings the ``order``-th finite derivative of ``x``,
    held at rest before and after, under SCALE_HEADROOM × ``limit`` (1: already there)."""
    padded = np.concatenate([x[:1], x[:1], x[:1], x, x[-1:], x[-1:], x[-1:]])
    d = np.abs(np.diff(padded, n=order, axis=0)) / period**order
    if not np.any(d > SCALE_HEADROOM * limit):
        return 1
    lower = np.abs(np.diff(padded, n=order - 1, axis=0)).max(axis=0) / period ** (order - 1)
    # After a moving average over L samples, |Δᵏy| ≤ 2·max|Δᵏ⁻¹x| / L.
    return max(1, int(math.ceil(float(np.max(2.0 * lower / (SCALE_HEADROOM * limit * period))))))


def _keep_off_limits(desc: RobotDescription, x: np.ndarray) -> np.ndarray:
    """Shrink, towards the middle of its range, each joint's reference that comes closer than
    LIMIT_CLEARANCE to a position limit, so it keeps that clearance. Why: ruckig follows the
    finite-difference targets to within ~1e-5 rad, and it does not know position limits;
    the clearance keeps that residue inside them. The shrink is smooth (no kink to chase)
    and moves the reference by at most LIMIT_CLEARANCE."""
    lo, hi = desc.lower + LIMIT_CLEARANCE, desc.upper - LIMIT_CLEARANCE
    xmin, xmax = x.min(axis=0), x.max(axis=0)
    close = (xmin < lo) | (xmax > hi)
    if not close.any():
        return x
    mid = 0.5 * (desc.lower + desc.upper)
    half = 0.5 * (desc.upper - desc.lower)
    factor = np.where(close, (half - LIMIT_CLEARANCE) / half, 1.0)
    return mid + (x - mid) * factor


def moving_average(x: np.ndarray, length: int) -> np.ndarray:
    """Moving average of ``length`` samples along axis 0, the signal held at its end values
    before and after (output is ``length − 1`` samples longer and starts and ends at rest).

    Why: a moving average over w seconds bounds the output's next derivative by twice the
    input's largest current derivative over w (Biagiotti & Melchiorri's FIR trajectory
    filters), it keeps positions inside their range and velocities and accelerations under
    the bounds they had. Here it removes the acceleration step an attractor starts with."""
    if length <= 1:
        return x
    padded = np.concatenate([np.repeat(x[:1], length - 1, axis=0), x, np.repeat(x[-1:], length - 1, axis=0)])
    c = np.concatenate([np.zeros((1, x.shape[1])), np.cumsum(padded, axis=0)])
    return (c[length:] - c[:-length])[: len(x) + length - 1] / length


def _reachable_targets(desc: RobotDescription, v: np.ndarray, a: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Clip target velocities and accelerations to states ruckig can pass through inside the
    limits: |a| under the acceleration limit and |v| + a²/2j under the velocity limit (the
    velocity that ramping the acceleration from or to zero at the jerk limit adds, before or
    after the target). Ruckig refuses a target past that point, or follows it over the limit."""
    vmax = 0.999 * desc.velocity_limit
    a = np.clip(a, -0.999 * desc.acceleration_limit, 0.999 * desc.acceleration_limit)
    room = vmax - a**2 / (2.0 * desc.jerk_limit)
    return np.clip(v, -room, room), a


def _limits(desc: RobotDescription, inp: InputParameter) -> None:
    inp.max_velocity = desc.velocity_limit.tolist()
    inp.max_acceleration = desc.acceleration_limit.tolist()
    inp.max_jerk = desc.jerk_limit.tolist()


# Ruckig's step 1 can raise on inputs that sit exactly on a boundary between two profile
# shapes (seen: a 0.1 rad move of left_3; a come-to-rest of right_4 after a time-scaled grasp).
# Slightly lower limits move the input off that boundary and are always safe.
RETRY_SCALES = (1.0, 1 - 1e-6, 0.999, 0.99)


def _calculate(otg: Ruckig, inp: InputParameter, traj: Trajectory) -> Result:
    """``otg.calculate(inp, traj)``, retried with the limits in ``inp`` lowered by
    :data:`RETRY_SCALES` when ruckig raises; ``inp`` gets its own limits back either way.
    Re-raises the last :class:`RuckigError` if every scale fails."""
    limits = (list(inp.max_velocity), list(inp.max_acceleration), list(inp.max_jerk))
    try:
        for i, scale in enumerate(RETRY_SCALES):
            inp.max_velocity, inp.max_acceleration, inp.max_jerk = ([x * scale for x in lim] for lim in limits)
            try:
                return otg.calculate(inp, traj)
            except RuckigError:
                if i == len(RETRY_SCALES) - 1:
                    raise
        raise AssertionError("unreachable")
    finally:
        inp.max_velocity, inp.max_acceleration, inp.max_jerk = limits


def limit_trajectory(
    desc: RobotDescription,
    q_path: np.ndarray,
    dt_in: float,
    period: float = DEFAULT_PERIOD,
    *,
    label: str = "",
) -> JointTrajectory:
    """Make a planned joint path safe to stream: sampled every ``period`` s, starting and
    ending at rest, never above the velocity, acceleration or jerk limit of any joint.

    ``q_path`` (N×nq, rad) is sampled every ``dt_in`` s and must lie inside the position
    limits. Stages: a C² cubic spline through the samples resampled at ``period``, slowed
    down uniformly (``meta["time_scale"]`` ≥ 1) if the path's velocity or acceleration
    exceed the limits; a moving average (``meta["smoothing_samples"]``) if its jerk does;
    then ruckig, which tracks that reference within the limits (exactly, when it is
    feasible). The first sample is ``q_path[0]``, the last exactly ``q_path[-1]``, both at rest.

    Raises :class:`PlanningError` for a malformed path, one outside the position limits, or
    (never seen for feasible inputs) if the filter would leave the position limits.
    """
    if not (dt_in > 0 and math.isfinite(dt_in)):
        raise PlanningError(f"input sample time must be a positive number of seconds, got {dt_in}")
    if not (period > 0 and math.isfinite(period)):
        raise PlanningError(f"control period must be a positive number of seconds, got {period}")
    q = _check_path(desc, q_path, "joint path")
    n_in, n = q.shape
    if n_in > 1:
        spline, s = _reference(desc, q, dt_in)
        # The stretched path at the output ticks 0..M.
        t_in = (n_in - 1) * dt_in
        m = int(math.ceil(t_in * s / period - 1e-9))
        tau = np.minimum(np.arange(m + 1) * period / s, t_in)
        x = np.clip(spline(tau), desc.lower, desc.upper)  # float noise only: the reference stays inside
    else:
        s, x = 1.0, q[:1].copy()
    # Moving averages just long enough to bound the acceleration (a PCHIP reference ends
    # moving), then the jerk (an attractor starts with a step in acceleration).
    lengths = []
    for limit, order in ((desc.acceleration_limit, 2), (desc.jerk_limit, 3)):
        length = _smoothing_length(x, period, limit, order)
        x = moving_average(x, length)
        lengths.append(length)
    x = _keep_off_limits(desc, x)
    # Targets for ruckig: the smoothed path and the velocity and acceleration of the C² cubic
    # spline through its ticks (at rest at both ends). Why that spline: between two ticks it is
    # one cubic, i.e. one constant-jerk piece that starts in the state of the previous target and
    # ends in the next, so ruckig can follow it exactly whenever that jerk is under the limit.
    # Finite-difference targets are inconsistent by O(j·p²) (a central difference of a cubic is
    # off by j p²/6), and reaching such a target in one period takes extra jerk pulses: a
    # time-scaled reference above ≈ 0.7 × the jerk limit was then chased, i.e. left its path
    # (measured on the bottles-1 moves: up to 0.2 rad), and below it the pulses added 2–15 % RMS jerk.
    if len(x) >= 2:
        ticks = np.arange(len(x)) * period
        spline = CubicSpline(ticks, x, axis=0, bc_type="clamped")
        xv, xa = spline(ticks, 1), spline(ticks, 2)
    else:
        xv = xa = np.zeros_like(x)
    target_q, target_v, target_a = x[1:], xv[1:], xa[1:]
    m = len(target_q)
    target_v, target_a = _reachable_targets(desc, target_v, target_a)

    # Ruckig follows the reference tick by tick: from the current state to the reference's
    # state at the next tick, in no less than one period. A feasible reference is then
    # reached exactly at every tick; an infeasible one is chased at the limits (the tick ends
    # before ruckig's profile does, and the next one starts from where it got to). Replanning
    # less often is cheaper but fills the longer segments with jerk pulses (RMS jerk of the
    # paper grasp: 1.1 rad/s³ per tick, 7 at 8 ms, 13 at 20 ms).
    otg, traj = Ruckig(n), Trajectory(n)
    inp = InputParameter(n)
    _limits(desc, inp)
    state = (q[0].tolist(), [0.0] * n, [0.0] * n)
    pos, vel = [q[0].copy()], [np.zeros(n)]

    def follow(target: tuple[list, list, list], min_duration: float | None, ticks: int | None) -> None:
        """Plan from ``state`` to ``target`` and emit ``ticks`` samples (None: until it ends)."""
        nonlocal state
        inp.current_position, inp.current_velocity, inp.current_acceleration = state
        inp.target_position, inp.target_velocity, inp.target_acceleration = target
        inp.minimum_duration = min_duration
        try:
            result = _calculate(otg, inp, traj)
        except RuckigError:
            # A target state ruckig refuses (its acceleration would carry it past a velocity
            # limit): aim at the same position and velocity without acceleration, else at rest.
            inp.target_acceleration = [0.0] * n
            try:
                result = _calculate(otg, inp, traj)
            except RuckigError:
                inp.target_velocity = [0.0] * n
                try:
                    result = _calculate(otg, inp, traj)
                except RuckigError as exc:
                    raise PlanningError(f"ruckig could not follow the path at sample {len(pos)}: {str(exc).strip().splitlines()[0]}") from None
        if result not in (Result.Working, Result.Finished):
            raise PlanningError(f"ruckig could not follow the path at sample {len(pos)}: {result}")
        duration = traj.duration
        count = ticks if ticks is not None else int(math.ceil(duration / period - 1e-9))
        for j in range(1, count + 1):
            p, v, acc = traj.at_time(min(j * period, duration))
            pos.append(np.array(p))
            vel.append(np.array(v))
        state = (p, v, acc) if count else state

    for i in range(m):
        follow((target_q[i].tolist(), target_v[i].tolist(), target_a[i].tolist()), period, 1)
    # Come to rest on the end of the reference, then (rest to rest, so without overshoot)
    # exactly on the last planned sample, which may sit on a limit the reference keeps off.
    rest = [0.0] * n
    for target in (x[-1], q[-1]) if np.any(x[-1] != q[-1]) else (q[-1],):
        gap = max(abs(a - b) for a, b in zip(state[0], target))
        if gap < SETTLED_GAP and max(abs(v) for v in state[1]) < SETTLED_SPEED and max(abs(a) for a in state[2]) < SETTLED_SPEED:
            # Already there up to a tracking residue: ruckig's time synchronisation can fail
            # on such a nanoscale problem (seen after a time-scaled input, which ends at rest).
            # The last sample is set exactly onto the path's end below: a step under 1e-7 rad.
            continue
        follow((target.tolist(), rest, rest), None, None)
    qs, dqs = np.array(pos), np.array(vel)
    qs[-1], dqs[-1] = q[-1], 0.0  # remove float noise from the final state
    qs = _check_positions(desc, qs, "limited trajectory")
    return JointTrajectory(period, qs, dqs, label=label, meta={"time_scale": s, "source_dt": dt_in, "smoothing_samples": tuple(lengths)})


def plan_joint_move(
    desc: RobotDescription,
    q_start: np.ndarray,
    q_goal: np.ndarray,
    period: float = DEFAULT_PERIOD,
    *,
    label: str = "move",
) -> JointTrajectory:
    """Time-optimal jerk-limited move from rest at ``q_start`` to rest at ``q_goal`` along the
    straight line in joint space (all joints start and stop together), sampled every ``period`` s.

    Both configurations must be inside the position limits (:class:`PlanningError` names the
    joint otherwise). The first sample is ``q_start``, the last exactly ``q_goal``.
    """
    if not (period > 0 and math.isfinite(period)):
        raise PlanningError(f"control period must be a positive number of seconds, got {period}")
    qa = _check_path(desc, q_start, "start configuration")[0]
    qb = _check_path(desc, q_goal, "goal configuration")[0]
    n = desc.n_joints
    d = qb - qa
    moving = np.abs(d) > 1e-12
    if not moving.any():
        return JointTrajectory(period, qa[None, :], np.zeros((1, n)), label=label, meta={"duration": 0.0})
    # One ruckig problem on the path parameter s ∈ [0, 1] of q = qa + s·d, with each limit
    # divided by the joint's share of the move: exactly straight, every joint inside its
    # limits (ruckig's own phase synchronisation falls back to a curved time-synchronised
    # move when the scaled limits of the other joints do not fit).
    inp = InputParameter(1)
    inp.current_position, inp.target_position = [0.0], [1.0]
    inp.current_velocity = inp.current_acceleration = inp.target_velocity = inp.target_acceleration = [0.0]
    v_max = float(np.min(desc.velocity_limit[moving] / np.abs(d[moving])))
    a_max = float(np.min(desc.acceleration_limit[moving] / np.abs(d[moving])))
    j_max = float(np.min(desc.jerk_limit[moving] / np.abs(d[moving])))
    traj = Trajectory(1)
    inp.max_velocity, inp.max_acceleration, inp.max_jerk = [v_max], [a_max], [j_max]
    try:
        result = _calculate(Ruckig(1), inp, traj)
    except RuckigError:
        raise PlanningError(
            f"ruckig could not plan the joint move of {np.count_nonzero(moving)} joints (largest step {np.max(np.abs(d)):.4f} rad) even with 1% lower limits"
        ) from None
    if result not in (Result.Working, Result.Finished):
        raise PlanningError(f"ruckig could not plan the joint move: {result}")
    m = int(math.ceil(traj.duration / period - 1e-9))
    pos, vel = [qa.copy()], [np.zeros(n)]
    for i in range(1, m + 1):
        p, v, _a = traj.at_time(min(i * period, traj.duration))
        pos.append(qa + min(max(p[0], 0.0), 1.0) * d)
        vel.append(v[0] * d)
    qs, dqs = np.array(pos), np.array(vel)
    qs[-1], dqs[-1] = qb, 0.0
    qs = _check_positions(desc, qs, "joint move")
    return JointTrajectory(period, qs, dqs, label=label, meta={"duration": traj.duration})
