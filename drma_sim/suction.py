"""Suction cups in physics: a weld switched on when a sucking cup seals on an object.

Why a runtime weld rather than MuJoCo's ``adhesion`` actuator: adhesion pulls along contact
normals and the part is then held by friction only, so a 1 m/s carry with the drives'
accelerations lets it slide or spin unless the gain is so high that contacts penetrate and
jitter. A real vacuum cup that has sealed holds its part rigidly up to its rated load. The
weld reproduces that: it is activated only at contact (so a cup that misses holds nothing and
its vacuum-ok switch stays off), it keeps the relative pose of the moment of sealing, and it
is released the tick the valve closes.

Seal condition, checked after every physics step while a cup sucks and holds nothing: a
contact between the cup disc and a graspable body closer than the cup margin, with the
contact normal within :data:`SEAL_ANGLE` of the cup axis (a cup pressed against a bottle's
side at a steep angle does not seal). vacuum-ok = a weld is active.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from drma_hw.description import SIDES

from . import scene_model as sm
from .scenes import Scene

SEAL_ANGLE = math.radians(30.0)  # max angle between contact normal and cup axis for a seal


def _quat_conj(q: np.ndarray) -> np.ndarray:
    return np.array([q[0], -q[1], -q[2], -q[3]])


def _quat_mul(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    w1, x1, y1, z1 = a
    w2, x2, y2, z2 = b
    return np.array(
        [
            w1 * w2 - x1 * x2 - y1 * y2 - z1 * z2,
            w1 * x2 + x1 * w2 + y1 * z2 - z1 * y2,
            w1 * y2 - x1 * z2 + y1 * w2 + z1 * x2,
            w1 * z2 + x1 * y2 - y1 * x2 + z1 * w2,
        ]
    )


@dataclass
class _Cup:
    side: str
    geom: int  # cup disc geom id
    body: int  # robot body carrying the cup (weld body1)
    welds: dict[int, int]  # graspable body id -> equality id
    command: bool = False
    held: int = -1  # body id of the held object, -1 if none


class SuctionCups:
    """The two suction cups of one twin. Call :meth:`update` after every physics step."""

    def __init__(self, model, scene: Scene) -> None:
        import mujoco

        self._mj = mujoco
        self.model = model
        desc = scene.description
        self._body_name = {}
        self.cups: dict[str, _Cup] = {}
        for side in SIDES:
            welds = {}
            for obj in scene.graspable:
                bid = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_BODY, obj)
                welds[bid] = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_EQUALITY, sm.weld_name(side, obj))
                self._body_name[bid] = obj
            self.cups[side] = _Cup(
                side,
                mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_GEOM, sm.cup_geom_name(side)),
                mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_BODY, sm.cup_body_name(desc, side)),
                welds,
            )
        self._cos_seal = math.cos(SEAL_ANGLE)
        # What the cups report, rebuilt only when a valve or a seal changes (the backend reads
        # it every tick; the cups change a few times per task).
        self._waiting: tuple[_Cup, ...] = ()
        self._commands: dict[str, bool] = {}
        self._vacuum: dict[str, bool] = {}
        self._held: dict[str, str | None] = {}
        self._changed()

    def reset(self, data) -> None:
        """Valves closed, nothing held."""
        for cup in self.cups.values():
            cup.command = False
            self._release(data, cup)
        self._changed()

    def command(self, data, side: str, on: bool) -> None:
        """Open (``True``) or close the vacuum valve of ``side``. Closing releases at once."""
        cup = self.cups[side]
        on = bool(on)
        if on == cup.command:
            return  # the loop repeats the valve state every tick; a closed cup holds nothing already
        cup.command = on
        if not on:
            self._release(data, cup)
        self._changed()

    def vacuum_ok(self) -> dict[str, bool]:
        """The pressure switches: a cup has sealed on a part."""
        return dict(self._vacuum)

    def held(self) -> dict[str, str | None]:
        """Name of the body each cup holds (None: nothing)."""
        return dict(self._held)

    @property
    def commands(self) -> dict[str, bool]:
        return dict(self._commands)

    def _changed(self) -> None:
        cups = self.cups.values()
        self._waiting = tuple(c for c in cups if c.command and c.held < 0)
        self._commands = {c.side: c.command for c in cups}
        self._vacuum = {c.side: c.held >= 0 for c in cups}
        self._held = {c.side: (self._body_name[c.held] if c.held >= 0 else None) for c in cups}

    def _release(self, data, cup: _Cup) -> None:
        if cup.held >= 0:
            data.eq_active[cup.welds[cup.held]] = 0
            cup.held = -1
            self._changed()

    def update(self, data) -> None:
        """Seal any sucking, empty cup that touches a graspable part (see module docstring)."""
        waiting = self._waiting
        if not waiting or data.ncon == 0:
            return
        m = self.model
        contact = data.contact
        geoms, dists, frames = contact.geom, contact.dist, contact.frame
        for cup in waiting:
            # The cup's own contacts, found in numpy (a Python loop over every contact of the
            # scene cost the rope scene ~40 µs per physics step while a cup was sucking).
            touching = np.flatnonzero((geoms[: data.ncon] == cup.geom).any(axis=1))
            for i in touching.tolist():
                g1, g2 = geoms[i]
                other = g2 if g1 == cup.geom else g1
                body = int(m.geom_bodyid[other])
                if body not in cup.welds or dists[i] > sm.CUP_MARGIN or self._held_elsewhere(body, cup):
                    continue
                axis = data.geom_xmat[cup.geom].reshape(3, 3)[:, 2]
                if abs(float(np.dot(frames[i][:3], axis))) < self._cos_seal:
                    continue
                self._attach(data, cup, body)
                break

    def _held_elsewhere(self, body: int, cup: _Cup) -> bool:
        return any(c.held == body for c in self.cups.values() if c is not cup)

    def _attach(self, data, cup: _Cup, body: int) -> None:
        # Weld data layout (MuJoCo): [0:3] anchor in body2, [3:6] that point in body1,
        # [6:10] orientation of body2 relative to body1, [10] torque scale. Keep the pose of
        # the moment of sealing: anchor at body2's origin, expressed in body1's frame.
        eq = cup.welds[body]
        p1, q1 = data.xpos[cup.body], data.xquat[cup.body]
        p2, q2 = data.xpos[body], data.xquat[body]
        R1 = data.xmat[cup.body].reshape(3, 3)
        self.model.eq_data[eq, 0:3] = 0.0
        self.model.eq_data[eq, 3:6] = R1.T @ (p2 - p1)
        self.model.eq_data[eq, 6:10] = _quat_mul(_quat_conj(q1), q2)
        self.model.eq_data[eq, 10] = 1.0
        data.eq_active[eq] = 1
        cup.held = body
        self._changed()
