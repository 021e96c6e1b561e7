"""Motion planning: the improved-attractor planner (paper §2.5, Algorithm 2), its baselines,
and the ruckig limit stage every stream to the drives passes through.

Public API::

    plan_cartesian(robot, q0, goals, params=None, *, orientation="full") -> CartesianPlan
    CartesianPlan.trajectory(period=DEFAULT_PERIOD) -> JointTrajectory   (limited, at the period)
    limit_trajectory(desc, q_path, dt_in, period=DEFAULT_PERIOD, *, dq_path=None) -> JointTrajectory
    plan_joint_move(desc, q_start, q_goal, period=DEFAULT_PERIOD) -> JointTrajectory
"""

from .limits import DEFAULT_PERIOD, limit_trajectory, plan_joint_move
from .planner import AttractorParams, CartesianPlan, plan_cartesian

__all__ = [
    "DEFAULT_PERIOD",
    "AttractorParams",
    "CartesianPlan",
    "plan_cartesian",
    "limit_trajectory",
    "plan_joint_move",
]
