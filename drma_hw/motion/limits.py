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
    finite-difference velocity, acceleration and jerk under ``headroom`` × the limits."""
    q = np.asarray(q_path, dtype=float)
    s = 1.0
    if len(q) < 2:
        return s
    v = np.diff(q, axis=0) / dt_in
    s = max(s, float(np.max(np.abs(v) / (headroom * desc.velocity_limit))))
    if len(q) >= 3:
        a = np.diff(v, axis=0) / dt_in
        s = max(s, math.sqrt(float(np.max(np.abs(a) / (headroom * desc.acceleration_limit)))))
    if len(q) >= 4:
        j = np.diff(a, axis=0) / dt_in
        s = max(s, float(np.max(np.abs(j) / (headroom * desc.jerk_limit))) ** (1.0 / 3.0))
    return s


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
    dq_path: np.ndarray | None = None,
    label: str = "",
) -> JointTrajectory:
    """Make a planned joint path safe to stream: sampled every ``period`` s, starting and
    ending at rest, never above the velocity, acceleration or jerk limit of any joint.

    ``q_path`` (N×nq, rad) is sampled every ``dt_in`` s and must lie inside the position
    limits; ``dq_path`` (optional, rad/s) are the planner's velocities, used to interpolate
    between samples (cubic Hermite) instead of linearly. The path is slowed down uniformly
    (``meta["time_scale"]`` ≥ 1) if its own derivatives exceed the limits; the last sample
    is exactly ``q_path[-1]`` at rest.

    Raises :class:`PlanningError` for a malformed path, one outside the position limits, or
    (never seen for feasible inputs) if the filter would leave the position limits.
    """
    if not (dt_in > 0 and math.isfinite(dt_in)):
        raise PlanningError(f"input sample time must be a positive number of seconds, got {dt_in}")
    if not (period > 0 and math.isfinite(period)):
        raise PlanningError(f"control period must be a positive number of seconds, got {period}")
    q = _check_path(desc, q_path, "joint path")
    n_in, n = q.shape
    if dq_path is not None:
        dq_in = np.asarray(dq_path, dtype=float)
        if dq_in.shape != q.shape or not np.all(np.isfinite(dq_in)):
            raise PlanningError(f"joint velocities must be a finite array of shape {q.shape}, got {dq_in.shape}")
    else:
        dq_in = np.gradient(q, dt_in, axis=0) if n_in > 1 else np.zeros_like(q)
    s = time_scale(desc, q, dt_in)
    # Targets at the output ticks 1..M along the stretched input (tick 0 is the start state).
    t_end = (n_in - 1) * dt_in * s
    m = int(math.ceil(t_end / period - 1e-9))
    tau = np.minimum(np.arange(1, m + 1) * period / s, (n_in - 1) * dt_in)  # input time of each tick
    k = np.minimum((tau / dt_in).astype(int), max(n_in - 2, 0))
    if n_in > 1:
        u = ((tau - k * dt_in) / dt_in)[:, None]
        # Cubic Hermite between samples k and k+1 (positions and velocities in input time).
        h00, h10, h01, h11 = 2 * u**3 - 3 * u**2 + 1, u**3 - 2 * u**2 + u, -2 * u**3 + 3 * u**2, u**3 - u**2
        q0, q1, v0, v1 = q[k], q[k + 1], dq_in[k], dq_in[k + 1]
        target_q = h00 * q0 + h10 * dt_in * v0 + h01 * q1 + h11 * dt_in * v1
        d00, d10, d01, d11 = 6 * u**2 - 6 * u, 3 * u**2 - 4 * u + 1, -6 * u**2 + 6 * u, 3 * u**2 - 2 * u
        target_v = (d00 * q0 + d10 * dt_in * v0 + d01 * q1 + d11 * dt_in * v1) / (dt_in * s)
        # Hermite segments can bulge past a limit the samples touch; the samples themselves are in.
        target_q = np.clip(target_q, desc.lower, desc.upper)
    else:
        target_q = np.repeat(q[:1], m, axis=0)
        target_v = np.zeros_like(target_q)
    vmax = desc.velocity_limit
    target_v = np.clip(target_v, -0.999 * vmax, 0.999 * vmax)  # ruckig rejects targets above the limit

    otg = Ruckig(n, period)
    inp, out = InputParameter(n), OutputParameter(n)
    _limits(desc, inp)
    inp.current_position = q[0].tolist()
    inp.current_velocity = [0.0] * n
    inp.current_acceleration = [0.0] * n
    pos, vel = [q[0].copy()], [np.zeros(n)]
    for i in range(m):
        inp.target_position = target_q[i].tolist()
        inp.target_velocity = target_v[i].tolist()
        result = otg.update(inp, out)
        if result not in (Result.Working, Result.Finished):
            raise PlanningError(f"ruckig could not follow the path at tick {i + 1}: {result}")
        pos.append(np.array(out.new_position))
        vel.append(np.array(out.new_velocity))
        out.pass_to_input(inp)
    # Come to rest exactly on the last planned sample.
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
    return JointTrajectory(period, qs, dqs, label=label, meta={"time_scale": s, "source_dt": dt_in})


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
