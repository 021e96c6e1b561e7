"""The symbolic state of a scene: where each object is, what each arm holds, where each arm is.

Built from a :class:`drma_hw.scene.SceneLayout` (the initial state) or from an
:class:`Observation` (object positions and suction state read from a backend). States are
frozen and hashable so the search planner can use them as graph nodes; object positions are
part of the state because two objects may share a location (two slots of the central area).

An arm is ``at`` :data:`HOME` (its initial posture) or above a named location.
"""

from __future__ import annotations

from dataclasses import dataclass, field, replace
from functools import cached_property
from typing import Iterable

import numpy as np

from drma_hw.description import SIDES
from drma_hw.scene import SLOT_GAP, SceneLayout, footprint, slot_candidates

HOME = "home"
AGENT_OF = {"left": "left_arm", "right": "right_arm"}  # agent names the prompts and replies use
SIDE_OF = {v: k for k, v in AGENT_OF.items()}


@dataclass(frozen=True)
class ObjectState:
    """One object: the location it is in, its centre (world, m) and which arm holds it."""

    name: str
    location: str
    position: tuple[float, float, float]
    held_by: str | None = None  # "left", "right" or None


@dataclass(frozen=True)
class ArmState:
    """One arm: what it holds and where it is (``HOME`` or above a location)."""

    side: str
    holding: str | None = None
    at: str = HOME


@dataclass(frozen=True)
class WorldState:
    """Objects and arms; ``arms`` in :data:`SIDES` order."""

    objects: tuple[ObjectState, ...]
    arms: tuple[ArmState, ...]

    def obj(self, name: str) -> ObjectState:
        for o in self.objects:
            if o.name == name:
                return o
        raise KeyError(name)

    def arm(self, side: str) -> ArmState:
        return self.arms[SIDES.index(side)]

    def with_object(self, new: ObjectState) -> "WorldState":
        return replace(self, objects=tuple(new if o.name == new.name else o for o in self.objects))

    def with_arm(self, new: ArmState) -> "WorldState":
        return replace(self, arms=tuple(new if a.side == new.side else a for a in self.arms))

    @cached_property
    def _key(self) -> tuple:
        return (tuple((o.name, o.location, tuple(round(c, 3) for c in o.position), o.held_by) for o in self.objects), self.arms)

    def key(self) -> tuple:
        """Identity for search: positions rounded to a millimetre (computed once per state)."""
        return self._key

    def situation(self) -> tuple:
        """What the skill rules see: where each object is and who holds it, where each arm is
        and what it holds; no positions (on the twin they differ by millimetres from one
        observation of the same situation to the next)."""
        return (tuple((o.name, o.location, o.held_by) for o in self.objects), self.arms)


@dataclass
class Observation:
    """What a backend reports before a step: object centres (world, m), what each suction
    cup holds, and the joint configuration (15-vector, description order) if known."""

    objects: dict[str, tuple[float, float, float]]
    holding: dict[str, str | None]  # side -> object name or None
    q: np.ndarray | None = None
    arms_at: dict[str, str] = field(default_factory=dict)  # side -> HOME / location, if the backend knows


def initial_state(layout: SceneLayout) -> WorldState:
    """The scene's starting state: every object where the layout puts it, both arms home."""
    objs = tuple(ObjectState(o.name, o.location, tuple(float(c) for c in o.position)) for o in layout.objects)
    return WorldState(objs, tuple(ArmState(s) for s in SIDES))


def locate(layout: SceneLayout, x: float, y: float) -> str | None:
    """Name of the location whose rectangle contains (x, y); the smallest one if nested."""
    inside = [loc for loc in layout.locations if loc.contains(x, y)]
    if not inside:
        return None
    return min(inside, key=lambda loc: loc.size[0] * loc.size[1]).name


def state_from_observation(layout: SceneLayout, obs: Observation, previous: WorldState | None = None) -> WorldState:
    """The symbolic state an observation implies.

    An object outside every location keeps its previous location name (or ``"table"``); an
    arm's ``at`` comes from the observation, else from ``previous``, else ``HOME``.
    """
    objs = []
    for o in layout.objects:
        pos = tuple(float(c) for c in obs.objects.get(o.name, o.position))
        held = next((s for s, h in obs.holding.items() if h == o.name), None)
        loc = locate(layout, pos[0], pos[1])
        if loc is None:
            loc = previous.obj(o.name).location if previous is not None else "table"
        objs.append(ObjectState(o.name, loc, pos, held))
    arms = []
    for s in SIDES:
        at = obs.arms_at.get(s) or (previous.arm(s).at if previous is not None else HOME)
        arms.append(ArmState(s, obs.holding.get(s), at))
    return WorldState(tuple(objs), tuple(arms))


def rests_in(layout: SceneLayout, obj: ObjectState, location: str) -> bool:
    """``obj`` lies in ``location``: located there by name, or inside its area (in one of its
    slots, e.g.: the paper's bottles-2 goal is the central area, and Place sets each bottle in
    a slot of it). The one test of "in its goal" for the goal, the search and the idle steps."""
    return obj.location == location or layout.location(location).contains(obj.position[0], obj.position[1])


def goal_reached(layout: SceneLayout, state: WorldState, require_home: bool = True) -> bool:
    """Every goal object rests (not held) inside its goal location and, if ``require_home``
    (the twin's default: "the task ends with both arms back in their initial posture"),
    both arms are back home with empty cups."""
    for name, loc in layout.goal.items():
        o = state.obj(name)
        if o.held_by is not None or not rests_in(layout, o, loc):
            return False
    if require_home and any(a.at != HOME or a.holding is not None for a in state.arms):
        return False
    return True


def workspace(layout: SceneLayout, side: str) -> tuple[str, ...]:
    """Locations the scene declares reachable by ``side``."""
    return tuple(loc.name for loc in layout.locations if side in loc.reachable_by)


def free_slot(
    layout: SceneLayout,
    state: WorldState,
    location: str,
    obj_name: str,
    side: str,
    taken: Iterable[tuple[float, float]] = (),
) -> tuple[float, float, float] | None:
    """Where ``side`` would set ``obj_name`` down in ``location``: the free slot nearest to
    that arm's side of the robot, or None if the location is full (no free cell, or as many
    objects resting in it as its ``capacity``).

    ``taken``: slots already promised to the other arm in the same step.
    """
    taken = list(taken)
    loc = layout.location(location)
    obj = layout.object(obj_name)
    if loc.capacity is not None:
        resting = [o for o in state.objects if o.held_by is None and o.name != obj_name and loc.contains(o.position[0], o.position[1])]
        if len(resting) + sum(loc.contains(x, y) for x, y in taken) >= loc.capacity:
            return None
    width = footprint(obj)
    others = [(o.position[0], o.position[1], footprint(layout.object(o.name))) for o in state.objects if o.held_by is None and o.name != obj_name]
    others += [(x, y, width) for x, y in taken]
    free = clear_cells(layout, location, width, others)
    if not free:
        return None
    sign = 1.0 if side == "left" else -1.0  # world y points to the robot's left
    x, y = max(free, key=lambda p: (round(sign * p[1], 6), -p[0]))  # own side first, then nearest the robot
    return (float(x), float(y), float(loc.center[2] + obj.height / 2))


def clear_cells(layout: SceneLayout, location: str, width: float, others: Iterable[tuple[float, float, float]]) -> list[tuple[float, float]]:
    """The slot candidates of ``location`` where an object ``width`` wide fits beside the
    objects ``others`` (``(x, y, width)`` each, resting), in candidate order. What
    :func:`free_slot` chooses from; the search's room bound counts them."""
    others = list(others)
    return [
        (x, y)
        for x, y in slot_candidates(layout, layout.location(location), width)
        if all(np.hypot(x - ox, y - oy) >= (width + ow) / 2 + SLOT_GAP / 2 for ox, oy, ow in others)
    ]
