"""What the emulated drives move: the plant protocol and the default motor model.

The drive emulator owns one plant for all joints of the robot. Each SYNC it hands the plant
the position targets of every joint (a drive that is not in Operation Enabled holds its
brake: its target is its present position) and the valve commands, and the plant advances
by the interpolation period. The MuJoCo twin implements the same protocol
(``drma_sim.plant.TwinPlant``); drma_hw never imports it, the CLI composes the two.
"""

from __future__ import annotations

from typing import Protocol, runtime_checkable

import numpy as np

from ..description import SIDES, RobotDescription


@runtime_checkable
class Plant(Protocol):
    """The physics behind the emulated drives (SI units, joints in description order)."""

    def reset(self, q: np.ndarray) -> None:
        """Place the joints at ``q`` (rad), at rest, vacuum off."""

    def step(self, q_target: np.ndarray, suction: dict[str, bool], dt: float) -> tuple[np.ndarray, np.ndarray, dict[str, bool]]:
        """Advance ``dt`` seconds with the drives' position loops following ``q_target``
        and the valves set to ``suction`` (side → open). Returns measured joint positions
        (rad), velocities (rad/s) and the vacuum-ok switches (side → part held)."""
        ...


class MotorPlant:
    """Each joint: a drive position loop seen from outside as a first-order lag on
    velocity (time constant ``tau``) that saturates at the motor's speed and torque.

    With a setpoint moving at v the joint trails it by about v·τ — the following error a
    real servo shows. The vacuum switch reports "held" while the valve is open (there is no
    part model here; the twin has one).
    """

    def __init__(self, desc: RobotDescription, *, tau: float = 0.01, speed_margin: float = 1.5, accel_margin: float = 3.0) -> None:
        self.tau = float(tau)
        self.vmax = desc.velocity_limit * speed_margin  # motor can go a bit faster than the joint limit
        self.amax = desc.acceleration_limit * accel_margin
        n = desc.n_joints
        self.q = np.zeros(n)
        self.dq = np.zeros(n)
        self._vacuum = {s: False for s in SIDES}

    def reset(self, q: np.ndarray) -> None:
        self.q = np.asarray(q, dtype=float).copy()
        self.dq = np.zeros_like(self.q)
        self._vacuum = {s: False for s in SIDES}

    def step(self, q_target: np.ndarray, suction: dict[str, bool], dt: float) -> tuple[np.ndarray, np.ndarray, dict[str, bool]]:
        v_cmd = np.clip((np.asarray(q_target, dtype=float) - self.q) / max(self.tau, dt), -self.vmax, self.vmax)
        dv = np.clip(v_cmd - self.dq, -self.amax * dt, self.amax * dt)
        self.dq = self.dq + dv
        self.q = self.q + self.dq * dt
        self._vacuum = {s: bool(suction.get(s, False)) for s in SIDES}
        return self.q.copy(), self.dq.copy(), dict(self._vacuum)
