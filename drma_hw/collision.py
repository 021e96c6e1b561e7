"""Collision checking with coal through pinocchio's GeometryModel.

Geometry: one capsule per link (from the description), the torso capsule, the chassis and
the table boxes, plus any scene objects the caller adds (boxes, cylinders, spheres fixed in
the world; their poses can be updated without rebuilding).

Checked pairs, by group:

- ``arm-arm``    every left link against every right link (tool links included);
- ``arm-self``   links of one arm at least four apart along the chain (upper arm vs wrist);
- ``arm-torso``  arm links from the third on against the torso capsule (the first two sit
                 in the shoulder and touch the torso by construction);
- ``arm-chassis``/``arm-table``/``arm-object`` arm links from the third on against the boxes
                 and scene objects.

A report lists every colliding pair by name, the minimum distance over all checked pairs and
the pair that attains it, so a validator can say *which* links would hit.
"""

from __future__ import annotations

from dataclasses import dataclass

import coal
import numpy as np
import pinocchio as pin

from .description import SIDES, Capsule
from .errors import KinematicsError
from .kinematics import RobotModel, _check_q, _se3
from .links import z_aligned_rotation

SHOULDER_LINKS = 2  # arm links sitting in the shoulder, excluded from torso/world pairs
SELF_GAP = 4  # links of one arm closer than this along the chain are not checked (link 5 has zero length)


@dataclass(frozen=True)
class Obstacle:
    """A static object in the world frame: ``shape`` is ``box`` (size = full x, y, z),
    ``cylinder`` (size = radius, length; axis = pose z) or ``sphere`` (size = radius)."""

    name: str
    shape: str
    size: tuple[float, ...]
    pose: np.ndarray  # 4×4 world pose of the shape's centre


@dataclass(frozen=True)
class CollisionReport:
    """What a collision query found."""

    colliding: tuple[tuple[str, str], ...]  # pairs in contact or penetrating
    min_distance: float  # m, over all checked pairs (negative = penetration depth)
    closest: tuple[str, str]  # the pair attaining min_distance
    groups: tuple[str, ...]  # groups of the colliding pairs, e.g. ("arm-arm",)

    @property
    def collision_free(self) -> bool:
        return not self.colliding

    def describe(self) -> str:
        if not self.colliding:
            return f"no collision (closest {self.closest[0]}–{self.closest[1]} at {self.min_distance * 1000:.1f} mm)"
        pairs = ", ".join(f"{a}–{b}" for a, b in self.colliding)
        return f"collision ({', '.join(self.groups)}): {pairs}"


def _capsule_object(name: str, joint: int, frame: int, cap: Capsule, M_link: pin.SE3) -> pin.GeometryObject:
    a, b = np.asarray(cap.start), np.asarray(cap.end)
    length = float(np.linalg.norm(b - a))
    if length < 1e-9:
        geom: coal.CollisionGeometry = coal.Sphere(cap.radius)
        local = pin.SE3(np.eye(3), a)
    else:
        geom = coal.Capsule(cap.radius, length)
        local = pin.SE3(z_aligned_rotation(b - a), 0.5 * (a + b))
    return pin.GeometryObject(name, joint, frame, M_link * local, geom)


def _shape(obstacle: Obstacle) -> coal.CollisionGeometry:
    size = tuple(float(s) for s in obstacle.size)
    if any(not np.isfinite(s) or s <= 0 for s in size):
        raise KinematicsError(f"obstacle {obstacle.name!r}: sizes must be positive and finite, got {size}")
    if obstacle.shape == "box" and len(size) == 3:
        return coal.Box(*size)
    if obstacle.shape == "cylinder" and len(size) == 2:
        return coal.Cylinder(size[0], size[1])
    if obstacle.shape == "sphere" and len(size) == 1:
        return coal.Sphere(size[0])
    raise KinematicsError(f"obstacle {obstacle.name!r}: unknown shape {obstacle.shape!r} with {len(size)} sizes (box: 3, cylinder: 2, sphere: 1)")


class CollisionChecker:
    """Distance and collision queries for the robot in its work cell.

    Not thread-safe (it owns one GeometryData); make one per thread.
    """

    def __init__(self, robot: RobotModel, obstacles: tuple[Obstacle, ...] | list[Obstacle] = (), margin: float = 0.0) -> None:
        self.robot = robot
        self.margin = margin  # m; pairs closer than this count as colliding
        self.data = robot.create_data()
        model = robot.model
        desc = robot.description
        gm = pin.GeometryModel()
        self._arm_geoms: dict[str, list[int]] = {s: [] for s in SIDES}
        for link in robot.links:
            if link.capsule is None:
                continue
            fid = model.getFrameId(link.name)
            frame = model.frames[fid]
            gid = gm.addGeometryObject(_capsule_object(link.name, frame.parentJoint, fid, link.capsule, frame.placement))
            for side in SIDES:
                if link.name.startswith(f"{side}_link_"):
                    self._arm_geoms[side].append(gid)
        self._torso = gm.getGeometryId("torso_link")
        base = desc.base.matrix()
        chassis = base @ np.block([[np.eye(3), np.array(desc.chassis.center)[:, None]], [np.zeros((1, 3)), np.ones((1, 1))]])
        self._chassis = gm.addGeometryObject(pin.GeometryObject("chassis", 0, 0, _se3(chassis), coal.Box(*desc.chassis.size)))
        table = np.eye(4)
        table[:3, 3] = desc.table.center
        self._table = gm.addGeometryObject(pin.GeometryObject("table", 0, 0, _se3(table), coal.Box(*desc.table.size)))
        self._objects: dict[str, int] = {}
        for ob in obstacles:
            if ob.name in self._objects or gm.existGeometryName(ob.name):
                raise KinematicsError(f"obstacle name {ob.name!r} is used twice")
            self._objects[ob.name] = gm.addGeometryObject(pin.GeometryObject(ob.name, 0, 0, _se3(np.asarray(ob.pose, float)), _shape(ob)))

        self._pair_group: list[str] = []
        left, right = self._arm_geoms["left"], self._arm_geoms["right"]

        def add(a: int, b: int, group: str) -> None:
            gm.addCollisionPair(pin.CollisionPair(a, b))
            self._pair_group.append(group)

        for a in left:
            for b in right:
                add(a, b, "arm-arm")
        for side in SIDES:
            geoms = self._arm_geoms[side]
            for i in range(len(geoms)):
                for k in range(i + SELF_GAP, len(geoms)):
                    add(geoms[i], geoms[k], "arm-self")
            for g in geoms[SHOULDER_LINKS:]:
                add(g, self._torso, "arm-torso")
                add(g, self._chassis, "arm-chassis")
                add(g, self._table, "arm-table")
                for oid in self._objects.values():
                    add(g, oid, "arm-object")
        self.geometry_model = gm
        self.geometry_data = pin.GeometryData(gm)
        self._names = [o.name for o in gm.geometryObjects]

    @property
    def object_names(self) -> tuple[str, ...]:
        return tuple(self._objects)

    def set_object_pose(self, name: str, pose: np.ndarray) -> None:
        """Move a scene object (world pose of its centre)."""
        if name not in self._objects:
            raise KinematicsError(f"unknown obstacle {name!r}; known: {', '.join(self._objects) or 'none'}")
        self.geometry_model.geometryObjects[self._objects[name]].placement = _se3(np.asarray(pose, float))

    def check(self, q: np.ndarray, ignore: tuple[tuple[str, str], ...] | set[tuple[str, str]] = ()) -> CollisionReport:
        """Distances of every checked pair at configuration ``q``.

        ``ignore``: (geometry, geometry) pairs to skip, e.g. a held object and the tool link.
        """
        q = _check_q(self.robot, q)
        skip = {frozenset(p) for p in ignore}
        pin.computeDistances(self.robot.model, self.data, self.geometry_model, self.geometry_data, q)
        colliding, groups = [], []
        best, closest = np.inf, ("", "")
        for k, pair in enumerate(self.geometry_model.collisionPairs):
            names = (self._names[pair.first], self._names[pair.second])
            if skip and frozenset(names) in skip:
                continue
            d = float(self.geometry_data.distanceResults[k].min_distance)
            if d < best:
                best, closest = d, names
            if d <= self.margin:
                colliding.append(names)
                if self._pair_group[k] not in groups:
                    groups.append(self._pair_group[k])
        return CollisionReport(tuple(colliding), best, closest, tuple(groups))

    def check_path(self, path: np.ndarray, ignore: tuple[tuple[str, str], ...] = ()) -> tuple[int, CollisionReport] | None:
        """First colliding sample of a joint path (N×nq) and its report, or None if free."""
        for i, q in enumerate(np.asarray(path, dtype=float)):
            report = self.check(q, ignore)
            if report.colliding:
                return i, report
        return None
