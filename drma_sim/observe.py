"""What the physics says the scene looks like now: the agents' observation o_t.

Locations are rectangles (:class:`drma_hw.scene.Location`); an object is *at* the smallest
location whose rectangle contains its centre (a slot before the central area around it).
A held object is reported at ``held:<side>``, an object on no marked location at
:data:`OFF_LOCATIONS`.
"""

from __future__ import annotations

from dataclasses import dataclass, replace

from drma_hw.scene import SceneLayout

from .twin import Twin

OFF_LOCATIONS = "table"  # on the table (or the floor) but in no marked location


@dataclass(frozen=True)
class Observation:
    """Where every object is, read from the physics state."""

    locations: dict[str, str]  # object -> location name, "held:<side>" or OFF_LOCATIONS
    positions: dict[str, tuple[float, float, float]]  # object -> centre (m, world)
    held: dict[str, str | None]  # side -> held object (vacuum-ok), None if nothing
    sim_time: float


def observe(twin: Twin) -> Observation:
    """The current observation of ``twin``'s scene."""
    layout = twin.scene.layout
    held = twin.suction.held()
    held_by = {obj: side for side, obj in held.items() if obj is not None}
    by_area = sorted(layout.locations, key=lambda loc: loc.size[0] * loc.size[1])
    locations, positions = {}, {}
    for o in layout.objects:
        p = twin.body_position(o.name)
        positions[o.name] = (float(p[0]), float(p[1]), float(p[2]))
        if o.name in held_by:
            locations[o.name] = f"held:{held_by[o.name]}"
            continue
        at = next((loc.name for loc in by_area if loc.contains(p[0], p[1])), OFF_LOCATIONS)
        locations[o.name] = at
    return Observation(locations, positions, held, twin.time)


def observed_layout(twin: Twin) -> SceneLayout:
    """The scene's layout with every object's position and location as observed now, for
    replanning from the physical state rather than from what the plan expected."""
    obs = observe(twin)
    layout = twin.scene.layout
    objects = tuple(replace(o, position=obs.positions[o.name], location=obs.locations[o.name]) for o in layout.objects)
    return replace(layout, objects=objects, extra=dict(layout.extra, observed_at=obs.sim_time, held=obs.held))
