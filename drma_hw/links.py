"""The robot as a tree of links, derived once from the description.

pinocchio, the URDF writer and the MJCF writer all walk this same tree, so link names, joint
names, placements, collision capsules and inertias cannot disagree between them.

Link names: ``base_link`` (chassis, fixed to the world at the base pose), ``torso_link``
(after the ``torso`` joint), ``<side>_link_<k>`` (after joint ``<side>_<k>``) and the
massless ``<side>_tool`` frame at each suction cup tip.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from .description import Capsule, JointSpec, RobotDescription, SIDES

# Inertia of a massless frame link is never used; this keeps writers free of None checks.
_EPS = 1e-12


@dataclass(frozen=True)
class Link:
    """One rigid body of the tree."""

    name: str
    parent: str | None  # parent link name; None for the root (attached to the world)
    joint: JointSpec | None  # revolute joint about this link's z axis; None = fixed
    placement: np.ndarray  # 4×4, parent link frame → this link frame at q = 0
    capsule: Capsule | None  # collision/visual capsule in this link frame
    mass: float  # kg; 0 for pure frames (tool)

    @property
    def joint_name(self) -> str:
        return self.joint.name if self.joint is not None else f"{self.name}_fixed"


def z_aligned_rotation(direction: np.ndarray) -> np.ndarray:
    """A rotation matrix whose z axis points along ``direction`` (any roll)."""
    z = np.asarray(direction, dtype=float)
    n = np.linalg.norm(z)
    if n < 1e-12:
        return np.eye(3)
    z = z / n
    helper = np.array([1.0, 0.0, 0.0]) if abs(z[0]) < 0.9 else np.array([0.0, 1.0, 0.0])
    x = np.cross(helper, z)
    x /= np.linalg.norm(x)
    y = np.cross(z, x)
    return np.column_stack([x, y, z])


def capsule_inertia(capsule: Capsule | None, mass: float) -> tuple[np.ndarray, np.ndarray]:
    """Centre of mass and 3×3 inertia (about the CoM, link frame) of a solid cylinder
    approximating the capsule. A zero-length capsule is a solid sphere."""
    if capsule is None or mass <= 0.0:
        return np.zeros(3), np.eye(3) * _EPS
    a, b, r = np.asarray(capsule.start), np.asarray(capsule.end), capsule.radius
    length = float(np.linalg.norm(b - a))
    com = 0.5 * (a + b)
    if length < 1e-9:
        return com, np.eye(3) * (0.4 * mass * r * r)
    ixx = mass * (3.0 * r * r + length * length) / 12.0
    izz = 0.5 * mass * r * r
    R = z_aligned_rotation(b - a)
    return com, R @ np.diag([ixx, ixx, izz]) @ R.T


def link_tree(desc: RobotDescription) -> tuple[Link, ...]:
    """All links in parent-before-child order: base, torso, left chain, right chain, tools."""
    links = [
        Link("base_link", None, None, desc.base.matrix(), None, 0.0),
        Link("torso_link", "base_link", desc.joint(desc.torso_joint), np.eye(4), desc.torso_capsule, desc.torso_mass),
    ]
    for side in SIDES:
        arm = desc.arms[side]
        placements = [row.placement() for row in arm.dh]
        placements[0] = arm.mount.matrix() @ placements[0]
        tool = arm.tool.matrix()
        parent = "torso_link"
        for k, row in enumerate(arm.dh):
            # The link runs from this joint's origin to the next joint's origin, whose
            # position in this frame does not depend on the next joint angle.
            if k + 1 < len(arm.dh):
                end = placements[k + 1][:3, 3]
            else:
                # Last link ends at the cup tip, pulled back by the radius so the tip itself
                # can touch what it grasps without the capsule reporting a collision.
                tip = tool[:3, 3]
                n = np.linalg.norm(tip)
                end = tip * max(0.0, 1.0 - row.radius / n) if n > 0 else tip
            capsule = Capsule((0.0, 0.0, 0.0), (float(end[0]), float(end[1]), float(end[2])), row.radius)
            name = arm.link_names[k]
            links.append(Link(name, parent, desc.joint(row.joint), placements[k], capsule, row.mass))
            parent = name
        links.append(Link(arm.tool_frame, parent, None, tool, None, 0.0))
    return tuple(links)
