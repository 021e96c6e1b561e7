"""The four task scenes of the paper, each from a seed: MJCF for the twin and a
:class:`drma_hw.scene.SceneLayout` for the agents.

``build_scene(name, desc, seed)`` is the entry point for the paper's scenes; each builder
fills a :class:`~drma_sim.scene_spec.SceneSpec` and :func:`realise` (shared with scene files
and task families) checks it, computes reach and writes layout and MJCF. Object placement is drawn from
``numpy.random.default_rng(seed)`` inside the bounds stated per scene (``layout.extra
["placement_bounds"]``), so a seed always gives the same scene.

Frames: world, x forward (away from the robot), y to the robot's left, z up. Left and right
are the robot's. ``reachable_by`` is not guessed: it is the set of arms for which
:func:`drma_hw.kinematics.solve_ik` finds a suction-down pose (tool z axis pointing down,
yaw free) with the torso held at its home yaw, at the object's top (objects) or 6 cm above
the surface (locations). The layouts are designed with margins around that envelope, and
:func:`build_scene` checks that every seed keeps the scene solvable (raises otherwise).
"""

from __future__ import annotations

import logging
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import TYPE_CHECKING

import numpy as np

from drma_hw.description import RobotDescription, SIDES
from drma_hw.scene import SceneLayout

from . import scene_model as sm
from .errors import InvalidSceneError, SceneError
from .names import SCENE_NAMES
from .scene_spec import FixtureSpec, LocationSpec, ObjectSpec, Reach, RopeModel, SceneSpec, check_physical, layout_of, mjcf_of

if TYPE_CHECKING:
    import mujoco

log = logging.getLogger(__name__)

# Rules in words that several scenes state (the agents read them in the prompt; the search
# and the success check enforce them in code: goal_reached(require_home=True), handled_by).
HOME_RULE = "the task ends with both arms back in their initial posture"
SIDE_RULE = "objects on the left side must be grasped by the left arm, objects on the right side by the right arm"


# Medicine bottle: a 44 mm × 80 mm pill bottle with some pills in it.
BOTTLE_RADIUS, BOTTLE_HEIGHT, BOTTLE_MASS = 0.022, 0.08, 0.06
BLOCK_SIZE, BLOCK_MASS = 0.04, 0.05
PLATFORM_HEIGHT = 0.02


@dataclass(frozen=True)
class Scene:
    """A built scene: the layout the agents see and the MJCF the twin runs."""

    name: str
    seed: int
    description: RobotDescription = field(repr=False)
    layout: SceneLayout
    mjcf_xml: str = field(repr=False)
    graspable: tuple[str, ...]  # MuJoCo body names the suction cups can hold (= layout object names)
    rope_bodies: tuple[str, ...] = ()  # rope bodies end to end (empty if the scene has no rope)
    spec: SceneSpec | None = field(default=None, repr=False, compare=False)  # what it was built from (scene files save it)

    def compile(self) -> "mujoco.MjModel":
        """Compile the MJCF into a MuJoCo model (imported here: building layouts needs no MuJoCo)."""
        import mujoco

        try:
            return mujoco.MjModel.from_xml_string(self.mjcf_xml)
        except ValueError as exc:  # mujoco reports XML/compile errors as ValueError
            raise SceneError(f"scene {self.name!r} (seed {self.seed}) does not compile in MuJoCo: {exc}") from None


def realise(spec: SceneSpec, desc: RobotDescription, reach: Reach | None = None) -> Scene:
    """A spec as a scene: checked physically possible, ``reachable_by`` by IK, layout and MJCF.

    Raises:
        InvalidSceneError: naming the entry that makes the scene impossible (see
            :func:`drma_sim.scene_spec.check_physical` and :func:`drma_sim.scene_spec.layout_of`).
    """
    check_physical(spec, desc)
    layout = layout_of(spec, reach or Reach.of(desc))
    xml, graspable, rope_bodies = mjcf_of(spec, desc, layout)
    return Scene(spec.name, spec.seed, desc, layout, xml, graspable, rope_bodies, spec)


@dataclass
class _Builder:
    """Collects one built-in scene's locations, objects and fixtures into a :class:`SceneSpec`."""

    name: str
    desc: RobotDescription
    seed: int
    reach: Reach
    locations: list[LocationSpec] = field(default_factory=list)
    objects: list[ObjectSpec] = field(default_factory=list)
    statics: list[FixtureSpec] = field(default_factory=list)
    rope: RopeModel | None = None

    @property
    def top(self) -> float:
        return sm.table_top(self.desc)

    def location(self, name: str, x: float, y: float, size: tuple[float, float], kind: str, words: str, z: float | None = None) -> LocationSpec:
        z = self.top if z is None else z
        loc = LocationSpec(name, (x, y, z), size, kind, words)
        self.locations.append(loc)
        return loc

    def obj(
        self,
        name: str,
        kind: str,
        shape: str,
        size: tuple[float, ...],
        xy: tuple[float, float],
        loc: LocationSpec,
        visual: sm.ObjectVisual,
        handled_by: tuple[str, ...] = SIDES,
        words: str = "",
    ) -> ObjectSpec:
        height = size[1] if shape == "cylinder" else size[2] if shape == "box" else 2 * size[0]
        z = loc.center[2] + height / 2
        o = ObjectSpec(name, kind, shape, size, (xy[0], xy[1], z), loc.name, handled_by, words, visual.mass, visual.rgba, visual.yaw)
        self.objects.append(o)
        return o

    def finish(self, task: str, goal: dict[str, str], constraints: tuple[str, ...], extra: dict, coupled: tuple[tuple[str, ...], ...] = ()) -> Scene:
        spec = SceneSpec(
            self.name,
            task,
            tuple(self.locations),
            tuple(self.objects),
            goal,
            coupled,
            constraints,
            fixtures=tuple(self.statics),
            rope=self.rope,
            seed=self.seed,
            extra=dict(extra, source={"scene": self.name, "seed": self.seed}),
        )
        try:
            return realise(spec, self.desc, self.reach)
        except InvalidSceneError as exc:  # a seed that breaks a built-in scene is a scene bug
            raise SceneError(f"scene {self.name} seed {self.seed}: {exc}") from None


def _jitter(rng: np.random.Generator, bound: tuple[float, float]) -> tuple[float, float]:
    return float(rng.uniform(-bound[0], bound[0])), float(rng.uniform(-bound[1], bound[1]))


# --------------------------------------------------------------------------- bottles
BOTTLE_X = 0.40  # m, row of the bottle areas
BOTTLE_JITTER = (0.025, 0.025)  # m, ± x, y of a bottle around its start area centre


def _bottle_areas(b: _Builder) -> tuple[LocationSpec, LocationSpec]:
    left = b.location("left_area", BOTTLE_X, 0.40, (0.12, 0.12), "area", "the left side area, where the left bottle stands")
    right = b.location("right_area", BOTTLE_X, -0.40, (0.12, 0.12), "area", "the right side area, where the right bottle stands")
    return left, right


def _bottles(b: _Builder, rng: np.random.Generator) -> tuple[ObjectSpec, ObjectSpec]:
    left, right = _bottle_areas(b)
    out = []
    for name, loc, side, rgba in (("bottle_1", left, "left", (0.95, 0.95, 0.98, 1)), ("bottle_2", right, "right", (0.85, 0.55, 0.25, 1))):
        dx, dy = _jitter(rng, BOTTLE_JITTER)
        out.append(
            b.obj(
                name,
                "bottle",
                "cylinder",
                (BOTTLE_RADIUS, BOTTLE_HEIGHT),
                (loc.center[0] + dx, loc.center[1] + dy),
                loc,
                sm.ObjectVisual(BOTTLE_MASS, rgba),
                handled_by=(side,),
                words=f"a medicine bottle in the {side} side area; only the {side} arm may handle it",
            )
        )
    return out[0], out[1]


def _bottle_bounds(b1: ObjectSpec, b2: ObjectSpec) -> dict:
    """Where each bottle may be placed by the seed (documented in the layout's extra data)."""
    return {
        b1.name: {"around": "left_area", "dx": BOTTLE_JITTER[0], "dy": BOTTLE_JITTER[1]},
        b2.name: {"around": "right_area", "dx": BOTTLE_JITTER[0], "dy": BOTTLE_JITTER[1]},
    }


def _bottles_1(b: _Builder, rng: np.random.Generator) -> Scene:
    b1, b2 = _bottles(b, rng)
    b.location("left_tray", BOTTLE_X, 0.21, (0.10, 0.10), "tray", "the left tray, the designated area for the left bottle")
    b.location("right_tray", BOTTLE_X, -0.21, (0.10, 0.10), "tray", "the right tray, the designated area for the right bottle")
    return b.finish(
        "put each medicine bottle into the tray on its own side",
        {b1.name: "left_tray", b2.name: "right_tray"},
        (SIDE_RULE, "a bottle is placed when it stands upright, at rest, inside its tray, released", HOME_RULE),
        {"placement_bounds": _bottle_bounds(b1, b2)},
    )


def _bottles_2(b: _Builder, rng: np.random.Generator) -> Scene:
    b1, b2 = _bottles(b, rng)
    b.location("central_area", BOTTLE_X, 0.0, (0.11, 0.22), "shared", "the central area, with a left and a right slot")
    b.location("central_slot_left", BOTTLE_X, 0.055, (0.08, 0.08), "slot", "the left slot of the central area")
    b.location("central_slot_right", BOTTLE_X, -0.055, (0.08, 0.08), "slot", "the right slot of the central area")
    return b.finish(
        "put both medicine bottles into the central area",
        {b1.name: "central_area", b2.name: "central_area"},
        (SIDE_RULE, "the central area has two slots; each arm places into its own slot so the arms never meet", HOME_RULE),
        {"placement_bounds": _bottle_bounds(b1, b2)},
    )


# --------------------------------------------------------------------------- rope
ROPE_X = 0.35  # m, where the rope lies
ROPE_LENGTH = 0.40  # m between the end pieces
ROPE_END = (0.03, 0.03, 0.02)  # m, graspable end pieces
ROPE_JITTER = (0.01, 0.02, 0.05)  # ± x, y (m) and yaw (rad) of the rope
GROOVE_X = 0.47  # m, centre line of the groove
GROOVE_WIDTH = 0.05  # m, clear width between the rails
RAIL = (0.01, 0.016)  # m, rail width and height
# Capsules of the rope's chain (5 cm each). 12 cost the twin 3× the physics time of 8 (nv 60
# with 12 → MuJoCo's sparse solver path, slower here than the dense one at nv 48) and brought
# the rope scene to 10× real time; the success predicate and the scripted demo hold on seeds 0-9
# with 8 and 6 (benchmarks/bench_twin.py, docs/twin.md).
ROPE_SEGMENTS = 8


def _rope(b: _Builder, rng: np.random.Generator) -> Scene:
    top = b.top
    dx, dy = _jitter(rng, ROPE_JITTER[:2])
    yaw = float(rng.uniform(-ROPE_JITTER[2], ROPE_JITTER[2]))
    half = ROPE_LENGTH / 2
    direction = np.array([np.sin(yaw), -np.cos(yaw), 0.0])  # from the left end to the right end
    centre = np.array([ROPE_X + dx, dy, top + ROPE_END[2] / 2])
    start, end = centre - half * direction, centre + half * direction
    span = ROPE_LENGTH + 2 * ROPE_END[0]
    rope_loc = b.location("rope_start", ROPE_X, 0.0, (0.08, span + 0.06), "area", "where the rope lies at the start")
    b.location("groove", GROOVE_X, 0.0, (GROOVE_WIDTH, span + 0.02), "groove", "the groove: a channel between two rails, parallel to the rope")
    for sign in (1, -1):
        x = GROOVE_X + sign * (GROOVE_WIDTH + RAIL[0]) / 2
        b.statics.append(
            FixtureSpec(f"groove_rail_{'far' if sign > 0 else 'near'}", (x, 0.0, top + RAIL[1] / 2), (RAIL[0], span + 0.02, RAIL[1]), (0.35, 0.35, 0.4, 1))
        )
    b.rope = RopeModel(("rope_end_left", "rope_end_right"), segments=ROPE_SEGMENTS, radius=0.008, mass=0.06)
    hx = ROPE_END[0] / 2
    for name, p, side in (("rope_end_left", start - hx * direction, "left"), ("rope_end_right", end + hx * direction, "right")):
        b.obj(
            name,
            "rope_end",
            "box",
            ROPE_END,
            (float(p[0]), float(p[1])),
            rope_loc,
            sm.ObjectVisual(0.015, (0.85, 0.35, 0.1, 1)),
            words=f"the {side} end of the rope",
        )
    return b.finish(
        "lay the rope into the groove",
        {"rope_end_left": "groove", "rope_end_right": "groove"},
        (
            "the two rope ends must be grasped at the same time, one by each arm, moved together and placed together",
            "both arms must not grasp the same end",
            "the arms must not collide while carrying the rope",
            HOME_RULE,
        ),
        {"placement_bounds": {"rope": {"around": "rope_start", "dx": ROPE_JITTER[0], "dy": ROPE_JITTER[1], "yaw": ROPE_JITTER[2]}}, "rope_length": ROPE_LENGTH},
        coupled=(("rope_end_left", "rope_end_right"),),
    )


# --------------------------------------------------------------------------- blocks
BLOCK_X = 0.44  # m, row of the seven regions
REGION_PITCH, REGION_SIZE = 0.12, (0.11, 0.11)
BLOCK_JITTER = (0.012, 0.015)  # m, ± x, y around the region centre
REGIONS = ("left_of_platform_1", "platform_1", "right_of_platform_1", "central_area", "left_of_platform_2", "platform_2", "right_of_platform_2")


def _blocks(b: _Builder, rng: np.random.Generator) -> Scene:
    locs: dict[str, LocationSpec] = {}
    for i, name in enumerate(REGIONS):
        y = (3 - i) * REGION_PITCH  # region 0 is the robot's leftmost
        words = name.replace("_", " ")
        if name.startswith("platform"):
            b.statics.append(FixtureSpec(name, (BLOCK_X, y, b.top + PLATFORM_HEIGHT / 2), (0.10, 0.10, PLATFORM_HEIGHT), (0.45, 0.45, 0.55, 1)))
            locs[name] = b.location(name, BLOCK_X, y, (0.10, 0.10), "platform", words, z=b.top + PLATFORM_HEIGHT)
        else:
            kind = "shared" if name == "central_area" else "region"
            locs[name] = b.location(name, BLOCK_X, y, REGION_SIZE, kind, words + (" (shared by both arms)" if kind == "shared" else ""))
    cube = (BLOCK_SIZE, BLOCK_SIZE, BLOCK_SIZE)
    start = {"block_1": "left_of_platform_1", "block_2": "left_of_platform_2", "block_3": "right_of_platform_1"}
    kinds = {"block_1": "block_type_1", "block_2": "block_type_1", "block_3": "block_type_2"}
    rgba = {"block_type_1": (0.2, 0.4, 0.85, 1), "block_type_2": (0.85, 0.2, 0.2, 1)}
    for name, where in start.items():
        loc = locs[where]
        dx, dy = _jitter(rng, BLOCK_JITTER)
        yaw = float(rng.uniform(-0.4, 0.4))
        b.obj(
            name,
            kinds[name],
            "box",
            cube,
            (loc.center[0] + dx, loc.center[1] + dy),
            loc,
            sm.ObjectVisual(BLOCK_MASS, rgba[kinds[name]], yaw),
            words=f"a {kinds[name].replace('_', ' ')} block",
        )
    return b.finish(
        "sort the blocks: type 1 blocks onto platform 1, the type 2 block onto platform 2",
        {"block_1": "platform_1", "block_2": "platform_1", "block_3": "platform_2"},
        (
            "type 1 blocks go to platform 1 (left arm), the type 2 block to platform 2 (right arm)",
            "an arm can only reach the regions on its own side and the central area",
            "a block out of an arm's reach is handed over through the central area: one arm puts it there, the other takes it",
            HOME_RULE,
        ),
        {
            "placement_bounds": {n: {"around": w, "dx": BLOCK_JITTER[0], "dy": BLOCK_JITTER[1], "yaw": 0.4} for n, w in start.items()},
            "regions_left_to_right": list(REGIONS),
        },
    )


_BUILDERS: dict[str, Callable[[_Builder, np.random.Generator], Scene]] = {
    "bottles-1": _bottles_1,
    "bottles-2": _bottles_2,
    "rope": _rope,
    "blocks": _blocks,
}


def build_scene(name: str, desc: RobotDescription, seed: int = 0) -> Scene:
    """Build scene ``name`` (one of :data:`SCENE_NAMES`) with object placement from ``seed``.

    Raises:
        SceneError: unknown scene name, negative seed, or a placement the robot cannot solve.
    """
    if name not in _BUILDERS:
        raise SceneError(f"unknown scene {name!r}; scenes are {', '.join(SCENE_NAMES)}")
    if isinstance(seed, bool) or not isinstance(seed, (int, np.integer)) or seed < 0:
        raise SceneError(f"scene seed must be a non-negative integer, got {seed!r}")
    b = _Builder(name, desc, int(seed), Reach.of(desc))
    scene = _BUILDERS[name](b, np.random.default_rng(int(seed)))
    log.debug("built scene %s seed %d: %d objects, %d locations", name, seed, len(scene.layout.objects), len(scene.layout.locations))
    return scene
