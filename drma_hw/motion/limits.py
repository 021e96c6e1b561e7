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
from scipy.interpolate import CubicSpline
from ruckig import InputParameter, OutputParameter, Result, Ruckig, Synchronization, Trajectory

from ..description import RobotDescription
from ..errors import PlanningError
from ..trajectory import JointTrajectory

log = logging.getLogger(__name__)

DEFAULT_PERIOD = 0.004  # s; 250 Hz control loop
# Fraction of each limit the time scaling aims the input at: leaves ruckig headroom to catch
# up with the small lag it has when the input starts moving.
SCALE_HEADROOM = 0.85
POSITION_TOLERANCE = 1e-9  # rad; float noise allowed at a position limit
MAX_SETTLE_TIME = 60.0  # s; bound on the stop phase after the input ends (never reached by feasible inputs)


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
    _check_positions(desc, q, what)
    return q


def _check_positions(desc: RobotDescription, q: np.ndarray, what: str) -> None:
    lo, hi = desc.lower - POSITION_TOLERANCE, desc.upper + POSITION_TOLERANCE
    bad = np.argwhere((q < lo) | (q > hi))
    if bad.size:
        i, j = bad[0]
        raise PlanningError(
            f"{what}: joint {desc.joint_names[j]} at sample {i} is {q[i, j]:.4f} rad, outside its limits "
            f"[{desc.lower[j]:.4f}, {desc.upper[j]:.4f}]"
        )


def time_scale(desc: RobotDescription, q_path: np.ndarray, dt_in: float, headroom: float = SCALE_HEADROOM) -> float:
    """Smallest factor s ≥ 1 such that the path played at ``s·dt_in`` per sample keeps its
    finite-difference velocity and acceleration under ``headroom`` × the limits. (Jerk is
    left to the moving-average stage: slowing a path down for one acceleration step, as at
    the start of an attractor motion, would slow the whole motion.)"""
    q = np.asarray(q_path, dtype=float)
    s = 1.0
    if len(q) < 2:
        return s
    v = np.diff(q, axis=0) / dt_in
    s = max(s, float(np.max(np.abs(v) / (headroom * desc.velocity_limit))))
    if len(q) >= 3:
        a = np.diff(v, axis=0) / dt_in
        s = max(s, math.sqrt(float(np.max(np.abs(a) / (headroom * desc.acceleration_limit)))))
    return s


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


def _limits(desc: RobotDescription, inp: InputParameter) -> None:
    inp.max_velocity = desc.velocity_limit.tolist()
    inp.max_acceleration = desc.acceleration_limit.tolist()
    inp.max_jerk = desc.jerk_limit.tolist()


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
    s = time_scale(desc, q, dt_in)
    # The stretched path at the output ticks 0..M (cubic Hermite between the input samples).
    t_end = (n_in - 1) * dt_in * s
    m = int(math.ceil(t_end / period - 1e-9))
    tau = np.minimum(np.arange(m + 1) * period / s, (n_in - 1) * dt_in)  # input time of each tick
    if n_in > 1:
        # C² cubic spline through the samples, at rest at both ends: continuous acceleration,
        # so resampling adds no jerk of its own (linear or Hermite pieces would, at every knot).
        spline = CubicSpline(np.arange(n_in) * dt_in, q, axis=0, bc_type="clamped")
        x = np.clip(spline(tau), desc.lower, desc.upper)  # a piece can bulge past a limit its samples touch
    else:
        x = q[:1].copy()
    # Jerk: a moving average just long enough to bound it (see moving_average).
    jmax = desc.jerk_limit
    length = 1
    if len(x) >= 4:
        acc = np.abs(np.diff(x, n=2, axis=0)) / period**2
        jerk = np.abs(np.diff(x, n=3, axis=0)) / period**3
        if np.any(jerk > SCALE_HEADROOM * jmax):
            length = int(math.ceil(float(np.max(2.0 * acc.max(axis=0) / (SCALE_HEADROOM * jmax * period)))))
    x = moving_average(x, length)
    # Targets for ruckig: the smoothed path and its finite-difference velocity and acceleration.
    if len(x) >= 2:
        xv = np.gradient(x, period, axis=0)
        xa = np.gradient(xv, period, axis=0)
    else:
        xv = xa = np.zeros_like(x)
    target_q, target_v, target_a = x[1:], xv[1:], xa[1:]
    m = len(target_q)
    vmax, amax = desc.velocity_limit, desc.acceleration_limit
    # Ruckig rejects targets above the limits.
    target_v = np.clip(target_v, -0.999 * vmax, 0.999 * vmax)
    target_a = np.clip(target_a, -0.999 * amax, 0.999 * amax)

    otg = Ruckig(n, period)
    inp, out = InputParameter(n), OutputParameter(n)
    _limits(desc, inp)
    inp.current_position = q[0].tolist()
    inp.current_velocity = [0.0] * n
    inp.current_acceleration = [0.0] * n
    # Reach each tick's target in no less than one period: a feasible input is then followed
    # exactly (no time-optimal bang-bang jerk between ticks), an infeasible one is chased at
    # the limits.
    inp.minimum_duration = period
    pos, vel = [q[0].copy()], [np.zeros(n)]
    for i in range(m):
        inp.target_position = target_q[i].tolist()
        inp.target_velocity = target_v[i].tolist()
        inp.target_acceleration = target_a[i].tolist()
        try:
            result = otg.update(inp, out)
        except RuntimeError:
            result = Result.ErrorInvalidInput
        if result not in (Result.Working, Result.Finished):
            # A target state ruckig cannot accept (acceleration too close to a velocity limit):
            # aim at it with zero acceleration instead.
            inp.target_acceleration = [0.0] * n
            result = otg.update(inp, out)
        if result not in (Result.Working, Result.Finished):
            raise PlanningError(f"ruckig could not follow the path at tick {i + 1}: {result}")
        pos.append(np.array(out.new_position))
        vel.append(np.array(out.new_velocity))
        out.pass_to_input(inp)
    # Come to rest exactly on the last planned sample.
    inp.minimum_duration = None
    inp.target_position = q[-1].tolist()
    inp.target_velocity = [0.0] * n
    inp.target_acceleration = [0.0] * n
    for _ in range(int(MAX_SETTLE_TIME / period)):
        result = otg.update(inp, out)
        if result not in (Result.Working, Result.Finished):
            raise PlanningError(f"ruckig could not stop at the end of the path: {result}")
        pos.append(np.array(out.new_position))
        vel.append(np.array(out.new_velocity))
        out.pass_to_input(inp)
        if result == Result.Finished:
            break
    else:
        raise PlanningError(f"the limited trajectory did not come to rest within {MAX_SETTLE_TIME} s")
    qs, dqs = np.array(pos), np.array(vel)
    qs[-1], dqs[-1] = q[-1], 0.0  # remove float noise from the final state
    _check_positions(desc, qs, "limited trajectory")
    return JointTrajectory(period, qs, dqs, label=label, meta={"time_scale": s, "source_dt": dt_in, "smoothing_samples": length})


def plan_joint_move(
    desc: RobotDescription,
    q_start: np.ndarray,
    q_goal: np.ndarray,
    period: float = DEFAULT_PERIOD,
    *,
    label: str = "move",
) -> JointTrajectory:
    """Time-optimal jerk-limited move from rest at ``q_start`` to rest at ``q_goal``, all
    joints phase-synchronised (a straight line in joint space), sampled every ``period`` s.

    Both configurations must be inside the position limits (:class:`PlanningError` names the
    joint otherwise). The first sample is ``q_start``, the last exactly ``q_goal``.
    """
    if not (period > 0 and math.isfinite(period)):
        raise PlanningError(f"control period must be a positive number of seconds, got {period}")
    qa = _check_path(desc, q_start, "start configuration")[0]
    qb = _check_path(desc, q_goal, "goal configuration")[0]
    n = desc.n_joints
    inp = InputParameter(n)
    _limits(desc, inp)
    inp.current_position, inp.target_position = qa.tolist(), qb.tolist()
    inp.current_velocity = inp.current_acceleration = inp.target_velocity = inp.target_acceleration = [0.0] * n
    inp.synchronization = Synchronization.Phase
    traj = Trajectory(n)
    result = Ruckig(n).calculate(inp, traj)
    if result not in (Result.Working, Result.Finished):
        raise PlanningError(f"ruckig could not plan the joint move: {result}")
    m = int(math.ceil(traj.duration / period - 1e-9))
    pos, vel = [qa.copy()], [np.zeros(n)]
    for i in range(1, m + 1):
        p, v, _a = traj.at_time(min(i * period, traj.duration))
        pos.append(np.array(p))
        vel.append(np.array(v))
    qs, dqs = np.array(pos), np.array(vel)
    qs[-1], dqs[-1] = qb, 0.0
    _check_positions(desc, qs, "joint move")
    return JointTrajectory(period, qs, dqs, label=label, meta={"duration": traj.duration})
