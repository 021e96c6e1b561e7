"""Kinematics of the dual-arm robot on pinocchio.

The math first::

    oMtool(q)           forward kinematics of a suction-cup frame (world frame)
    J(q)    = ∂v/∂q̇     6×15 frame Jacobian, LOCAL_WORLD_ALIGNED: rows [v; ω] at the tool
                        origin, expressed in world axes; the torso column is shared
    J̇q̇                 the velocity-product term, so that a = J q̈ + J̇ q̇
    IK                  damped least squares  Δq = Jᵀ(J Jᵀ + λ²I)⁻¹ e, clamped to the limits

As in pinocchio's own examples, the model (:class:`RobotModel`, immutable) and the data
(``pin.Data``, scratch space, one per thread) are kept apart; every function takes both.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Literal

import numpy as np
import pinocchio as pin

from .description import RobotDescription, SIDES
from .errors import KinematicsError
from .links import Link, capsule_inertia, link_tree

WORLD = pin.ReferenceFrame.LOCAL_WORLD_ALIGNED


@dataclass(frozen=True)
class RobotModel:
    """A pinocchio model built from the description, with named handles into it."""

    description: RobotDescription
    model: pin.Model = field(repr=False)
    links: tuple[Link, ...] = field(repr=False)
    tool_frame_ids: dict[str, int]

    @property
    def nq(self) -> int:
        return self.model.nq

    def create_data(self) -> pin.Data:
        return self.model.createData()

    def chain_mask(self, side: str) -> np.ndarray:
        """Boolean mask over q of the joints that move ``side``'s tool (torso + arm)."""
        mask = np.zeros(self.nq, dtype=bool)
        mask[self.description.chain_indices(side)] = True
        return mask


def _se3(T: np.ndarray) -> pin.SE3:
    return pin.SE3(np.ascontiguousarray(T[:3, :3]), np.ascontiguousarray(T[:3, 3]))


def build_model(desc: RobotDescription) -> RobotModel:
    """Build the pinocchio model: 15 revolute-z joints in description order, a BODY frame per
    link and an OP frame per suction cup tip, with the same names as the URDF and MJCF."""
    model = pin.Model()
    model.name = desc.name
    links = link_tree(desc)
    # Each link's frame, as (parent joint id, placement in that joint's frame).
    where: dict[str, tuple[int, pin.SE3]] = {}
    frame_of: dict[str, int] = {}
    tools: dict[str, int] = {}
    for link in links:
        if link.parent is None:
            parent_joint, parent_M = 0, pin.SE3.Identity()
            parent_frame = 0
        else:
            parent_joint, parent_M = where[link.parent]
            parent_frame = frame_of[link.parent]
        M = parent_M * _se3(link.placement)
        if link.joint is not None:
            j = link.joint
            jid = model.addJoint(
                parent_joint,
                pin.JointModelRZ(),
                M,
                j.name,
                np.array([1e3]),
                np.array([j.velocity]),
                np.array([j.lower]),
                np.array([j.upper]),
            )
            com, inertia = capsule_inertia(link.capsule, link.mass)
            model.appendBodyToJoint(jid, pin.Inertia(link.mass, com, inertia), pin.SE3.Identity())
            jframe = model.addFrame(pin.Frame(j.name, jid, parent_frame, pin.SE3.Identity(), pin.FrameType.JOINT))
            frame_of[link.name] = model.addFrame(pin.Frame(link.name, jid, jframe, pin.SE3.Identity(), pin.FrameType.BODY))
            where[link.name] = (jid, pin.SE3.Identity())
        else:
            ftype = pin.FrameType.OP_FRAME if link.name.endswith("_tool") else pin.FrameType.BODY
            frame_of[link.name] = model.addFrame(pin.Frame(link.name, parent_joint, parent_frame, M, ftype))
            where[link.name] = (parent_joint, M)
            if ftype == pin.FrameType.OP_FRAME:
                tools[link.name.removesuffix("_tool")] = frame_of[link.name]
    names = tuple(model.names[1:])
    if names != desc.joint_names:  # guards the q ordering contract used everywhere
        raise KinematicsError(f"pinocchio joint order {names} differs from description order {desc.joint_names}")
    return RobotModel(description=desc, model=model, links=links, tool_frame_ids=tools)


def _check_q(robot: RobotModel, q: np.ndarray, name: str = "q") -> np.ndarray:
    q = np.asarray(q, dtype=float)
    if q.shape != (robot.nq,):
        raise KinematicsError(f"{name} must have shape ({robot.nq},), got {q.shape}")
    if not np.all(np.isfinite(q)):
        raise KinematicsError(f"{name} contains non-finite values: {q}")
    return q


# --------------------------------------------------------------------------- FK / Jacobians
def tool_pose(robot: RobotModel, data: pin.Data, q: np.ndarray, side: str) -> np.ndarray:
    """World pose (4×4) of the suction cup tip of ``side``."""
    q = _check_q(robot, q)
    fid = robot.tool_frame_ids[side]
    pin.forwardKinematics(robot.model, data, q)
    return pin.updateFramePlacement(robot.model, data, fid).homogeneous


def tool_poses(robot: RobotModel, data: pin.Data, q: np.ndarray) -> dict[str, np.ndarray]:
    """World poses of both tool frames from one forward pass."""
    q = _check_q(robot, q)
    pin.forwardKinematics(robot.model, data, q)
    return {s: pin.updateFramePlacement(robot.model, data, fid).homogeneous for s, fid in robot.tool_frame_ids.items()}


def tool_jacobian(robot: RobotModel, data: pin.Data, q: np.ndarray, side: str) -> np.ndarray:
    """6×nq Jacobian of the tool frame, LOCAL_WORLD_ALIGNED, rows [linear; angular]."""
    q = _check_q(robot, q)
    return pin.computeFrameJacobian(robot.model, data, q, robot.tool_frame_ids[side], WORLD)


def tool_jdot_qdot(robot: RobotModel, data: pin.Data, q: np.ndarray, v: np.ndarray, side: str) -> np.ndarray:
    """J̇(q, q̇)·q̇ of the tool frame (6,), consistent with :func:`tool_jacobian`."""
    q = _check_q(robot, q)
    v = _check_q(robot, v, "v")
    pin.computeJointJacobiansTimeVariation(robot.model, data, q, v)
    Jdot = pin.getFrameJacobianTimeVariation(robot.model, data, robot.tool_frame_ids[side], WORLD)
    return Jdot @ v


@dataclass
class KinematicState:
    """Everything the dual-arm planner needs at one configuration, from one pass."""

    poses: dict[str, np.ndarray]  # side -> 4×4 world pose
    jacobians: dict[str, np.ndarray]  # side -> 6×nq
    jdot_qdot: dict[str, np.ndarray]  # side -> (6,)


def kinematic_state(robot: RobotModel, data: pin.Data, q: np.ndarray, v: np.ndarray) -> KinematicState:
    """Poses, Jacobians and J̇q̇ of both tools in one pinocchio pass (the planner's hot path)."""
    model = robot.model
    pin.computeJointJacobiansTimeVariation(model, data, q, v)  # also runs FK and the Jacobians
    pin.updateFramePlacements(model, data)
    poses, jac, jdq = {}, {}, {}
    for side, fid in robot.tool_frame_ids.items():
        poses[side] = data.oMf[fid].homogeneous
        jac[side] = pin.getFrameJacobian(model, data, fid, WORLD)
        jdq[side] = pin.getFrameJacobianTimeVariation(model, data, fid, WORLD) @ v
    return KinematicState(poses, jac, jdq)


# --------------------------------------------------------------------------- pose errors
def rotation_angle(R: np.ndarray) -> float:
    """Angle (rad) of a rotation matrix, robust near 0 and π."""
    return float(np.linalg.norm(pin.log3(R)))


def pose_error(T_current: np.ndarray, T_goal: np.ndarray) -> tuple[float, float]:
    """Position error (m) and rotation error (rad) between two poses."""
    dp = float(np.linalg.norm(T_goal[:3, 3] - T_current[:3, 3]))
    return dp, rotation_angle(T_current[:3, :3].T @ T_goal[:3, :3])


# --------------------------------------------------------------------------- IK
OrientationMode = Literal["full", "axis", "none"]


@dataclass(frozen=True)
class IKResult:
    """Outcome of an IK query. ``success`` is False unless both residuals are in tolerance."""

    success: bool
    q: np.ndarray
    position_error: float  # m
    rotation_error: float  # rad (for mode "axis": angle between the tool z axes)
    iterations: int
    seed_index: int  # which seed produced q (-1 if none converged)

    def __bool__(self) -> bool:  # lets callers write `if ik(...):`
        return self.success


def _ik_error(T: np.ndarray, T_goal: np.ndarray, mode: OrientationMode) -> tuple[np.ndarray, float]:
    e_p = T_goal[:3, 3] - T[:3, 3]
    if mode == "full":
        e_w = pin.log3(T_goal[:3, :3] @ T[:3, :3].T)  # world-frame rotation error
        return np.concatenate([e_p, e_w]), float(np.linalg.norm(e_w))
    if mode == "axis":
        z, zg = T[:3, 2], T_goal[:3, 2]
        e_w = np.cross(z, zg)
        angle = float(np.arctan2(np.linalg.norm(e_w), np.dot(z, zg)))
        return np.concatenate([e_p, e_w]), angle
    return np.concatenate([e_p, np.zeros(3)]), 0.0


def solve_ik(
    robot: RobotModel,
    data: pin.Data,
    side: str,
    T_goal: np.ndarray,
    q_start: np.ndarray,
    *,
    orientation: OrientationMode = "full",
    lock_torso: bool = False,
    seeds: int = 8,
    rng: np.random.Generator | None = None,
    max_iterations: int = 200,
    position_tolerance: float = 1e-4,
    rotation_tolerance: float = 1e-3,
    damping: float = 1e-2,
) -> IKResult:
    """Damped-least-squares IK of one tool frame.

    Only the joints of ``side``'s chain move (and not the torso if ``lock_torso``); every other
    joint keeps its value from ``q_start``. Every iterate is clamped to the joint limits, so a
    returned ``q`` is always inside them. The first seed is ``q_start`` itself, further seeds
    are uniform random in the limits (seeded ``rng``). ``orientation``: ``"full"`` matches the
    whole rotation, ``"axis"`` only the tool z axis (suction: yaw about the cup is free),
    ``"none"`` position only.

    Returns the best attempt; ``success`` says whether it met both tolerances.
    """
    q_start = _check_q(robot, q_start, "q_start")
    T_goal = np.asarray(T_goal, dtype=float)
    if T_goal.shape != (4, 4) or not np.all(np.isfinite(T_goal)):
        raise KinematicsError(f"goal pose must be a finite 4×4 matrix, got shape {T_goal.shape}")
    if side not in SIDES:
        raise KinematicsError(f"unknown arm {side!r}; arms are {', '.join(SIDES)}")
    desc = robot.description
    lower, upper = desc.lower, desc.upper
    mask = robot.chain_mask(side)
    if lock_torso:
        mask[desc.index(desc.torso_joint)] = False
    cols = np.flatnonzero(mask)
    fid = robot.tool_frame_ids[side]
    rng = rng if rng is not None else np.random.default_rng(0)
    rows = slice(0, 6) if orientation != "none" else slice(0, 3)

    def descend(q: np.ndarray, iterations: int) -> tuple[bool, np.ndarray, float, float, int]:
        history: list[float] = []
        pos_err = rot_err = np.inf
        for it in range(1, iterations + 1):
            pin.forwardKinematics(robot.model, data, q)
            T = pin.updateFramePlacement(robot.model, data, fid).homogeneous
            e, rot_err = _ik_error(T, T_goal, orientation)
            pos_err = float(np.linalg.norm(e[:3]))
            if pos_err <= position_tolerance and rot_err <= rotation_tolerance:
                return True, q, pos_err, rot_err, it
            # A seed that has stopped improving (stuck against a limit or in a local
            # minimum) is abandoned early so the time goes to the next seed.
            history.append(pos_err + 0.1 * rot_err)
            if len(history) > 30 and history[-1] > 0.98 * history[-30] and history[-1] > 1e-2:
                break
            J = pin.computeFrameJacobian(robot.model, data, q, fid, WORLD)[:, cols]
            if orientation == "axis":
                z = T[:3, 2]
                J = J.copy()
                J[3:] = (np.eye(3) - np.outer(z, z)) @ J[3:]  # rotation about the cup axis is free
            J, e = J[rows], e[rows]
            # Damping grows with the error: fast far away, well-conditioned near singularities.
            lam2 = damping**2 + 1e-3 * float(e @ e)
            dq = J.T @ np.linalg.solve(J @ J.T + lam2 * np.eye(J.shape[0]), e)
            step = np.linalg.norm(dq)
            if step > 0.5:
                dq *= 0.5 / step
            q[cols] = np.clip(q[cols] + dq, lower[cols], upper[cols])
        return False, q, pos_err, rot_err, iterations

    best: IKResult | None = None
    for s in range(max(1, seeds)):
        q = np.clip(q_start, lower, upper)
        if s > 0:
            q[cols] = rng.uniform(lower[cols], upper[cols])
        ok, q, pos_err, rot_err, it = descend(q, max_iterations)
        if ok:
            return IKResult(True, q, pos_err, rot_err, it, s)
        if best is None or (pos_err + 0.1 * rot_err) < (best.position_error + 0.1 * best.rotation_error):
            best = IKResult(False, q.copy(), pos_err, rot_err, it, s)
    assert best is not None
    if best.position_error < 0.02:
        # Close but slow (typically sliding along a limit): polish the best attempt.
        ok, q, pos_err, rot_err, it = descend(best.q.copy(), 3 * max_iterations)
        best = IKResult(ok, q, pos_err, rot_err, best.iterations + it, best.seed_index)
    if not best.success:
        best = IKResult(False, best.q, best.position_error, best.rotation_error, best.iterations, -1)
    assert best is not None
    return best
