"""Algorithm 2 on both arms: convergence, limits, NaN-freedom, and the improved model's lower speeds."""

from __future__ import annotations

import math

import numpy as np
import pytest

from drma_hw.description import SIDES
from drma_hw.errors import PlanningError
from drma_hw.kinematics import tool_poses
from drma_hw.motion import AttractorParams, plan_cartesian
from drma_hw.motion.compare import grasp_goals
from drma_hw.motion.planner import pose_deviation


def _random_goal_pairs(robot, desc, n: int, seed: int, spread: float = 0.3):
    """Reachable by construction: both tool poses of a random configuration near home."""
    rng = np.random.default_rng(seed)
    data = robot.create_data()
    for _ in range(n):
        q_goal = np.clip(desc.home + rng.uniform(-spread, spread, desc.n_joints), desc.lower, desc.upper)
        yield tool_poses(robot, data, q_goal)


def test_100_random_goal_pairs_converge_inside_limits_and_improved_is_slower(robot, desc) -> None:
    plain_params = AttractorParams.plain()
    for goals in _random_goal_pairs(robot, desc, 100, seed=1):
        improved = plan_cartesian(robot, desc.home, goals)
        plain = plan_cartesian(robot, desc.home, goals, plain_params)
        for plan in (improved, plain):
            assert plan.success, plan.reason
            assert np.all(np.isfinite(plan.q)) and np.all(np.isfinite(plan.dq))
            assert np.all(plan.q >= desc.lower) and np.all(plan.q <= desc.upper)
            for side in SIDES:
                assert plan.position_error[side] <= 1e-3 and plan.rotation_error[side] <= 1e-2
        assert np.abs(improved.dq).max() < np.abs(plain.dq).max()


def test_paper_grasp_converges_and_streams_within_limits(robot, desc) -> None:
    goals = grasp_goals(robot, desc.home)
    plan = plan_cartesian(robot, desc.home, goals)
    assert plan and "converged" in plan.reason
    # The final configuration really puts both cups on their goals (independent FK).
    final = tool_poses(robot, robot.create_data(), plan.q_final)
    for side in SIDES:
        assert np.linalg.norm(final[side][:3, 3] - goals[side][:3, 3]) <= 1e-3
    traj = plan.trajectory()
    assert traj.dt == pytest.approx(0.004)
    np.testing.assert_allclose(traj.q[-1], plan.q_final)
    assert np.all(np.abs(traj.dq) <= desc.velocity_limit)


@pytest.mark.parametrize(("constraint", "model"), [("tanh", "tanh"), ("none", "plain"), ("arctan", "arctan")])
def test_tool_moves_like_the_papers_virtual_mass(robot, desc, constraint, model) -> None:
    # A pure 0.12 m forward goal: q̈ = J⁺(p̈ − J̇q̇) realises p̈ = M⁻¹f_a exactly, so each tool
    # coordinate follows the 1-D attractor with the paper's Cartesian parameters.
    from drma_hw.motion import attractor_1d

    goals = grasp_goals(robot, desc.home, forward=0.12, down=0.0)
    plan = plan_cartesian(robot, desc.home, goals, AttractorParams(constraint=constraint))
    assert plan.success
    x = plan.tool_poses["left"][:, 0, 3] - plan.tool_poses["left"][0, 0, 3]
    ref = attractor_1d(model, 0.0, 0.12, alpha=4.0, beta=0.25, mu=0.5, c=1.0, dt=plan.dt, duration=plan.duration)
    n = min(len(x), len(ref.y))
    assert np.abs(x[:n] - ref.y[:n]).max() < 1e-4  # m
    yz = plan.tool_poses["left"][:, 1:3, 3] - plan.tool_poses["left"][0, 1:3, 3]
    assert np.abs(yz).max() < 1e-4  # the other coordinates stay put


def test_an_arm_without_a_goal_holds_its_pose(robot, desc) -> None:
    goals = grasp_goals(robot, desc.home, sides=("left",))
    plan = plan_cartesian(robot, desc.home, goals)
    assert plan.success
    start = tool_poses(robot, robot.create_data(), desc.home)["right"]
    drift = np.linalg.norm(plan.tool_poses["right"][:, :3, 3] - start[:3, 3], axis=1)
    assert drift.max() < 2e-3  # m, while the torso and the left arm move
    assert plan.errors["right"][:, 1].max() < 1e-2


@pytest.mark.parametrize("orientation", ["axis", "none"])
def test_relaxed_orientation_modes_converge(robot, desc, orientation) -> None:
    goals = grasp_goals(robot, desc.home)
    for G in goals.values():  # a large yaw about the cup axis, which "axis" and "none" ignore, and a tilt
        c, s = math.cos(2.5), math.sin(2.5)
        t = 0.15
        tilt = np.array([[1, 0, 0], [0, math.cos(t), -math.sin(t)], [0, math.sin(t), math.cos(t)]])
        G[:3, :3] = G[:3, :3] @ tilt @ np.array([[c, -s, 0], [s, c, 0], [0, 0, 1]])
    plan = plan_cartesian(robot, desc.home, goals, orientation=orientation)
    assert plan.success, plan.reason
    if orientation == "axis":
        final = tool_poses(robot, robot.create_data(), plan.q_final)
        for side in SIDES:
            assert final[side][:3, 2] @ goals[side][:3, 2] > math.cos(1e-2)


def test_unreachable_goal_returns_a_clear_failure_inside_limits(robot, desc) -> None:
    goals = grasp_goals(robot, desc.home, forward=1.5, down=0.0)  # 1.5 m beyond the reach
    plan = plan_cartesian(robot, desc.home, goals, AttractorParams(time_limit=30.0))
    assert not plan and "did not converge" in plan.reason and "mm" in plan.reason
    assert np.all(np.isfinite(plan.q))
    assert np.all(plan.q >= desc.lower) and np.all(plan.q <= desc.upper)
    with pytest.raises(PlanningError, match="did not reach"):
        plan.trajectory()


def test_goal_past_a_joint_limit_is_approached_without_leaving_the_limits(robot, desc) -> None:
    # Goals from configurations with joints beyond their limits: pulls joints into the limits.
    j = desc.index("left_4")
    for extra in (0.3, 0.8):
        q_far = desc.home.copy()
        q_far[j] = desc.upper[j] + extra
        q_far[desc.index("right_4")] = desc.lower[desc.index("right_4")] - extra
        goals = tool_poses(robot, robot.create_data(), q_far)
        start = desc.home.copy()
        start[j] = desc.upper[j] - 0.05  # start inside the limit margin, heading out
        plan = plan_cartesian(robot, start, goals, AttractorParams(time_limit=20.0))
        assert np.all(np.isfinite(plan.q))
        assert np.all(plan.q >= desc.lower) and np.all(plan.q <= desc.upper)
        assert plan.success or "did not converge" in plan.reason


def test_singular_stretched_arm_stays_finite(robot, desc) -> None:
    # Straight down from the shoulder, at the edge of the reach: the arm Jacobian loses rank.
    goals = grasp_goals(robot, desc.home, forward=0.0, down=0.6)
    plan = plan_cartesian(robot, desc.home, goals, AttractorParams(time_limit=20.0))
    assert np.all(np.isfinite(plan.q)) and np.all(np.isfinite(plan.dq))
    assert np.all(plan.q >= desc.lower) and np.all(plan.q <= desc.upper)
    assert np.all(np.abs(plan.dq) <= desc.velocity_limit + 1e-12)


def test_pose_deviation_is_the_paper_zyx_error() -> None:
    T = np.eye(4)
    G = np.eye(4)
    G[:3, 3] = [0.1, -0.2, 0.3]
    yaw = 0.3
    G[:3, :3] = [[math.cos(yaw), -math.sin(yaw), 0], [math.sin(yaw), math.cos(yaw), 0], [0, 0, 1]]
    X, W = pose_deviation(T, G)
    np.testing.assert_allclose(X, [0.1, -0.2, 0.3])
    np.testing.assert_allclose(W, [0.0, 0.0, yaw], atol=1e-12)  # (γ, β, α) about (x, y, z)


def test_bad_input_is_refused(robot, desc) -> None:
    goals = grasp_goals(robot, desc.home)
    with pytest.raises(PlanningError, match="unknown arm"):
        plan_cartesian(robot, desc.home, {"middle": goals["left"]})
    bad = goals["left"].copy()
    bad[:3, :3] *= 2.0
    with pytest.raises(PlanningError, match="not a rotation"):
        plan_cartesian(robot, desc.home, {"left": bad})
    q = desc.home.copy()
    q[3] = desc.upper[3] + 0.5
    with pytest.raises(PlanningError, match="outside the limits"):
        plan_cartesian(robot, q, goals)
    with pytest.raises(PlanningError, match="alpha"):
        plan_cartesian(robot, desc.home, goals, AttractorParams(alpha=-1.0))
    with pytest.raises(PlanningError, match="orientation"):
        plan_cartesian(robot, desc.home, goals, orientation="roll")  # type: ignore[arg-type]  # a mode that does not exist, on purpose
