"""Motion planning: the improved-attractor planner (paper §2.5, Algorithm 2), its baselines,
and the ruckig limit stage every stream to the drives passes through.

Public API::

    plan_cartesian(robot, q0, goals: {"left"|"right": 4×4}, params: AttractorParams | None = None,
                   *, orientation="full"|"axis"|"none") -> CartesianPlan
        .success .reason .q (N×15) .dq .dt .position_error .rotation_error .planning_time
        .trajectory(period=DEFAULT_PERIOD) -> JointTrajectory      (through the limit stage)
    AttractorParams()          the paper's defaults; AttractorParams.plain() the plain attractor
    limit_trajectory(desc, q_path, dt_in, period=DEFAULT_PERIOD, *, label="") -> JointTrajectory
    plan_joint_move(desc, q_start, q_goal, period=DEFAULT_PERIOD, *, label="move") -> JointTrajectory
    plan_rrt(robot, q0, goals=None, *, q_goal=None, checker=None, orientation="full",
             period=DEFAULT_PERIOD, time_budget=5.0, seed=0) -> RRTPlan   (.trajectory)
    trajectory_metrics(traj, robot=None, goals=None, *, planning_time=nan) -> MotionMetrics
    attractor_1d(model, y0, g, *, alpha, beta, mu, c, dt, duration) -> Series1D

Every JointTrajectory these return starts and ends at rest, is sampled at ``period`` and
never exceeds a position, velocity, acceleration or jerk limit of the calibration file.
"""

from .attractor import Series1D, attractor_1d, compare_1d
from .limits import DEFAULT_PERIOD, limit_trajectory, plan_joint_move
from .metrics import MotionMetrics, sparc, trajectory_metrics
from .planner import AttractorParams, CartesianPlan, plan_cartesian
from .rrt import RRTPlan, plan_rrt

__all__ = [
    "DEFAULT_PERIOD",
    "AttractorParams",
    "CartesianPlan",
    "plan_cartesian",
    "limit_trajectory",
    "plan_joint_move",
    "RRTPlan",
    "plan_rrt",
    "MotionMetrics",
    "trajectory_metrics",
    "sparc",
    "Series1D",
    "attractor_1d",
    "compare_1d",
]
