"""Collision-checked operator motions: ``home``, ``jog``, ``move`` and the homing before a run.

An operator motion starts wherever the robot is (after an aborted run: anywhere), so its
path is checked like a validated step's (:func:`drma_hw.motion.clearance.first_collision`,
every pair kept apart along the whole setpoint stream). A straight joint move that would
collide is planned around with RRT-Connect (:func:`drma_hw.motion.plan_rrt`, the same
checker) and the RRT path's stream is checked again; when there is no way around, or the
motion is a Cartesian one (``move left=...``), it is refused with the colliding pair named —
nothing moves. A start configuration already within the margin of a contact is refused as
well: the check cannot tell a motion out of a contact from one into it (clear it by hand).
"""

from __future__ import annotations

import logging

import numpy as np

from ..collision import CollisionChecker, CollisionReport
from ..errors import PlanningError
from ..kinematics import RobotModel
from ..trajectory import JointTrajectory
from .clearance import SweptDistance, first_collision
from .limits import DEFAULT_PERIOD, plan_joint_move

log = logging.getLogger(__name__)

#: m; pairs closer than this count as colliding for operator motions (as the validator's 5 mm)
OPERATOR_MARGIN = 0.005
#: m; how much closer a pair may get between two checked samples (< OPERATOR_MARGIN)
OPERATOR_SPACING = 0.004


class CollisionError(PlanningError):
    """A motion would collide; ``pairs`` names the bodies (``report`` has the distances)."""

    def __init__(self, message: str, report: CollisionReport) -> None:
        self.report = report
        self.pairs = report.colliding
        super().__init__(message)


def _pairs(report: CollisionReport) -> str:
    return ", ".join(f"{a}–{b}" for a, b in report.colliding[:4]) + f" ({', '.join(report.groups)})"


def check_motion(
    robot: RobotModel,
    traj: JointTrajectory,
    checker: CollisionChecker,
    *,
    what: str = "motion",
    spacing: float = OPERATOR_SPACING,
    ignore: tuple[tuple[str, str], ...] = (),
) -> None:
    """Raise :class:`CollisionError` naming the pair if ``traj`` comes within the checker's
    margin of a collision anywhere along it (start included)."""
    hit = first_collision(traj.q, lambda q: checker.check(q, ignore), SweptDistance(robot), spacing)
    if hit.free:
        return
    t = hit.index * traj.dt
    if hit.index == 0 and np.allclose(hit.q, traj.q[0]):
        raise CollisionError(
            f"the {what} starts in collision: {_pairs(hit.report)} are within {checker.margin * 1000:.0f} mm; nothing was moved (clear the contact by hand)",
            hit.report,
        )
    raise CollisionError(f"the {what} would collide {t:.2f} s into it: {_pairs(hit.report)}; nothing was moved", hit.report)


def checked_joint_move(
    robot: RobotModel,
    q_start: np.ndarray,
    q_goal: np.ndarray,
    checker: CollisionChecker | None = None,
    period: float = DEFAULT_PERIOD,
    *,
    label: str = "move",
    around: bool = True,
    rrt_budget: float = 5.0,
    ignore: tuple[tuple[str, str], ...] = (),
) -> JointTrajectory:
    """A joint move from ``q_start`` to ``q_goal`` that keeps every pair apart: the straight
    line (:func:`plan_joint_move`) if its stream is free, else (``around``) RRT-Connect with
    the same checker, whose stream is checked again. ``checker`` None: the robot in its bare
    work cell (torso, chassis, table, the other arm) with :data:`OPERATOR_MARGIN`.

    Raises :class:`CollisionError` naming the pair when the move is refused."""
    desc = robot.description
    checker = checker or CollisionChecker(robot, margin=OPERATOR_MARGIN)
    traj = plan_joint_move(desc, q_start, q_goal, period, label=label)
    try:
        check_motion(robot, traj, checker, what=label, ignore=ignore)
        return traj
    except CollisionError as exc:
        if not around or checker.check(np.asarray(q_start, float), ignore).colliding:
            raise
        straight = exc
    goal_report = checker.check(np.asarray(q_goal, float), ignore)
    if goal_report.colliding:
        raise CollisionError(f"the {label} ends in collision: {_pairs(goal_report)}; nothing was moved", goal_report)
    if ignore:  # plan_rrt checks every pair; a contact the caller allows cannot be expressed there
        raise straight
    from .rrt import plan_rrt

    log.info("%s: the straight joint move collides (%s), planning around it with RRT-Connect", label, straight)
    plan = plan_rrt(robot, np.asarray(q_start, float), q_goal=np.asarray(q_goal, float), checker=checker, period=period, time_budget=rrt_budget)
    if not plan.success or plan.trajectory is None:
        raise CollisionError(f"{straight}; RRT-Connect found no way around it ({plan.reason})", straight.report)
    traj = JointTrajectory(plan.trajectory.dt, plan.trajectory.q, plan.trajectory.dq, None, label, {"planner": "rrt-connect", "waypoints": len(plan.path)})
    check_motion(robot, traj, checker, what=f"{label} (RRT-Connect)", ignore=ignore)
    return traj


__all__ = ["CollisionError", "OPERATOR_MARGIN", "OPERATOR_SPACING", "check_motion", "checked_joint_move"]
