"""Motion planning: the improved-attractor planner (paper §2.5, Algorithm 2), its baselines,
and the ruckig limit stage every stream to the drives passes through.

Public API::

    plan_cartesian(robot, q0, goals, params=None, *, orientation="full") -> CartesianPlan
    CartesianPlan.trajectory(period=DEFAULT_PERIOD) -> JointTrajectory   (limited, at the period)
    limit_trajectory(desc, q_path, dt_in, period=DEFAULT_PERIOD) -> JointTrajectory
    plan_joint_move(desc, q_start, q_goal, period=DEFAULT_PERIOD) -> JointTrajectory
    plan_rrt(robot, q0, goals=None, *, q_goal=None, checker=None, ...) -> RRTPlan
    trajectory_metrics(traj, robot=None, goals=None, *, planning_time=nan) -> MotionMetrics
    attractor_1d(model, y0, g, ...) -> Series1D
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
