"""The semantic layout of a task scene: the vocabulary shared by the twin and the agents.

``drma_sim`` builds a :class:`SceneLayout` for each scene (with its seeded object placement),
and ``drma_agents`` plans over it; neither imports the other. A layout is plain data: what
objects exist, where they are, which named locations exist, who can reach what, and the goal.

World frame throughout (m). A location is a rectangle on a surface; an object is "in" a
location when its centre projects inside the rectangle.
"""

from __future__ import annotations

from dataclasses import dataclass, field

from .description import SIDES


@dataclass(frozen=True)
class Location:
    """A named place on the table (an area, a platform, the central shared area, a groove)."""

    name: str
    center: tuple[float, float, float]  # centre of the rectangle, on the surface (z = surface height)
    size: tuple[float, float]  # full extent in x and y
    reachable_by: tuple[str, ...]  # arms that can reach it ("left", "right")
    description: str = ""  # words for the prompt, e.g. "the left side area"
    kind: str = "area"  # area, tray, shared, slot, region, platform, groove (scene files; colours the twin's marking)
    capacity: int | None = None  # most objects it may hold at once (a tray's slots); None: as many as fit

    def contains(self, x: float, y: float, margin: float = 0.0) -> bool:
        """Whether a point's x, y lies inside the rectangle shrunk by ``margin``."""
        return (abs(x - self.center[0]) <= self.size[0] / 2 - margin) and (abs(y - self.center[1]) <= self.size[1] / 2 - margin)


@dataclass(frozen=True)
class SceneObject:
    """A graspable object. ``shape``/``size`` as in :class:`drma_hw.collision.Obstacle`."""

    name: str  # as the agents must write it, e.g. "bottle_1"
    kind: str  # "bottle", "block_type_1", "rope_end", ...
    shape: str  # "cylinder" (radius, height), "box" (x, y, z), "sphere" (radius)
    size: tuple[float, ...]
    position: tuple[float, float, float]  # centre, world frame
    location: str  # name of the location it starts in
    handled_by: tuple[str, ...] = SIDES  # arms allowed to handle it (task rule, not reach)
    description: str = ""

    @property
    def height(self) -> float:
        """Vertical extent (m): the suction cup touches the top at z = centre + height/2."""
        if self.shape == "cylinder":
            return self.size[1]
        if self.shape == "box":
            return self.size[2]
        return 2 * self.size[0]


@dataclass(frozen=True)
class SceneLayout:
    """Everything an agent may know about a scene, and the goal it must reach."""

    name: str  # "bottles-1", "bottles-2", "rope", "blocks"
    task: str  # the plain-language instruction, e.g. "put the two medicine bottles into their trays"
    objects: tuple[SceneObject, ...]
    locations: tuple[Location, ...]
    goal: dict[str, str]  # object name -> location it must end in
    coupled: tuple[tuple[str, ...], ...] = ()  # objects that must be grasped, moved and placed together (rope ends)
    constraints: tuple[str, ...] = ()  # further rules in words, for the prompts
    seed: int = 0
    max_steps: int = 10  # paper: 10-step limit per task
    extra: dict = field(default_factory=dict, compare=False)

    def object(self, name: str) -> SceneObject:
        for o in self.objects:
            if o.name == name:
                return o
        raise KeyError(f"unknown object {name!r}; objects are {', '.join(o.name for o in self.objects)}")

    def location(self, name: str) -> Location:
        for loc in self.locations:
            if loc.name == name:
                return loc
        raise KeyError(f"unknown location {name!r}; locations are {', '.join(loc.name for loc in self.locations)}")

    @property
    def object_names(self) -> tuple[str, ...]:
        return tuple(o.name for o in self.objects)

    @property
    def location_names(self) -> tuple[str, ...]:
        return tuple(loc.name for loc in self.locations)


SLOT_GAP = 0.02  # m, free space between two objects placed side by side in one location


def footprint(obj: SceneObject) -> float:
    """Largest horizontal extent of an object (m)."""
    if obj.shape == "box":
        return float(max(obj.size[0], obj.size[1]))
    return 2.0 * float(obj.size[0])


def slot_candidates(layout: SceneLayout, loc: Location, width: float) -> list[tuple[float, float]]:
    """Places for an object of horizontal extent ``width`` inside ``loc``.

    If the scene marks slots (smaller locations lying inside ``loc``, e.g. the two slots of a
    central area), their centres; otherwise a grid of cells ``width + SLOT_GAP`` wide (one at
    the centre when only one fits). Shared by the world model (where an arm sets an object
    down) and the scene checks (whether a goal location can hold its objects).
    """
    inner = [
        (o.center[0], o.center[1])
        for o in layout.locations
        if o.name != loc.name
        and o.size[0] * o.size[1] < loc.size[0] * loc.size[1]
        and loc.contains(o.center[0], o.center[1])
        and o.size[0] <= loc.size[0] + 1e-9
        and o.size[1] <= loc.size[1] + 1e-9
    ]
    if inner:
        return inner
    pitch = width + SLOT_GAP
    nx = max(1, int((loc.size[0] + SLOT_GAP) / pitch + 1e-9))
    ny = max(1, int((loc.size[1] + SLOT_GAP) / pitch + 1e-9))
    xs = [loc.center[0] + (i - (nx - 1) / 2) * loc.size[0] / nx for i in range(nx)]
    ys = [loc.center[1] + (j - (ny - 1) / 2) * loc.size[1] / ny for j in range(ny)]
    return [(x, y) for x in xs for y in ys]
