"""MJCF export of the robot: the MuJoCo twin's robot, generated from the description.

Bodies, hinge joints with limits, position actuators (one per joint, named like the joint),
collision capsules matching the collision checker's, and a site at each suction-cup tip.
Names are those of the pinocchio model and the URDF. Scenes (``drma_sim``) take the element
tree from :func:`robot_mjcf_element` and add the table, objects, lights and cameras.

Writing XML by hand rather than through ``mujoco.MjSpec`` keeps ``drma_hw`` importable and
the export usable without MuJoCo installed.
"""

from __future__ import annotations

import xml.etree.ElementTree as ET

import numpy as np
import pinocchio as pin

from .collision import SELF_GAP, SHOULDER_LINKS
from .description import RobotDescription, SIDES
from .links import capsule_inertia, link_tree

ROBOT_CONTYPE = 1
ROBOT_CONAFFINITY = 1


def _f(values: np.ndarray | tuple[float, ...]) -> str:
    return " ".join(repr(float(v)) for v in values)


def _quat(R: np.ndarray) -> str:
    q = pin.Quaternion(np.ascontiguousarray(R))  # (x, y, z, w) storage
    return _f((q.w, q.x, q.y, q.z))


def robot_mjcf_element(desc: RobotDescription) -> ET.Element:
    """The robot as an MJCF ``<mujoco>`` element tree, ready to be extended by a scene."""
    tw = desc.twin
    root = ET.Element("mujoco", model=desc.name)
    root.append(ET.Comment(f" generated from {desc.path.name} by drma-hw; do not edit "))
    ET.SubElement(root, "compiler", angle="radian", autolimits="true")
    ET.SubElement(root, "option", timestep=repr(tw.timestep), integrator="implicitfast")
    default = ET.SubElement(root, "default")
    ET.SubElement(default, "joint", damping=repr(tw.joint_damping), armature=repr(tw.armature))
    ET.SubElement(default, "geom", contype=str(ROBOT_CONTYPE), conaffinity=str(ROBOT_CONAFFINITY), rgba="0.75 0.78 0.82 1")
    ET.SubElement(default, "position", kp=repr(tw.position_kp))
    ET.SubElement(default, "site", size="0.01", rgba="1 0.3 0.1 1")
    world = ET.SubElement(root, "worldbody")

    bodies: dict[str | None, ET.Element] = {None: world}
    for link in link_tree(desc):
        parent = bodies[link.parent]
        T = link.placement
        if link.name.endswith("_tool"):
            ET.SubElement(parent, "site", name=link.name, pos=_f(T[:3, 3]), quat=_quat(T[:3, :3]))
            continue
        body = ET.SubElement(parent, "body", name=link.name, pos=_f(T[:3, 3]), quat=_quat(T[:3, :3]))
        bodies[link.name] = body
        if link.mass > 0:
            com, inertia = capsule_inertia(link.capsule, link.mass)
            ET.SubElement(
                body,
                "inertial",
                pos=_f(com),
                mass=repr(link.mass),
                fullinertia=_f((inertia[0, 0], inertia[1, 1], inertia[2, 2], inertia[0, 1], inertia[0, 2], inertia[1, 2])),
            )
        if link.joint is not None:
            j = link.joint
            ET.SubElement(body, "joint", name=j.name, type="hinge", axis="0 0 1", range=_f((j.lower, j.upper)))
        if link.capsule is not None:
            c = link.capsule
            a, b = np.array(c.start), np.array(c.end)
            if np.linalg.norm(b - a) > 1e-9:
                ET.SubElement(body, "geom", name=link.name, type="capsule", fromto=_f(np.concatenate([a, b])), size=repr(c.radius), mass="0")
            else:
                ET.SubElement(body, "geom", name=link.name, type="sphere", pos=_f(a), size=repr(c.radius), mass="0")
        if link.name == "base_link":
            ET.SubElement(
                body, "geom", name="chassis", type="box", pos=_f(desc.chassis.center), size=_f(np.array(desc.chassis.size) / 2), rgba="0.3 0.3 0.35 1", mass="0"
            )

    # Same exclusions as the collision checker: the shoulder links sit in the torso and the
    # links of one arm that close along the chain touch by construction.
    contact = ET.SubElement(root, "contact")
    ET.SubElement(contact, "exclude", body1="base_link", body2="torso_link")  # the torso bearing
    for side in SIDES:
        names = desc.arms[side].link_names
        for k in range(SHOULDER_LINKS):
            ET.SubElement(contact, "exclude", body1="torso_link", body2=names[k])
        for i in range(len(names)):
            for k in range(i + 2, min(i + SELF_GAP, len(names))):  # i+1 is parent-child: MuJoCo skips it
                ET.SubElement(contact, "exclude", body1=names[i], body2=names[k])

    actuator = ET.SubElement(root, "actuator")
    for j in desc.joints:
        ET.SubElement(actuator, "position", name=j.name, joint=j.name, ctrlrange=_f((j.lower, j.upper)))
    return root


def robot_mjcf(desc: RobotDescription) -> str:
    """The robot as an MJCF document (string)."""
    root = robot_mjcf_element(desc)
    ET.indent(root)
    return ET.tostring(root, encoding="unicode") + "\n"
