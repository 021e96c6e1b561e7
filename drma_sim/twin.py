"""The twin's physics: one scene's MuJoCo model and data, the robot's servos and suction.

Both the ``mujoco`` backend and the drive emulator's plant drive the physics through this
class, so there is one servo model:

- each joint has a MuJoCo position actuator (``kp`` from the TOML) and joint damping (the
  servo's velocity loop, ``joint_damping``); gravity is held as the drives' integral action
  would (``gravcomp`` on the robot bodies, see :mod:`drma_sim.scene_model`);
- a new setpoint is interpolated linearly over the control period, as a CSP drive
  interpolates between SYNCs, and the setpoint velocity is fed forward through the damping
  term, so a constant-speed move is tracked without a steady lag.
"""

from __future__ import annotations

import logging
import math
from collections.abc import Callable
from typing import Any

import numpy as np

from drma_hw.description import SIDES

from .errors import TwinError
from .scenes import Scene
from .suction import SuctionCups

log = logging.getLogger(__name__)


class Twin:
    """A scene in MuJoCo with the robot's joints addressed in description order."""

    def __init__(self, scene: Scene) -> None:
        import mujoco

        self._mj = mujoco
        self.scene = scene
        self.description = desc = scene.description
        self.model = scene.compile()
        self.data = mujoco.MjData(self.model)
        m = self.model
        jids = [mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_JOINT, j) for j in desc.joint_names]
        if min(jids) < 0:
            raise TwinError(f"scene {scene.name} lacks robot joints {[j for j, i in zip(desc.joint_names, jids) if i < 0]}")
        self.qadr = np.array([m.jnt_qposadr[j] for j in jids])
        self.dadr = np.array([m.jnt_dofadr[j] for j in jids])
        self.actuators = np.array([mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_ACTUATOR, j) for j in desc.joint_names])
        # The robot's joints and actuators come first and in order in the generated MJCF: slices
        # then address them without numpy's fancy indexing (the twin's per-tick cost is mostly
        # such small calls around mj_step).
        self._q_at, self._dq_at, self._ctrl_at = (_as_slice(a) for a in (self.qadr, self.dadr, self.actuators))
        bad = sorted(int(w) for w in (mujoco.mjtWarning.mjWARN_BADQACC, mujoco.mjtWarning.mjWARN_BADQVEL, mujoco.mjtWarning.mjWARN_BADQPOS))
        self._bad_warnings = _as_slice(np.array(bad))
        self.ctrl_lower, self.ctrl_upper = m.actuator_ctrlrange[self.actuators].T
        self.damping = m.dof_damping[self.dadr].copy()
        self.timestep = float(m.opt.timestep)
        self.suction = SuctionCups(m, scene)
        self._target = desc.home.copy()
        self._carry = 0.0  # s of requested time not yet simulated (less than one timestep)
        self.reset()

    # -- state ----------------------------------------------------------------------
    def reset(self, q: np.ndarray | None = None) -> None:
        """Objects at their seeded placement, robot at ``q`` (default home) and at rest."""
        mj = self._mj
        mj.mj_resetData(self.model, self.data)
        q = self.description.home if q is None else self._check(q, "initial q")
        self.data.qpos[self.qadr] = q
        self._target = q.copy()
        self._carry = 0.0
        self.data.ctrl[self.actuators] = q
        self.suction.reset(self.data)
        mj.mj_forward(self.model, self.data)

    @property
    def time(self) -> float:
        """Simulated time (s)."""
        return float(self.data.time)

    @property
    def q(self) -> np.ndarray:
        return self.data.qpos[self._q_at].copy()

    @property
    def dq(self) -> np.ndarray:
        return self.data.qvel[self._dq_at].copy()

    @property
    def target(self) -> np.ndarray:
        return self._target.copy()

    def kinetic_energy(self) -> float:
        """Kinetic energy (J) of everything in the scene."""
        return float(self.data.energy[1])

    def body_position(self, name: str) -> np.ndarray:
        return self.data.body(name).xpos.copy()

    def body_velocity(self, name: str) -> np.ndarray:
        """Linear velocity (m/s, world) of a body's origin."""
        v = np.zeros(6)
        self._mj.mj_objectVelocity(self.model, self.data, self._mj.mjtObj.mjOBJ_BODY, self._mj.mj_name2id(self.model, self._mj.mjtObj.mjOBJ_BODY, name), v, 0)
        return v[3:].copy()

    def stable(self) -> bool:
        """False once the physics has gone numerically bad (NaN / divergence warnings)."""
        # The warning counters as one array (indexing the list of warning structs one by one
        # cost more per tick than the check itself).
        d = self.data
        qpos = d.qpos
        return not np.count_nonzero(d.warning.number[self._bad_warnings]) and np.count_nonzero(np.isfinite(qpos)) == qpos.size

    # -- commands -------------------------------------------------------------------
    def _check(self, q: np.ndarray, what: str) -> np.ndarray:
        q = np.asarray(q, dtype=float)
        n = self.description.n_joints
        if q.shape != (n,):
            raise TwinError(f"{what} must have shape ({n},), got {q.shape}")
        if np.count_nonzero(np.isfinite(q)) != n:
            raise TwinError(f"{what} contains NaN or inf")
        return q

    def set_suction(self, commands: dict[str, bool]) -> None:
        """Open/close the vacuum valves named in ``commands``."""
        for side, on in commands.items():
            if side not in SIDES:
                raise TwinError(f"unknown suction cup {side!r}; cups are {', '.join(SIDES)}")
            self.suction.command(self.data, side, on)

    def advance(self, q_target: np.ndarray, duration: float, on_step: Callable[[Any], None] | None = None) -> None:
        """Move the servo setpoint to ``q_target`` over ``duration`` seconds of physics.

        The setpoint ramps linearly from the previous one (CSP interpolation) and its
        velocity is fed forward. ``on_step(data)`` is called after every physics step
        (video capture).
        """
        q_target = np.minimum(np.maximum(self._check(q_target, "joint setpoint"), self.ctrl_lower), self.ctrl_upper)
        # Whole timesteps only; the remainder is carried to the next call, so a caller with a
        # period that is not a multiple of the timestep still gets simulated time = wall time.
        steps = (duration + self._carry) / self.timestep
        n = int(math.floor(steps + 1e-9))
        self._carry = max(0.0, (steps - n) * self.timestep)
        start = self._target
        d = self.data
        if n == 0:
            self._target = q_target
            d.ctrl[self._ctrl_at] = q_target
            return
        delta = q_target - start
        mj_step, m, update = self._mj.mj_step, self.model, self.suction.update
        d.qfrc_applied[self._dq_at] = self.damping * delta / (n * self.timestep)  # velocity feed-forward
        ctrl = d.ctrl
        for k in range(1, n + 1):
            ctrl[self._ctrl_at] = q_target if k == n else start + delta * (k / n)
            mj_step(m, d)
            update(d)
            if on_step is not None:
                on_step(d)
        d.qfrc_applied[self._dq_at] = 0.0
        self._target = q_target


def _as_slice(index: np.ndarray) -> slice | np.ndarray:
    """``index`` as a slice when it is a run of consecutive integers (else unchanged)."""
    if len(index) and np.array_equal(index, np.arange(index[0], index[0] + len(index))):
        return slice(int(index[0]), int(index[0]) + len(index))
    return index
