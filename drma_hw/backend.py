"""The backend interface: what the shared control loop talks to.

One interface for the MuJoCo twin, emulated CANopen drives on a virtual bus and the real
robot on SocketCAN. The loop cannot tell them apart.

Lifecycle (after ros2_control's hardware components)::

    UNCONFIGURED --connect()--> INACTIVE --enable()--> ACTIVE
          ^                       |  ^                   |
          +------- close() -------+  +---- disable() ----+
    any state --fault / estop()--> ERROR --reset() (if the cause is gone)--> INACTIVE

- UNCONFIGURED: no communication with the hardware.
- INACTIVE: communication up, states readable, drives not powered, commands rejected.
- ACTIVE: drives powered and following setpoints (brakes off).
- ERROR: a fault or an e-stop; drives powered down or quick-stopped. Latched: only an
  explicit ``reset()`` leaves it, and only into INACTIVE.

``enable()`` must seed the drives' setpoints from their measured positions, so enabling
never moves a joint. ``read()`` and ``write()`` are called once per tick from the loop's
thread; they must not block longer than a fraction of the period.
"""

from __future__ import annotations

import enum
from abc import ABC, abstractmethod
from dataclasses import dataclass, field

import numpy as np

from .description import RobotDescription


class Lifecycle(enum.Enum):
    UNCONFIGURED = "unconfigured"
    INACTIVE = "inactive"
    ACTIVE = "active"
    ERROR = "error"


@dataclass(frozen=True)
class Fault:
    """A named fault: where it came from, a stable code and a readable message."""

    source: str  # joint name, node name ("suction_io"), "bus", "supervisor", ...
    code: str  # stable identifier, e.g. "following_error", "heartbeat_lost", "emcy_overcurrent"
    message: str
    timestamp: float  # time.monotonic() when detected


@dataclass(frozen=True)
class RobotState:
    """One reading of the robot, SI units, timestamps on the monotonic clock."""

    timestamp: float  # when this reading was assembled
    q: np.ndarray  # (nq,) measured joint positions, rad
    dq: np.ndarray  # (nq,) measured joint velocities, rad/s
    joint_stamps: np.ndarray  # (nq,) monotonic time of the newest feedback per joint
    suction_command: dict[str, bool]  # what the valves were last told
    vacuum_ok: dict[str, bool]  # pressure switches: a part is held
    faults: tuple[Fault, ...] = ()
    lifecycle: Lifecycle = Lifecycle.INACTIVE
    extra: dict = field(default_factory=dict)  # backend-specific diagnostics (torques, statuswords, ...)


class Backend(ABC):
    """Base class of every backend. Subclasses implement the abstract methods; the base
    gives the context manager and a safe, idempotent ``close()``."""

    name: str = "backend"

    def __init__(self, description: RobotDescription) -> None:
        self.description = description
        self.lifecycle = Lifecycle.UNCONFIGURED

    @abstractmethod
    def connect(self) -> None:
        """UNCONFIGURED → INACTIVE: open the bus / load the model, check every device answers."""

    @abstractmethod
    def enable(self) -> None:
        """INACTIVE → ACTIVE: power the drives with setpoints seeded from measured positions."""

    @abstractmethod
    def disable(self) -> None:
        """ACTIVE → INACTIVE: controlled power-down (the loop has already ramped to rest)."""

    @abstractmethod
    def read(self) -> RobotState:
        """Latest joint, suction and fault state. Never blocks for new data."""

    @abstractmethod
    def write(self, q: np.ndarray, suction: dict[str, bool] | None = None) -> None:
        """Send one joint position setpoint (rad, already checked by the supervisor) and,
        if given, suction commands. Only valid in ACTIVE."""

    @abstractmethod
    def estop(self) -> None:
        """Immediate quick stop of every drive and vacuum kept as is; enters ERROR (latched)."""

    def reset(self) -> None:
        """Clear a latched ERROR into INACTIVE once the cause is gone (drive fault reset)."""
        self.lifecycle = Lifecycle.INACTIVE

    def sync(self) -> None:
        """Called by the loop once per tick after write(): advance simulated time, send a
        CANopen SYNC, … Default: nothing."""

    def _shutdown(self) -> None:
        """Release resources (bus, threads, renderer). Called once by close()."""

    def close(self) -> None:
        """Disable if active and release everything. Safe to call twice."""
        if getattr(self, "_closed", False):
            return
        self._closed = True
        try:
            if self.lifecycle == Lifecycle.ACTIVE:
                self.disable()
        finally:
            self._shutdown()
            self.lifecycle = Lifecycle.UNCONFIGURED

    def __enter__(self) -> "Backend":
        if self.lifecycle == Lifecycle.UNCONFIGURED:
            self.connect()
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()
