"""RRT-Connect baseline: collision-free, inside the limits, timed by ruckig, ends on the goals."""

from __future__ import annotations

import numpy as np
import pytest

from drma_hw.collision import CollisionChecker, Obstacle
from drma_hw.description import SIDES
from drma_hw.errors import PlanningError
from drma_hw.kinematics import tool_poses
from drma_hw.motion import plan_rrt
from drma_hw.motion.compare import grasp_goals


def test_rrt_grasp_is_collision_free_timed_and_on_goal(robot, desc) -> None:
    goals = grasp_goals(robot, desc.home)
    checker = CollisionChecker(robot)
    plan = plan_rrt(robot, desc.home, goals, checker=checker, seed=3)
    assert plan.success, plan.reason
    traj = plan.trajectory
    assert traj is not None and traj.dt == pytest.approx(0.004)
    np.testing.assert_array_equal(traj.q[0], desc.home)
    np.testing.assert_allclose(traj.q[-1], plan.q_goal)
    assert np.all(traj.q >= desc.lower) and np.all(traj.q <= desc.upper)
    assert np.all(np.abs(traj.dq) <= desc.velocity_limit * (1 + 1e-9))
    assert checker.check_path(traj.q[::10]) is None
    final = tool_poses(robot, robot.create_data(), traj.q[-1])
    for side in SIDES:
        assert np.linalg.norm(final[side][:3, 3] - goals[side][:3, 3]) < 1e-3


def test_rrt_goes_around_an_obstacle(robot, desc) -> None:
    # Swing the left upper arm (left_2 by 0.6 rad); a ball halfway along the cup's way.
    q_goal = desc.home.copy()
    q_goal[desc.index("left_2")] += 0.6
    line = np.linspace(desc.home, q_goal, 50)
    pose = np.eye(4)
    pose[:3, 3] = tool_poses(robot, robot.create_data(), line[25])["left"][:3, 3]
    checker = CollisionChecker(robot, [Obstacle("ball", "sphere", (0.03,), pose)])
    assert checker.check(desc.home).collision_free and checker.check(q_goal).collision_free
    assert checker.check_path(line) is not None  # the direct move hits it
    plan = plan_rrt(robot, desc.home, q_goal=q_goal, checker=checker, seed=1, time_budget=10.0)
    assert plan.success, plan.reason
    assert len(plan.path) > 2
    assert checker.check_path(plan.trajectory.q[::5]) is None


def test_goal_in_collision_is_refused(robot, desc) -> None:
    # Into the table top.
    goals = grasp_goals(robot, desc.home, sides=("left",), forward=0.1, down=0.25)
    with pytest.raises(PlanningError, match="collision|IK"):
        plan_rrt(robot, desc.home, goals)
    with pytest.raises(PlanningError, match="goal poses or a goal configuration"):
        plan_rrt(robot, desc.home)
