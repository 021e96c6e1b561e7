"""URDF export of the robot, for ROS users and any URDF tool.

Generated from the same link tree as the pinocchio model and the MJCF, so link and joint
names match. The world-fixed ``base_link`` is the root; the base pose in the world is the
origin of the fixed joint ``world_to_base`` from a ``world`` link.
"""

from __future__ import annotations

import xml.etree.ElementTree as ET

import numpy as np
import pinocchio as pin

from .description import RobotDescription
from .links import capsule_inertia, link_tree, z_aligned_rotation


def _f(values: np.ndarray | tuple[float, ...]) -> str:
    # repr-precision floats: the exported model must reproduce FK to 1e-9 and better.
    return " ".join(repr(float(v)) for v in values)


def _n(value: float) -> str:
    return repr(float(value))


def _origin(parent: ET.Element, T: np.ndarray) -> None:
    ET.SubElement(parent, "origin", xyz=_f(T[:3, 3]), rpy=_f(pin.rpy.matrixToRpy(T[:3, :3])))


def _capsule_geometry(parent: ET.Element, tag: str, start: np.ndarray, end: np.ndarray, radius: float) -> None:
    # URDF has no capsule; a cylinder plus two end spheres is the usual stand-in.
    length = float(np.linalg.norm(end - start))
    pieces = [("sphere", start), ("sphere", end)] if length > 1e-9 else [("sphere", start)]
    if length > 1e-9:
        T = np.eye(4)
        T[:3, :3] = z_aligned_rotation(end - start)
        T[:3, 3] = 0.5 * (start + end)
        el = ET.SubElement(parent, tag)
        _origin(el, T)
        ET.SubElement(ET.SubElement(el, "geometry"), "cylinder", radius=_n(radius), length=_n(length))
    for _, centre in pieces:
        el = ET.SubElement(parent, tag)
        T = np.eye(4)
        T[:3, 3] = centre
        _origin(el, T)
        ET.SubElement(ET.SubElement(el, "geometry"), "sphere", radius=_n(radius))


def robot_urdf(desc: RobotDescription) -> str:
    """The robot as a URDF document (string)."""
    robot = ET.Element("robot", name=desc.name)
    robot.append(ET.Comment(f" generated from {desc.path.name} by drma-hw; do not edit "))
    ET.SubElement(robot, "link", name="world")
    for link in link_tree(desc):
        el = ET.SubElement(robot, "link", name=link.name)
        if link.mass > 0:
            com, inertia = capsule_inertia(link.capsule, link.mass)
            inertial = ET.SubElement(el, "inertial")
            ET.SubElement(inertial, "origin", xyz=_f(com), rpy="0 0 0")
            ET.SubElement(inertial, "mass", value=_n(link.mass))
            ET.SubElement(
                inertial,
                "inertia",
                ixx=_n(inertia[0, 0]),
                ixy=_n(inertia[0, 1]),
                ixz=_n(inertia[0, 2]),
                iyy=_n(inertia[1, 1]),
                iyz=_n(inertia[1, 2]),
                izz=_n(inertia[2, 2]),
            )
        if link.capsule is not None:
            c = link.capsule
            for tag in ("visual", "collision"):
                _capsule_geometry(el, tag, np.array(c.start), np.array(c.end), c.radius)
        if link.name == "base_link":
            T = np.eye(4)
            T[:3, 3] = desc.chassis.center
            for tag in ("visual", "collision"):
                box = ET.SubElement(el, tag)
                _origin(box, T)
                ET.SubElement(ET.SubElement(box, "geometry"), "box", size=_f(desc.chassis.size))

        parent = link.parent or "world"
        if link.joint is None:
            joint = ET.SubElement(robot, "joint", name="world_to_base" if link.parent is None else link.joint_name, type="fixed")
        else:
            joint = ET.SubElement(robot, "joint", name=link.joint.name, type="revolute")
        ET.SubElement(joint, "parent", link=parent)
        ET.SubElement(joint, "child", link=link.name)
        _origin(joint, link.placement)
        if link.joint is not None:
            j = link.joint
            ET.SubElement(joint, "axis", xyz="0 0 1")
            ET.SubElement(joint, "limit", lower=_n(j.lower), upper=_n(j.upper), velocity=_n(j.velocity), effort="1000.0")
    ET.indent(robot)
    return '<?xml version="1.0"?>\n' + ET.tostring(robot, encoding="unicode") + "\n"
