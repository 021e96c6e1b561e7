"""A scene as plain data before reach is known, and how it becomes a :class:`Scene`.

A :class:`SceneSpec` is everything a scene is except what the robot decides: objects (shape,
size, pose, mass, colour, who may handle them), locations (rectangles on a surface, a kind, a
capacity), fixtures (platforms, rails), an optional rope between two end pieces, the goal, the
rules in words and the step limit. The built-in scenes (:mod:`drma_sim.scenes`), the scene
files (:mod:`drma_sim.scene_file`) and the task families (:mod:`drma_sim.families`) all produce
one; :func:`realise` checks it is physically possible, computes ``reachable_by`` by inverse
kinematics and writes the layout and the MJCF. Reach is never part of the spec.

A spec that is physically impossible raises :class:`InvalidSceneError` naming the entry
(``object 'bottle_3'``, ``location 'left_tray'``) and what is wrong with it.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

from drma_hw.description import RobotDescription, SIDES
from drma_hw.kinematics import RobotModel, build_model, solve_ik
from drma_hw.scene import Location, SceneLayout, SceneObject, footprint, slot_candidates

from . import scene_model as sm
from .errors import InvalidSceneError

PLACE_CLEARANCE = 0.06  # m above a location's surface where reachability is checked
_DOWN = np.diag([1.0, -1.0, -1.0])  # a tool orientation with its z axis pointing down
TOUCH_TOL = 0.001  # m: surfaces closer than this are "the same height"

SHAPES = {"cylinder": 2, "box": 3, "sphere": 1}  # shape -> number of size values (radius, height / x, y, z / radius)
LOCATION_KINDS = ("area", "tray", "shared", "slot", "region", "platform", "groove")
AREA_RGBA = {
    "area": (0.55, 0.60, 0.70, 0.55),
    "tray": (0.30, 0.75, 0.35, 0.60),
    "platform": (0.30, 0.75, 0.35, 0.60),
    "groove": (0.30, 0.75, 0.35, 0.60),
    "shared": (0.95, 0.80, 0.25, 0.60),
    "slot": (0.95, 0.65, 0.20, 0.75),
    "region": (0.60, 0.65, 0.75, 0.45),
}


@dataclass(frozen=True)
class LocationSpec:
    """A named rectangle on a surface (world frame; ``center[2]`` is the surface height)."""

    name: str
    center: tuple[float, float, float]
    size: tuple[float, float]
    kind: str = "area"
    description: str = ""
    capacity: int | None = None


@dataclass(frozen=True)
class ObjectSpec:
    """A graspable rigid object standing in ``location`` (centre ``position``, world)."""

    name: str
    kind: str
    shape: str
    size: tuple[float, ...]
    position: tuple[float, float, float]
    location: str
    handled_by: tuple[str, ...] = SIDES
    description: str = ""
    mass: float = 0.05  # kg
    rgba: tuple[float, float, float, float] = (0.8, 0.8, 0.8, 1.0)
    yaw: float = 0.0  # rad about z

    @property
    def height(self) -> float:
        return self.size[1] if self.shape == "cylinder" else self.size[2] if self.shape == "box" else 2 * self.size[0]


@dataclass(frozen=True)
class FixtureSpec:
    """A fixed box on the table (a platform, a groove rail): centre and full size, world."""

    name: str
    center: tuple[float, float, float]
    size: tuple[float, float, float]
    rgba: tuple[float, float, float, float] = (0.45, 0.45, 0.55, 1.0)


@dataclass(frozen=True)
class RopeModel:
    """A flexible rope between two end objects (kind ``rope_end``); its centre line runs
    between the end pieces' inner faces, so the end objects' positions fix the geometry."""

    ends: tuple[str, str]
    segments: int = 8  # capsules; = drma_sim.scenes.ROPE_SEGMENTS (why 8: see there)
    radius: float = 0.008  # m
    mass: float = 0.06  # kg, without the end pieces
    stiffness: float = 0.02  # N·m/rad
    damping: float = 0.002  # N·m·s/rad


@dataclass(frozen=True)
class SceneSpec:
    """Everything a scene is (see the module docstring)."""

    name: str
    task: str
    locations: tuple[LocationSpec, ...]
    objects: tuple[ObjectSpec, ...]
    goal: dict[str, str]
    coupled: tuple[tuple[str, ...], ...] = ()
    rules: tuple[str, ...] = ()
    max_steps: int = 10
    fixtures: tuple[FixtureSpec, ...] = ()
    rope: RopeModel | None = None
    seed: int = 0
    extra: dict = field(default_factory=dict, compare=False)  # provenance (generator, bounds, step-limit note)


@dataclass
class Reach:
    """IK reachability queries against one pinocchio model: the arms whose suction cup can
    point straight down at a point (tool z axis down, yaw free) with the torso at home yaw."""

    desc: RobotDescription
    robot: RobotModel
    data: object
    cache: dict = field(default_factory=dict)

    @classmethod
    def of(cls, desc: RobotDescription) -> "Reach":
        robot = build_model(desc)
        return cls(desc, robot, robot.create_data())

    def arms(self, point: tuple[float, float, float]) -> tuple[str, ...]:
        """Arms that reach ``point`` (cached per 0.1 mm: generators ask about the same cells often)."""
        key = tuple(round(float(c), 4) for c in point)
        if key in self.cache:
            return self.cache[key]
        T = np.eye(4)
        T[:3, :3] = _DOWN
        T[:3, 3] = point
        out = []
        for side in SIDES:
            r = solve_ik(
                self.robot,
                self.data,
                side,
                T,
                self.desc.home,
                orientation="axis",
                lock_torso=True,
                seeds=4,
                rng=np.random.default_rng(0),
                position_tolerance=1e-3,
                rotation_tolerance=1e-2,
            )
            if r.success:
                out.append(side)
        self.cache[key] = tuple(out)
        return self.cache[key]


# --------------------------------------------------------------------------- geometry checks
def _corners(cx: float, cy: float, sx: float, sy: float, yaw: float = 0.0) -> np.ndarray:
    c, s = math.cos(yaw), math.sin(yaw)
    pts = np.array([[sx, sy], [sx, -sy], [-sx, -sy], [-sx, sy]]) / 2
    return pts @ np.array([[c, s], [-s, c]]) + (cx, cy)


def _outline(o: ObjectSpec) -> tuple[str, np.ndarray | float]:
    """Horizontal outline: ("circle", radius) or ("poly", 4 corners)."""
    if o.shape == "box":
        return "poly", _corners(o.position[0], o.position[1], o.size[0], o.size[1], o.yaw)
    return "circle", float(o.size[0])


def _poly_gap(a: np.ndarray, b: np.ndarray) -> bool:
    """Whether two convex polygons are separated (separating axis theorem)."""
    for poly in (a, b):
        for i in range(len(poly)):
            edge = poly[(i + 1) % len(poly)] - poly[i]
            axis = np.array([-edge[1], edge[0]])
            pa, pb = a @ axis, b @ axis
            if pa.max() <= pb.min() or pb.max() <= pa.min():
                return True
    return False


def _overlap(a: ObjectSpec, b: ObjectSpec) -> bool:
    """Whether two objects' horizontal outlines intersect (objects on one surface)."""
    ka, ga = _outline(a)
    kb, gb = _outline(b)
    pa, pb = np.array(a.position[:2]), np.array(b.position[:2])
    if ka == kb == "circle":
        return float(np.linalg.norm(pa - pb)) < ga + gb
    if ka == kb == "poly":
        return not _poly_gap(ga, gb)
    circle, r, poly = (pa, ga, gb) if ka == "circle" else (pb, gb, ga)
    # Distance from the circle's centre to the polygon (0 inside it).
    inside = all(np.cross(poly[(i + 1) % 4] - poly[i], circle - poly[i]) <= 0 for i in range(4)) or all(
        np.cross(poly[(i + 1) % 4] - poly[i], circle - poly[i]) >= 0 for i in range(4)
    )
    if inside:
        return True
    d = min(_segment_distance(circle, poly[i], poly[(i + 1) % 4]) for i in range(4))
    return d < r


def _segment_distance(p: np.ndarray, a: np.ndarray, b: np.ndarray) -> float:
    t = float(np.clip(np.dot(p - a, b - a) / max(np.dot(b - a, b - a), 1e-12), 0.0, 1.0))
    return float(np.linalg.norm(p - (a + t * (b - a))))


def _extent(o: ObjectSpec) -> np.ndarray:
    """Corners (or a bounding square) of an object's outline, for the on-the-table check."""
    kind, g = _outline(o)
    if kind == "poly":
        return g  # type: ignore[return-value]  # "poly": g is the corner array
    return _corners(o.position[0], o.position[1], 2 * g, 2 * g)  # type: ignore[operator]  # otherwise g is the half width (a float)


def _rect_inside(corners: np.ndarray, cx: float, cy: float, sx: float, sy: float, tol: float = 1e-9) -> bool:
    return bool(np.all(np.abs(corners[:, 0] - cx) <= sx / 2 + tol) and np.all(np.abs(corners[:, 1] - cy) <= sy / 2 + tol))


def _rects_overlap(a: LocationSpec, b: LocationSpec) -> bool:
    return abs(a.center[0] - b.center[0]) < (a.size[0] + b.size[0]) / 2 - 1e-9 and abs(a.center[1] - b.center[1]) < (a.size[1] + b.size[1]) / 2 - 1e-9


def _contains(outer: LocationSpec, inner: LocationSpec) -> bool:
    return _rect_inside(_corners(inner.center[0], inner.center[1], *inner.size), outer.center[0], outer.center[1], *outer.size)


def check_physical(spec: SceneSpec, desc: RobotDescription) -> None:
    """Refuse what cannot exist on the table: unknown names, objects off the table, outside
    their start location, not standing on its surface, overlapping each other or a fixture,
    locations overlapping or floating, a goal location that cannot hold its objects.

    Raises:
        InvalidSceneError: naming the first entry that is wrong.
    """
    table = desc.table
    tx, ty = table.center[0], table.center[1]
    tsx, tsy = table.size[0], table.size[1]
    top = sm.table_top(desc)
    loc_by = {loc.name: loc for loc in spec.locations}
    obj_by = {o.name: o for o in spec.objects}

    def bad(entry: str, why: str) -> InvalidSceneError:
        return InvalidSceneError(f"{entry}: {why}", entry)

    # Objects and locations share the agents' namespace; fixtures and objects the MJCF geoms'
    # (a platform fixture may carry the name of the location on it).
    for group in (
        [(f"location {loc.name!r}", loc.name) for loc in spec.locations] + [(f"object {o.name!r}", o.name) for o in spec.objects],
        [(f"object {o.name!r}", o.name) for o in spec.objects] + [(f"fixture {f.name!r}", f.name) for f in spec.fixtures],
    ):
        seen: set[str] = set()
        for entry, name in group:
            if not name or not name.replace("_", "").replace("-", "").isalnum():
                raise bad(entry, "a name must be letters, digits, '_' or '-' (the agents write it in their plans)")
            if name in seen:
                raise bad(entry, "the name is used twice (objects and locations, and objects and fixtures, need distinct names)")
            seen.add(name)
    if not spec.objects:
        raise bad("objects", "the scene has no objects")
    if not 1 <= spec.max_steps <= 200:
        raise bad("max_steps", f"the step limit must be between 1 and 200, got {spec.max_steps}")

    for loc in spec.locations:
        entry = f"location {loc.name!r}"
        if loc.kind not in LOCATION_KINDS:
            raise bad(entry, f"kind {loc.kind!r} is not one of {', '.join(LOCATION_KINDS)}")
        if min(loc.size) <= 0:
            raise bad(entry, f"size {loc.size} must be positive")
        if loc.capacity is not None and loc.capacity < 1:
            raise bad(entry, f"capacity must be at least 1, got {loc.capacity}")
        if not _rect_inside(_corners(loc.center[0], loc.center[1], *loc.size), tx, ty, tsx, tsy):
            raise bad(
                entry,
                f"the rectangle at ({loc.center[0]:.3f}, {loc.center[1]:.3f}) size {loc.size[0]:.3f} × {loc.size[1]:.3f} m "
                f"is off the table (x {tx - tsx / 2:.2f}..{tx + tsx / 2:.2f}, y {ty - tsy / 2:.2f}..{ty + tsy / 2:.2f} m)",
            )
        if loc.center[2] < top - TOUCH_TOL:
            raise bad(entry, f"its surface is {top - loc.center[2]:.3f} m below the table top")
        if loc.center[2] > top + TOUCH_TOL:
            under = [
                f
                for f in spec.fixtures
                if abs(f.center[2] + f.size[2] / 2 - loc.center[2]) <= TOUCH_TOL
                and _rect_inside(_corners(loc.center[0], loc.center[1], *loc.size), f.center[0], f.center[1], f.size[0], f.size[1], 1e-4)
            ]
            if not under:
                raise bad(entry, f"its surface is {loc.center[2] - top:.3f} m above the table but no fixture of that height is under it")
    for i, a in enumerate(spec.locations):
        for b in spec.locations[i + 1 :]:
            if _rects_overlap(a, b) and not (_contains(a, b) or _contains(b, a)):
                raise bad(f"location {b.name!r}", f"it partly overlaps location {a.name!r} (one must lie inside the other, or apart)")

    for o in spec.objects:
        entry = f"object {o.name!r}"
        if o.shape not in SHAPES:
            raise bad(entry, f"shape {o.shape!r} is not one of {', '.join(SHAPES)}")
        if len(o.size) != SHAPES[o.shape] or min(o.size) <= 0:
            raise bad(entry, f"a {o.shape} needs {SHAPES[o.shape]} positive size values, got {list(o.size)}")
        if not o.handled_by or not set(o.handled_by) <= set(SIDES):
            raise bad(entry, f"handled_by must name one or both of {', '.join(SIDES)}, got {list(o.handled_by)}")
        if o.mass <= 0:
            raise bad(entry, f"mass must be positive, got {o.mass}")
        if o.location not in loc_by:
            raise bad(entry, f"it starts in location {o.location!r}, which the scene does not define")
        loc = loc_by[o.location]
        if not _rect_inside(_extent(o), tx, ty, tsx, tsy):
            raise bad(entry, f"at ({o.position[0]:.3f}, {o.position[1]:.3f}) it is (partly) off the table")
        if not Location(loc.name, loc.center, loc.size, ()).contains(o.position[0], o.position[1]):
            raise bad(entry, f"its centre ({o.position[0]:.3f}, {o.position[1]:.3f}) is not inside its location {loc.name!r}")
        if abs(o.position[2] - (loc.center[2] + o.height / 2)) > TOUCH_TOL:
            raise bad(entry, f"it does not stand on the surface of {loc.name!r} (centre z {o.position[2]:.3f}, expected {loc.center[2] + o.height / 2:.3f} m)")
        bottom = o.position[2] - o.height / 2
        for f in spec.fixtures:
            f_top = f.center[2] + f.size[2] / 2
            box = ObjectSpec(f.name, "fixture", "box", f.size, f.center, "", yaw=0.0)
            if bottom < f_top - TOUCH_TOL and _overlap(o, box):
                raise bad(entry, f"it intersects fixture {f.name!r}")
    for i, a in enumerate(spec.objects):
        for b in spec.objects[i + 1 :]:
            if abs(a.position[2] - b.position[2]) < (a.height + b.height) / 2 and _overlap(a, b):
                raise bad(f"object {b.name!r}", f"it overlaps object {a.name!r} (centres {math.dist(a.position[:2], b.position[:2]):.3f} m apart)")

    for obj, where in spec.goal.items():
        if obj not in obj_by:
            raise bad(f"goal {obj!r}", "the goal names an object the scene does not define")
        if where not in loc_by:
            raise bad(f"goal {obj!r}", f"location {where!r} is not defined")
    for group in spec.coupled:
        for name in group:
            if name not in obj_by:
                raise bad("coupled", f"{name!r} is not an object of the scene")
        if len(group) != 2:
            raise bad("coupled", f"a coupled group is two objects (one per arm), got {list(group)}")
    if spec.rope is not None:
        for name in spec.rope.ends:
            if name not in obj_by or obj_by[name].kind != "rope_end" or obj_by[name].shape != "box":
                raise bad("rope", f"end {name!r} must be an object of kind 'rope_end' with shape 'box'")
        if spec.rope.segments < 2 or spec.rope.radius <= 0 or spec.rope.mass <= 0:
            raise bad("rope", "needs at least 2 segments, a positive radius and a positive mass")
    _check_goal_room(spec)


def _check_goal_room(spec: SceneSpec) -> None:
    """A goal location must hold all the objects the goal puts there (capacity and cells)."""
    layout = _bare_layout(spec)
    by_loc: dict[str, list[str]] = {}
    for obj, where in spec.goal.items():
        by_loc.setdefault(where, []).append(obj)
    for where, objs in by_loc.items():
        loc = layout.location(where)
        if loc.capacity is not None and len(objs) > loc.capacity:
            raise InvalidSceneError(
                f"location {where!r}: it holds at most {loc.capacity} objects (capacity) but the goal puts {len(objs)} there ({', '.join(objs)})",
                f"location {where!r}",
            )
        if layout.object(objs[0]).kind == "rope_end":
            continue  # the rope's ends lie along the groove, not in cells
        width = max(footprint(layout.object(o)) for o in objs)
        cells = len(slot_candidates(layout, loc, width))
        if len(objs) > cells:
            raise InvalidSceneError(
                f"location {where!r}: it has room for {cells} object(s) {width * 100:.1f} cm wide, but the goal puts {len(objs)} there ({', '.join(objs)})",
                f"location {where!r}",
            )


def _bare_layout(spec: SceneSpec) -> SceneLayout:
    """The layout without reach (for geometric questions that need no IK)."""
    locs = tuple(Location(lc.name, lc.center, lc.size, (), lc.description, lc.kind, lc.capacity) for lc in spec.locations)
    objs = tuple(SceneObject(o.name, o.kind, o.shape, o.size, o.position, o.location, o.handled_by, o.description) for o in spec.objects)
    return SceneLayout(spec.name, spec.task, objs, locs, dict(spec.goal), spec.coupled, spec.rules, spec.seed, spec.max_steps)


def _rope_spec(spec: SceneSpec) -> sm.RopeSpec:
    rope = spec.rope
    assert rope is not None
    a, b = (next(o for o in spec.objects if o.name == n) for n in rope.ends)
    pa, pb = np.array(a.position), np.array(b.position)
    d = (pb - pa) / np.linalg.norm(pb - pa)
    hx = a.size[0] / 2
    return sm.RopeSpec(
        tuple(pa + hx * d),
        tuple(pb - hx * d),
        rope.segments,
        rope.radius,
        rope.mass,
        a.size,
        a.mass,
        rope.ends[0],
        rope.ends[1],
        rope.stiffness,
        rope.damping,
        a.rgba,
        b.rgba,
    )


def layout_of(spec: SceneSpec, reach: Reach) -> SceneLayout:
    """The agents' layout: the spec with ``reachable_by`` computed by IK (and checked).

    Raises:
        InvalidSceneError: a location no arm reaches, or an object out of reach of every arm
            allowed to handle it.
    """
    locations = []
    for lc in spec.locations:
        arms = reach.arms((lc.center[0], lc.center[1], lc.center[2] + PLACE_CLEARANCE))
        if not arms:
            raise InvalidSceneError(
                f"location {lc.name!r}: at ({lc.center[0]:.3f}, {lc.center[1]:.3f}) it is out of reach of both arms", f"location {lc.name!r}"
            )
        locations.append(Location(lc.name, lc.center, lc.size, arms, lc.description, lc.kind, lc.capacity))
    objects, object_reach = [], {}
    for o in spec.objects:
        arms = reach.arms((o.position[0], o.position[1], o.position[2] + o.height / 2))
        object_reach[o.name] = arms
        if not set(o.handled_by) & set(arms):
            raise InvalidSceneError(
                f"object {o.name!r}: at ({o.position[0]:.3f}, {o.position[1]:.3f}) it is out of reach of every arm "
                f"allowed to handle it ({', '.join(o.handled_by)}); reachable by: {', '.join(arms) or 'none'}",
                f"object {o.name!r}",
            )
        objects.append(SceneObject(o.name, o.kind, o.shape, o.size, o.position, o.location, o.handled_by, o.description))
    extra = dict(
        spec.extra,
        object_reachable_by=object_reach,
        seed=spec.seed,
        reachability="suction-down IK (tool z axis down, yaw free), torso at home yaw; objects at their top, "
        f"locations {PLACE_CLEARANCE:.2f} m above the surface",
    )
    return SceneLayout(
        spec.name, spec.task, tuple(objects), tuple(locations), dict(spec.goal), spec.coupled, spec.rules, spec.seed, spec.max_steps, extra=extra
    )


def mjcf_of(spec: SceneSpec, desc: RobotDescription, layout: SceneLayout) -> tuple[str, tuple[str, ...], tuple[str, ...]]:
    """The twin's MJCF of a spec: (xml, graspable body names, rope bodies end to end)."""
    root, world = sm.scene_root(desc, spec.name)
    for loc in layout.locations:
        sm.add_area(world, loc, AREA_RGBA[loc.kind], layer=1 if loc.kind == "slot" else 0)
    for f in spec.fixtures:
        sm.add_static_box(world, f.name, f.center, f.size, f.rgba)
    graspable = []
    rope_ends = set(spec.rope.ends) if spec.rope is not None else set()
    for o, so in zip(spec.objects, layout.objects):
        if o.name in rope_ends:
            continue
        sm.add_object(world, so, sm.ObjectVisual(o.mass, o.rgba, o.yaw))
        graspable.append(o.name)
    rope_bodies: tuple[str, ...] = ()
    if spec.rope is not None:
        rope = _rope_spec(spec)
        sm.add_rope(world, rope)
        rope_bodies = (rope.start_name, *sm.rope_segment_names(rope), rope.end_name)
        graspable += [rope.start_name, rope.end_name]
    sm.add_suction_welds(root, desc, tuple(graspable))
    return sm.to_xml(root), tuple(graspable), rope_bodies
