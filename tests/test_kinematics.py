"""Kinematics: the pinocchio model, the exported URDF and the exported MJCF agree; the
Jacobian derivative term is right; IK round-trips and admits failure; the arms mirror;
collisions are found where arms cross and not at home."""

from __future__ import annotations

import mujoco
import numpy as np
import pinocchio as pin
import pytest

from drma_hw.collision import CollisionChecker, Obstacle
from drma_hw.kinematics import (
    pose_error,
    solve_ik,
    tool_jacobian,
    tool_jdot_qdot,
    tool_poses,
    kinematic_state,
)
from drma_hw.mjcf import robot_mjcf
from drma_hw.urdf import robot_urdf

N_PARITY = 1000
SIDES = ("left", "right")


def random_configurations(desc, n: int, seed: int) -> np.ndarray:
    return np.random.default_rng(seed).uniform(desc.lower, desc.upper, size=(n, desc.n_joints))


def rot_err(Ra: np.ndarray, Rb: np.ndarray) -> float:
    return float(np.linalg.norm(pin.log3(Ra.T @ Rb)))


def test_fk_and_jacobian_match_exported_mjcf(desc, robot):
    m = mujoco.MjModel.from_xml_string(robot_mjcf(desc))
    d = mujoco.MjData(m)
    assert [m.joint(i).name for i in range(m.njnt)] == list(desc.joint_names)
    assert [m.actuator(i).name for i in range(m.nu)] == list(desc.joint_names)
    sites = {s: mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_SITE, f"{s}_tool") for s in SIDES}
    data = robot.create_data()
    worst_p = worst_r = worst_j = 0.0
    jp, jr = np.zeros((3, m.nv)), np.zeros((3, m.nv))
    for q in random_configurations(desc, N_PARITY, seed=1):
        d.qpos[:] = q
        mujoco.mj_kinematics(m, d)
        mujoco.mj_comPos(m, d)
        poses = tool_poses(robot, data, q)
        for side, sid in sites.items():
            worst_p = max(worst_p, np.linalg.norm(d.site_xpos[sid] - poses[side][:3, 3]))
            worst_r = max(worst_r, rot_err(d.site_xmat[sid].reshape(3, 3), poses[side][:3, :3]))
            mujoco.mj_jacSite(m, d, jp, jr, sid)
            J = tool_jacobian(robot, data, q, side)
            worst_j = max(worst_j, np.abs(J - np.vstack([jp, jr])).max())
    assert worst_p <= 1e-9 and worst_r <= 1e-9 and worst_j <= 1e-9, (worst_p, worst_r, worst_j)


def test_fk_and_jacobian_match_exported_urdf(desc, robot):
    m = pin.buildModelFromXML(robot_urdf(desc))
    assert tuple(m.names[1:]) == desc.joint_names
    dm = m.createData()
    data = robot.create_data()
    fids = {s: m.getFrameId(f"{s}_tool") for s in SIDES}
    worst_p = worst_r = worst_j = 0.0
    for q in random_configurations(desc, N_PARITY, seed=2):
        pin.computeJointJacobians(m, dm, q)
        pin.updateFramePlacements(m, dm)
        poses = tool_poses(robot, data, q)
        for side, fid in fids.items():
            M = dm.oMf[fid]
            worst_p = max(worst_p, np.linalg.norm(M.translation - poses[side][:3, 3]))
            worst_r = max(worst_r, rot_err(M.rotation, poses[side][:3, :3]))
            J_urdf = pin.getFrameJacobian(m, dm, fid, pin.LOCAL_WORLD_ALIGNED)
            worst_j = max(worst_j, np.abs(J_urdf - tool_jacobian(robot, data, q, side)).max())
    assert worst_p <= 1e-9 and worst_r <= 1e-9 and worst_j <= 1e-9, (worst_p, worst_r, worst_j)


def test_jdot_qdot_matches_finite_differences(desc, robot):
    data = robot.create_data()
    rng = np.random.default_rng(3)
    h = 1e-6
    for q in random_configurations(desc, 50, seed=4):
        v = rng.uniform(-1.0, 1.0, desc.n_joints)
        for side in SIDES:
            # d/dt (J(q(t)) v) at constant v, central differences along q̇ = v.
            fd = (tool_jacobian(robot, data, q + h * v, side) @ v - tool_jacobian(robot, data, q - h * v, side) @ v) / (2 * h)
            np.testing.assert_allclose(tool_jdot_qdot(robot, data, q, v, side), fd, atol=1e-6)
        # The planner's one-pass state agrees with the single-purpose functions.
        ks = kinematic_state(robot, data, q, v)
        for side in SIDES:
            np.testing.assert_allclose(ks.jdot_qdot[side], tool_jdot_qdot(robot, data, q, v, side), atol=1e-12)
            np.testing.assert_allclose(ks.jacobians[side], tool_jacobian(robot, data, q, side), atol=1e-12)


def test_ik_round_trip(desc, robot):
    data = robot.create_data()
    rng = np.random.default_rng(5)
    qs = random_configurations(desc, 500, seed=6)
    ok = 0
    for q_true in qs:
        side = SIDES[int(rng.integers(2))]
        T_goal = tool_poses(robot, data, q_true)[side]
        res = solve_ik(robot, data, side, T_goal, desc.home, seeds=10, rng=rng)
        p_err, r_err = pose_error(tool_poses(robot, data, res.q)[side], T_goal)
        assert desc.within_limits(res.q)  # always, success or not
        if res.success:
            assert p_err <= 1e-4 and r_err <= 1e-3  # success means what it says
            ok += 1
    assert ok / len(qs) >= 0.99, f"IK succeeded on {ok}/{len(qs)}"


def test_ik_with_locked_torso_keeps_torso(desc, robot):
    data = robot.create_data()
    q_true = desc.home.copy()
    q_true[desc.arm_indices("left")] += 0.2
    T_goal = tool_poses(robot, data, q_true)["left"]
    start = desc.home.copy()
    res = solve_ik(robot, data, "left", T_goal, start, lock_torso=True)
    assert res.success
    assert res.q[desc.index("torso")] == start[desc.index("torso")]
    np.testing.assert_array_equal(res.q[desc.arm_indices("right")], start[desc.arm_indices("right")])


def test_ik_axis_mode_leaves_yaw_free(desc, robot):
    data = robot.create_data()
    T_goal = tool_poses(robot, data, desc.home)["right"].copy()
    T_goal[:3, 3] += [0.10, 0.05, -0.08]
    T_goal[:3, :3] = T_goal[:3, :3] @ pin.utils.rotate("z", 1.0)  # yaw about the cup: irrelevant
    res = solve_ik(robot, data, "right", T_goal, desc.home, orientation="axis")
    assert res.success
    T = tool_poses(robot, data, res.q)["right"]
    assert np.linalg.norm(T[:3, 3] - T_goal[:3, 3]) <= 1e-4
    assert np.dot(T[:3, 2], [0, 0, -1]) > np.cos(1e-3)  # cup still points straight down


def test_unreachable_pose_reports_failure(desc, robot):
    data = robot.create_data()
    T_goal = np.eye(4)
    T_goal[:3, 3] = [1.6, 0.2, 1.0]  # 1.5 m from the shoulder; the arm reaches about 0.73 m
    res = solve_ik(robot, data, "left", T_goal, desc.home, seeds=4)
    assert not res.success
    assert res.position_error > 0.5
    assert desc.within_limits(res.q)


def mirror(desc, q: np.ndarray) -> np.ndarray:
    """The mirrored configuration (documented in the TOML): q_r = c − q_l, torso → −torso."""
    li, ri = desc.arm_indices("left"), desc.arm_indices("right")
    c = desc.home[li] + desc.home[ri]
    out = np.empty_like(q)
    out[desc.index("torso")] = -q[desc.index("torso")]
    out[li] = c - q[ri]
    out[ri] = c - q[li]
    return out


def test_arms_are_mirror_images(desc, robot):
    data = robot.create_data()
    S = np.diag([1.0, -1.0, 1.0])
    for q in random_configurations(desc, 200, seed=7):
        poses = tool_poses(robot, data, q)
        mirrored = tool_poses(robot, data, mirror(desc, q))
        for a, b in (("left", "right"), ("right", "left")):
            np.testing.assert_allclose(mirrored[a][:3, 3], S @ poses[b][:3, 3], atol=1e-12)
            np.testing.assert_allclose(mirrored[a][:3, :3], S @ poses[b][:3, :3] @ S, atol=1e-12)
    # And the limits mirror too: the mirrored range of every left joint is the right one.
    li, ri = desc.arm_indices("left"), desc.arm_indices("right")
    c = desc.home[li] + desc.home[ri]
    np.testing.assert_allclose(desc.lower[ri], c - desc.upper[li], atol=2e-3)
    np.testing.assert_allclose(desc.upper[ri], c - desc.lower[li], atol=2e-3)


@pytest.fixture(scope="module")
def checker(robot):
    return CollisionChecker(robot)


def test_home_is_collision_free(desc, checker):
    report = checker.check(desc.home)
    assert report.collision_free, report.describe()
    assert report.min_distance > 0.02


def test_crossed_forearms_collide(desc, robot, checker):
    data = robot.create_data()
    q = desc.home.copy()
    # Each cup reaches across the midline, at the same height: the forearms must cross.
    for side, y in (("left", -0.12), ("right", 0.12)):
        T = tool_poses(robot, data, desc.home)[side].copy()
        T[:3, 3] = [0.42, y, 0.95]
        res = solve_ik(robot, data, side, T, q, orientation="axis", lock_torso=True)
        assert res.success
        q = res.q
    report = checker.check(q)
    assert "arm-arm" in report.groups, report.describe()
    names = {n for pair in report.colliding for n in pair}
    assert names & {"left_link_4", "left_link_6", "left_link_7"} and names & {"right_link_4", "right_link_6", "right_link_7"}
    assert report.min_distance < 0


def test_objects_are_checked_and_movable(desc, robot):
    data = robot.create_data()
    tip = tool_poses(robot, data, desc.home)["left"][:3, 3]
    pose = np.eye(4)
    pose[:3, 3] = tip - [0.0, 0.0, 0.03]  # a bottle right under the cup... touching the wrist
    checker = CollisionChecker(robot, [Obstacle("bottle_1", "cylinder", (0.03, 0.12), pose)])
    report = checker.check(desc.home)
    assert ("left_link_7", "bottle_1") in report.colliding
    assert "arm-object" in report.groups
    # The validator can ignore the object the cup is holding...
    assert checker.check(desc.home, ignore={("left_link_7", "bottle_1"), ("left_link_6", "bottle_1")}).collision_free
    # ...and objects move without rebuilding the checker.
    pose[:3, 3] = [0.6, 0.0, 0.81]
    checker.set_object_pose("bottle_1", pose)
    assert checker.check(desc.home).collision_free


def test_bad_configuration_is_a_clear_error(desc, robot):
    from drma_hw.errors import KinematicsError

    data = robot.create_data()
    with pytest.raises(KinematicsError, match="shape"):
        tool_poses(robot, data, np.zeros(14))
    q = desc.home.copy()
    q[3] = np.nan
    with pytest.raises(KinematicsError, match="non-finite"):
        tool_poses(robot, data, q)
