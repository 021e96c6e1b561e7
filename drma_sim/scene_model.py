"""MJCF of a task scene: the robot from the description plus the workcell around it.

The robot element tree comes from :func:`drma_hw.mjcf.robot_mjcf_element`; this module adds
what only the twin needs: the floor, the table from ``desc.table``, marked areas (visual only,
non-colliding), rigid objects with free joints, a rope, suction cups with one inactive weld
per (cup, object) pair, lights and cameras.

Two twin-only changes to the robot, both written here so the exported robot stays plain:

- every robot body gets ``gravcomp="1"``: the real drives hold a pose against gravity with
  their integral action (and feed-forward), which a pure P position actuator would not;
- a thin cup disc is added at each tool site, its face exactly at the suction-cup tip, so
  contact with an object is detected where the real cup seals.
"""

from __future__ import annotations

import math
import xml.etree.ElementTree as ET
from dataclasses import dataclass

import numpy as np

from drma_hw.description import RobotDescription, SIDES
from drma_hw.mjcf import robot_mjcf_element
from drma_hw.scene import Location, SceneObject

# Collision classes: areas are purely visual (0/0); everything else collides with everything.
VISUAL_ONLY = {"contype": "0", "conaffinity": "0", "group": "2"}

CUP_RADIUS = 0.018  # m, the suction cup disc
CUP_HALF_HEIGHT = 0.004  # m
# Contacts are reported this far before the cup touches (no force until it does): the seal
# check of the suction model needs to see the object a moment before the faces meet.
CUP_MARGIN = 0.003  # m

OVERVIEW_CAMERA = "overview"
TOP_CAMERA = "top"


def fmt(values: np.ndarray | tuple[float, ...] | list[float]) -> str:
    """Numbers as an MJCF attribute string."""
    return " ".join(f"{float(v):.6g}" for v in values)


def yaw_quat(yaw: float) -> tuple[float, float, float, float]:
    """Quaternion (w, x, y, z) of a rotation about the world z axis."""
    return (math.cos(yaw / 2), 0.0, 0.0, math.sin(yaw / 2))


def table_top(desc: RobotDescription) -> float:
    """Height (m, world) of the table's top surface."""
    return desc.table.center[2] + desc.table.size[2] / 2


def cup_geom_name(side: str) -> str:
    return f"{side}_cup"


def cup_body_name(desc: RobotDescription, side: str) -> str:
    """The robot body that carries the cup (the last link of the arm)."""
    return desc.arms[side].link_names[-1]


def weld_name(side: str, obj: str) -> str:
    return f"suction_{side}__{obj}"


def _look_at(pos: np.ndarray, target: np.ndarray) -> str:
    """MJCF ``xyaxes`` of a camera at ``pos`` looking at ``target`` with world z up."""
    f = target - pos
    f /= np.linalg.norm(f)
    x = np.cross(f, [0.0, 0.0, 1.0])
    x /= np.linalg.norm(x)
    y = np.cross(x, f)
    return fmt(np.concatenate([x, y]))


@dataclass(frozen=True)
class ObjectVisual:
    """Physical and visual properties of a rigid scene object (the layout has its geometry)."""

    mass: float  # kg
    rgba: tuple[float, float, float, float]
    yaw: float = 0.0  # rad, initial rotation about z


def scene_root(desc: RobotDescription, name: str) -> tuple[ET.Element, ET.Element]:
    """The robot plus floor, table, lights, cameras and cups. Returns (mujoco root, worldbody)."""
    root = robot_mjcf_element(desc)
    root.set("model", f"{desc.name}-{name}")
    option = root.find("option")
    assert option is not None
    # energy: kinetic + potential energy for the stability checks. sleep: MuJoCo puts a body
    # tree at rest (velocity under opt.sleep_tolerance) to sleep and skips it until an awake
    # body touches it, a weld ties it to one or a force acts on it; the robot, being actuated,
    # never sleeps. Parts resting on the table then cost no collision or solver time: the rope's
    # chain was half of the rope scene's physics time (measured in docs/twin.md).
    ET.SubElement(option, "flag", energy="enable", sleep="enable")
    visual = ET.Element("visual")
    ET.SubElement(visual, "global", offwidth="1280", offheight="720")
    ET.SubElement(visual, "quality", shadowsize="2048")
    ET.SubElement(visual, "headlight", ambient="0.35 0.35 0.35", diffuse="0.5 0.5 0.5")
    root.insert(list(root).index(option) + 1, visual)
    asset = ET.Element("asset")
    ET.SubElement(asset, "texture", name="sky", type="skybox", builtin="gradient", rgb1="0.85 0.9 0.95", rgb2="0.55 0.6 0.7", width="64", height="64")
    ET.SubElement(asset, "texture", name="floor", type="2d", builtin="checker", rgb1="0.82 0.82 0.80", rgb2="0.72 0.72 0.70", width="128", height="128")
    ET.SubElement(asset, "material", name="floor", texture="floor", texrepeat="8 8", reflectance="0.05")
    root.insert(list(root).index(visual) + 1, asset)

    world = root.find("worldbody")
    assert world is not None
    # Gravity held by the drives (see module docstring).
    for body in world.iter("body"):
        body.set("gravcomp", "1")
    for side in SIDES:
        link = world.find(f".//body[@name='{cup_body_name(desc, side)}']")
        site = world.find(f".//site[@name='{desc.arms[side].tool_frame}']")
        assert link is not None and site is not None
        pos = np.array([float(v) for v in site.get("pos", "0 0 0").split()])
        quat = np.array([float(v) for v in site.get("quat", "1 0 0 0").split()])
        w, x, y, z = quat
        R = np.array(
            [
                [1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)],
                [2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)],
                [2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)],
            ]
        )
        centre = pos - R[:, 2] * CUP_HALF_HEIGHT  # cup face on the tip, body behind it
        ET.SubElement(
            link,
            "geom",
            name=cup_geom_name(side),
            type="cylinder",
            pos=fmt(centre),
            quat=fmt(quat),
            size=fmt((CUP_RADIUS, CUP_HALF_HEIGHT)),
            mass="0",
            margin=repr(CUP_MARGIN),
            gap=repr(CUP_MARGIN),
            friction="1.2 0.01 0.001",
            rgba="0.15 0.15 0.15 1",
        )

    ET.SubElement(world, "geom", name="floor", type="plane", size="3 3 0.05", material="floor", rgba="1 1 1 1")
    ET.SubElement(world, "light", name="key", pos="1.6 0.8 2.6", dir="-0.5 -0.25 -1", diffuse="0.6 0.6 0.6", castshadow="true")
    ET.SubElement(world, "light", name="fill", pos="0.6 -1.5 2.2", dir="0 0.6 -1", diffuse="0.3 0.3 0.3", castshadow="false")

    t = desc.table
    c, s = np.array(t.center), np.array(t.size) / 2
    table = ET.SubElement(world, "body", name="table", pos=fmt(c))
    ET.SubElement(table, "geom", name="table_top", type="box", size=fmt(s), rgba="0.78 0.66 0.50 1", friction="0.9 0.005 0.0001")
    leg_h = (c[2] - s[2]) / 2
    for i, (sx, sy) in enumerate(((1, 1), (1, -1), (-1, 1), (-1, -1))):
        ET.SubElement(
            table,
            "geom",
            name=f"table_leg_{i}",
            type="box",
            size=fmt((0.02, 0.02, leg_h)),
            pos=fmt((sx * (s[0] - 0.03), sy * (s[1] - 0.03), -s[2] - leg_h)),
            rgba="0.45 0.38 0.30 1",
        )

    top = table_top(desc)
    # In front of the table, facing the robot: both arms, the table top and every area in view.
    target = np.array([c[0] - 0.26, 0.0, top + 0.12])
    cam = np.array([c[0] + s[0] + 0.40, 0.0, top + 0.95])
    ET.SubElement(world, "camera", name=OVERVIEW_CAMERA, pos=fmt(cam), xyaxes=_look_at(cam, target), fovy="50")
    cam_top = np.array([c[0] + 0.05, 0.0, top + 1.55])
    ET.SubElement(world, "camera", name=TOP_CAMERA, pos=fmt(cam_top), xyaxes=_look_at(cam_top, np.array([c[0], 0.0, top])), fovy="55")
    return root, world


def add_area(world: ET.Element, location: Location, rgba: tuple[float, float, float, float], layer: int = 0) -> None:
    """A marked rectangle on a surface: a 1 mm visual plate that nothing collides with.
    ``layer`` lifts it by 1 mm steps so an area drawn inside another stays visible."""
    cx, cy, cz = location.center
    ET.SubElement(
        world,
        "geom",
        name=f"area_{location.name}",
        type="box",
        pos=fmt((cx, cy, cz + 0.0006 + 0.001 * layer)),
        size=fmt((location.size[0] / 2, location.size[1] / 2, 0.0005)),
        rgba=fmt(rgba),
        **VISUAL_ONLY,
    )


def add_static_box(
    world: ET.Element, name: str, center: tuple[float, float, float], size: tuple[float, float, float], rgba: tuple[float, float, float, float]
) -> None:
    """A fixed, colliding box (platform, groove rail), full ``size``."""
    ET.SubElement(world, "geom", name=name, type="box", pos=fmt(center), size=fmt(np.array(size) / 2), rgba=fmt(rgba), friction="0.9 0.005 0.0001")


def add_object(world: ET.Element, obj: SceneObject, visual: ObjectVisual) -> None:
    """A free rigid body named like the layout object, its geometry from the layout."""
    body = ET.SubElement(world, "body", name=obj.name, pos=fmt(obj.position), quat=fmt(yaw_quat(visual.yaw)))
    ET.SubElement(body, "freejoint", name=f"{obj.name}_free")
    if obj.shape == "cylinder":
        size = (obj.size[0], obj.size[1] / 2)
    elif obj.shape == "box":
        size = tuple(np.array(obj.size) / 2)
    else:
        size = (obj.size[0],)
    ET.SubElement(
        body, "geom", name=obj.name, type=obj.shape, size=fmt(size), mass=repr(visual.mass), rgba=fmt(visual.rgba), friction="1.0 0.005 0.0001", condim="4"
    )


@dataclass(frozen=True)
class RopeSpec:
    """A rope lying straight on a surface from ``start`` to ``end`` (world, centre line)."""

    start: tuple[float, float, float]
    end: tuple[float, float, float]
    segments: int
    radius: float  # m
    mass: float  # kg, whole rope without the end pieces
    end_size: tuple[float, float, float]  # full size of the graspable end pieces
    end_mass: float
    start_name: str
    end_name: str
    stiffness: float = 0.02  # N·m/rad, bending spring of each joint
    damping: float = 0.002  # N·m·s/rad
    start_rgba: tuple[float, float, float, float] = (0.85, 0.35, 0.1, 1.0)  # end pieces (a family marks them by colour)
    end_rgba: tuple[float, float, float, float] = (0.85, 0.35, 0.1, 1.0)


def rope_segment_names(spec: RopeSpec) -> tuple[str, ...]:
    return tuple(f"rope_seg_{i}" for i in range(spec.segments))


def _end_piece_geom(body: ET.Element, spec: RopeSpec, name: str, rgba: tuple[float, ...]) -> None:
    """The box of one rope end piece (what a cup grasps), in its marker's colour."""
    ET.SubElement(
        body,
        "geom",
        name=name,
        type="box",
        size=fmt(np.array(spec.end_size) / 2),
        mass=repr(spec.end_mass),
        rgba=fmt(rgba),
        friction="1.0 0.005 0.0001",
        condim="4",
    )


def add_rope(world: ET.Element, spec: RopeSpec) -> None:
    """A flexible rope: a chain of capsules joined by damped, springy ball joints, with a box
    at each end for the suction cups.

    Written as an explicit chain instead of MuJoCo's ``cable`` composite because that needs
    the elasticity plugin and names its bodies itself; the chain is the same discretisation,
    with body names the layout and the success check can use.
    """
    a, b = np.array(spec.start), np.array(spec.end)
    length = float(np.linalg.norm(b - a))
    seg = length / spec.segments
    yaw = math.atan2(b[1] - a[1], b[0] - a[0])  # chain runs along the body x axis
    hx = spec.end_size[0] / 2
    # Start end piece: its centre hx before the rope's start point.
    root = ET.SubElement(world, "body", name=spec.start_name, pos=fmt(a - hx * (b - a) / length), quat=fmt(yaw_quat(yaw)))
    ET.SubElement(root, "freejoint", name=f"{spec.start_name}_free")
    _end_piece_geom(root, spec, spec.start_name, spec.start_rgba)
    parent, offset = root, hx
    seg_mass = spec.mass / spec.segments
    for name in rope_segment_names(spec):
        body = ET.SubElement(parent, "body", name=name, pos=fmt((offset, 0.0, 0.0)))
        ET.SubElement(body, "joint", name=f"{name}_ball", type="ball", stiffness=repr(spec.stiffness), damping=repr(spec.damping), armature="1e-5")
        ET.SubElement(
            body,
            "geom",
            name=name,
            type="capsule",
            fromto=fmt((0.0, 0.0, 0.0, seg, 0.0, 0.0)),
            size=repr(spec.radius),
            mass=repr(seg_mass),
            rgba="0.9 0.75 0.2 1",
            friction="0.8 0.005 0.0001",
        )
        parent, offset = body, seg
    end = ET.SubElement(parent, "body", name=spec.end_name, pos=fmt((seg + hx, 0.0, 0.0)))
    ET.SubElement(end, "joint", name=f"{spec.end_name}_ball", type="ball", stiffness=repr(spec.stiffness), damping=repr(spec.damping), armature="1e-5")
    _end_piece_geom(end, spec, spec.end_name, spec.end_rgba)


def add_suction_welds(root: ET.Element, desc: RobotDescription, objects: tuple[str, ...]) -> None:
    """One inactive weld per (cup, graspable body); :mod:`drma_sim.suction` switches them.

    ``solref`` 0.01 s: stiff enough that a held part does not visibly lag a 1 m/s carry,
    still five timesteps so the solver stays stable.
    """
    eq = ET.SubElement(root, "equality")
    for side in SIDES:
        for obj in objects:
            ET.SubElement(eq, "weld", name=weld_name(side, obj), body1=cup_body_name(desc, side), body2=obj, active="false", solref="0.01 1")


def to_xml(root: ET.Element) -> str:
    """The finished element tree as an MJCF document."""
    ET.indent(root)
    return ET.tostring(root, encoding="unicode") + "\n"
