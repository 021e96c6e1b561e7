"""Success predicates read from the physics state, never from bookkeeping.

An object is *placed* in a location when, in the MuJoCo state:

- its centre projects inside the location's rectangle;
- it stands on the location's surface (centre at surface + half height within
  :data:`HEIGHT_TOL`: not hovering, not lying on its side, not stacked on something);
- it is at rest (linear speed below :data:`REST_SPEED`, angular below :data:`REST_SPIN`);
- it is released: no suction weld holds it and no robot geometry touches it.

The rope is *in the groove* when both end pieces are placed in the groove as above (their
height checked against the groove floor) and every rope body projects inside the groove.
The arms are *home* when every joint is within :data:`HOME_TOL` of the home posture and
still. A task succeeds when every goal object is placed and (by default) the arms are home.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from .twin import Twin

HEIGHT_TOL = 0.006  # m
REST_SPEED = 0.01  # m/s
REST_SPIN = 0.2  # rad/s
HOME_TOL = 0.02  # rad
HOME_SPEED = 0.02  # rad/s


@dataclass(frozen=True)
class Placement:
    """Verdict on one object and its goal location, with the measured numbers."""

    object: str
    location: str
    inside: bool
    on_surface: bool
    resting: bool
    released: bool
    position: tuple[float, float, float]
    speed: float

    @property
    def ok(self) -> bool:
        return self.inside and self.on_surface and self.resting and self.released

    def reason(self) -> str:
        """Why it is not placed (empty if it is)."""
        why = []
        if not self.inside:
            why.append(f"not inside {self.location}")
        if not self.on_surface:
            why.append("not standing on the surface")
        if not self.resting:
            why.append(f"still moving ({self.speed:.3f} m/s)")
        if not self.released:
            why.append("still held or touched by the robot")
        return f"{self.object}: " + ", ".join(why) if why else ""


@dataclass(frozen=True)
class SuccessReport:
    """Whole-task verdict: every goal placement and the arms' posture."""

    placements: tuple[Placement, ...]
    arms_home: bool
    require_home: bool
    extra_reasons: tuple[str, ...] = ()

    @property
    def success(self) -> bool:
        return all(p.ok for p in self.placements) and (self.arms_home or not self.require_home) and not self.extra_reasons

    def reasons(self) -> tuple[str, ...]:
        out = [p.reason() for p in self.placements if not p.ok] + list(self.extra_reasons)
        if self.require_home and not self.arms_home:
            out.append("arms are not back home")
        return tuple(out)


def _robot_bodies(twin: Twin) -> set[int]:
    import mujoco

    m = twin.model
    root = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_BODY, "base_link")
    return {b for b in range(m.nbody) if _descends(m, b, root)}


def _descends(m, body: int, root: int) -> bool:
    while body > 0:
        if body == root:
            return True
        body = int(m.body_parentid[body])
    return False


def touched_by_robot(twin: Twin, body_name: str) -> bool:
    """Whether any robot geometry is in contact with ``body_name`` right now."""
    import mujoco

    m, d = twin.model, twin.data
    target = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_BODY, body_name)
    robot = _robot_bodies(twin)
    for i in range(d.ncon):
        if d.contact.dist[i] > 0:  # reported inside the margin, not touching
            continue
        b1, b2 = (int(m.geom_bodyid[g]) for g in d.contact.geom[i])
        if (b1 == target and b2 in robot) or (b2 == target and b1 in robot):
            return True
    return False


def welded(twin: Twin, body_name: str) -> bool:
    """Whether an active suction weld holds ``body_name`` (read from the equality state)."""
    import mujoco

    m, d = twin.model, twin.data
    bid = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_BODY, body_name)
    return bool(np.any((m.eq_obj2id == bid) & (d.eq_active == 1) & (m.eq_type == mujoco.mjtEq.mjEQ_WELD)))


def placement(twin: Twin, obj: str, location: str) -> Placement:
    """Is ``obj`` placed in ``location``? (see the module docstring)."""
    layout = twin.scene.layout
    o, loc = layout.object(obj), layout.location(location)
    p = twin.body_position(obj)
    v = np.zeros(6)
    import mujoco

    mujoco.mj_objectVelocity(twin.model, twin.data, mujoco.mjtObj.mjOBJ_BODY, mujoco.mj_name2id(twin.model, mujoco.mjtObj.mjOBJ_BODY, obj), v, 0)
    speed, spin = float(np.linalg.norm(v[3:])), float(np.linalg.norm(v[:3]))
    on_surface = abs(p[2] - (loc.center[2] + o.height / 2)) <= HEIGHT_TOL
    return Placement(
        obj,
        location,
        loc.contains(p[0], p[1]),
        bool(on_surface),
        speed <= REST_SPEED and spin <= REST_SPIN,
        not welded(twin, obj) and not touched_by_robot(twin, obj),
        (float(p[0]), float(p[1]), float(p[2])),
        speed,
    )


def rope_in_groove(twin: Twin, groove: str = "groove") -> tuple[tuple[Placement, ...], tuple[str, ...]]:
    """Placements of both rope ends in the groove, and reasons for rope bodies outside it."""
    layout = twin.scene.layout
    loc = layout.location(groove)
    ends = tuple(placement(twin, name, groove) for name in twin.scene.rope_bodies if name in layout.object_names)
    outside = [b for b in twin.scene.rope_bodies if not loc.contains(*twin.body_position(b)[:2])]
    reasons = (f"rope bodies outside the {groove}: {', '.join(outside)}",) if outside else ()
    return ends, reasons


def arms_home(twin: Twin, tol: float = HOME_TOL) -> bool:
    """Every joint within ``tol`` of home and (nearly) still."""
    desc = twin.description
    return bool(np.all(np.abs(twin.q - desc.home) <= tol) and np.all(np.abs(twin.dq) <= HOME_SPEED))


def check_success(twin: Twin, require_home: bool = True) -> SuccessReport:
    """The scene's goal, checked on the current physics state."""
    layout = twin.scene.layout
    extra: tuple[str, ...] = ()
    if twin.scene.rope_bodies:
        groove = next(iter(set(layout.goal.values())))
        rope_ends, extra = rope_in_groove(twin, groove)
        others = tuple(placement(twin, o, loc) for o, loc in layout.goal.items() if o not in twin.scene.rope_bodies)
        placements = rope_ends + others
    else:
        placements = tuple(placement(twin, o, loc) for o, loc in layout.goal.items())
    return SuccessReport(placements, arms_home(twin), require_home, extra)
