"""Bus budget: how much of each CAN channel the cyclic traffic takes at a loop period.

Per cycle and channel: one SYNC (on every channel, from the master), per drive one RPDO
(controlword + target position) and its TPDOs (statusword + position actual, plus velocity
actual if configured), the suction I/O node's RPDO and TPDO if it sits on that channel;
on top, every node's heartbeat at its own period. Frame lengths are classic CAN 2.0A with
the worst-case bit stuffing (one stuff bit per four bits of the stuffed part), so the
budget holds whatever the data bytes are.
"""

from __future__ import annotations

from dataclasses import dataclass

from ..description import RobotDescription
from ..errors import BackendError
from .frames import IO_PDO, RPDO1, TPDO1, TPDO2

# Candidate loop periods (s) for the default: round numbers drives accept as 0x60C2.
PERIOD_CHOICES = (0.001, 0.002, 0.0025, 0.004, 0.005, 0.008, 0.010, 0.020)
DEFAULT_MAX_LOAD = 0.75  # keep a quarter of the bus for SDO, EMCY, retransmissions


class BusBudgetError(BackendError):
    """The configured traffic does not fit on a bus at the requested period."""


def frame_bits(data_bytes: int, *, extended: bool = False, worst_case: bool = True) -> int:
    """Bits on the wire of one data frame with ``data_bytes`` bytes, including the 3-bit
    interframe space. Worst case adds the maximum stuff bits: the stuffed part (SOF to the
    end of the CRC) of 34 + 8n bits (54 + 8n extended) can carry ⌊(len − 1)/4⌋ stuff bits."""
    if not 0 <= data_bytes <= 8:
        raise ValueError(f"a classic CAN frame carries 0..8 data bytes, not {data_bytes}")
    stuffed = (54 if extended else 34) + 8 * data_bytes
    fixed = stuffed + 13  # CRC delimiter 1, ACK 2, EOF 7, IFS 3
    return fixed + ((stuffed - 1) // 4 if worst_case else 0)


@dataclass(frozen=True)
class TrafficLayout:
    """Frame sizes of the cyclic traffic (data bytes) and the heartbeat period."""

    rpdo_bytes: int = RPDO1.size  # controlword (2) + target position 0x607A (4)
    tpdo_bytes: tuple[int, ...] = (TPDO1.size,)  # statusword (2) + position actual 0x6064 (4)
    io_rpdo_bytes: int = IO_PDO.size  # CiA 401 outputs 0x6200:01
    io_tpdo_bytes: int = IO_PDO.size  # CiA 401 inputs 0x6000:01
    sync_bytes: int = 0
    heartbeat_period: float = 0.1  # s, every node (drives, I/O node, master)

    @classmethod
    def with_velocity(cls, velocity: bool, heartbeat_period: float = 0.1) -> "TrafficLayout":
        """Default layout, with a second TPDO carrying velocity actual 0x606C (4 bytes) if asked."""
        return cls(tpdo_bytes=(TPDO1.size, TPDO2.size) if velocity else (TPDO1.size,), heartbeat_period=heartbeat_period)


@dataclass(frozen=True)
class BusLoad:
    """Load of one channel at one period."""

    channel: str
    bitrate: int  # bit/s
    period: float  # s
    drives: int
    io_node: bool
    frames_per_cycle: int
    bits_per_cycle: int  # worst case, cyclic frames
    heartbeat_bits_per_s: float

    @property
    def frames_per_s(self) -> float:
        return self.frames_per_cycle / self.period + self.heartbeat_bits_per_s / frame_bits(1)

    @property
    def load(self) -> float:
        """Fraction of the bit time used (1.0 = the bus is full)."""
        return (self.bits_per_cycle / self.period + self.heartbeat_bits_per_s) / self.bitrate

    @property
    def cycle_time_on_wire(self) -> float:
        """Seconds the cyclic frames of one cycle occupy the wire."""
        return self.bits_per_cycle / self.bitrate

    def describe(self) -> str:
        return (
            f"{self.channel}: {self.drives} drives{' + I/O node' if self.io_node else ''}, "
            f"{self.frames_per_cycle} frames = {self.bits_per_cycle} bits per {self.period * 1e3:g} ms cycle "
            f"(worst-case stuffing) + heartbeats → {self.load * 100:.1f}% of {self.bitrate / 1e3:g} kbit/s, "
            f"{self.frames_per_s:.0f} frames/s"
        )


def channel_nodes(desc: RobotDescription) -> dict[str, tuple[int, bool]]:
    """channel → (number of drives, has the I/O node)."""
    out: dict[str, tuple[int, bool]] = {}
    for j in desc.joints:
        n, io = out.get(j.can.channel, (0, False))
        out[j.can.channel] = (n + 1, io)
    n, _ = out.get(desc.suction.channel, (0, False))
    out[desc.suction.channel] = (n, True)
    return out


def bus_loads(desc: RobotDescription, period: float, layout: TrafficLayout = TrafficLayout()) -> list[BusLoad]:
    """The load of every channel of ``desc`` at ``period``."""
    if not period > 0:
        raise ValueError(f"period must be positive, got {period}")
    loads = []
    for ch, (drives, io) in channel_nodes(desc).items():
        if ch not in desc.buses:
            raise BusBudgetError(f"channel {ch!r} is used by the joints but has no [buses.{ch}] bitrate in {desc.path}")
        frames = 1 + drives * (1 + len(layout.tpdo_bytes)) + (2 if io else 0)
        bits = frame_bits(layout.sync_bytes) + drives * (frame_bits(layout.rpdo_bytes) + sum(frame_bits(b) for b in layout.tpdo_bytes))
        if io:
            bits += frame_bits(layout.io_rpdo_bytes) + frame_bits(layout.io_tpdo_bytes)
        nodes = drives + (1 if io else 0) + 1  # + the master's own heartbeat
        hb = nodes * frame_bits(1) / layout.heartbeat_period
        loads.append(BusLoad(ch, desc.buses[ch], period, drives, io, frames, bits, hb))
    return loads


def min_period(desc: RobotDescription, layout: TrafficLayout = TrafficLayout(), max_load: float = DEFAULT_MAX_LOAD) -> float:
    """Shortest period (s) at which every channel stays under ``max_load``."""
    worst = 0.0
    for load in bus_loads(desc, 1.0, layout):
        room = max_load * load.bitrate - load.heartbeat_bits_per_s
        if room <= 0:
            raise BusBudgetError(f"{load.channel}: heartbeats alone exceed {max_load:.0%} of the bus")
        worst = max(worst, load.bits_per_cycle / room)
    return worst


def default_period(desc: RobotDescription, layout: TrafficLayout = TrafficLayout(), max_load: float = DEFAULT_MAX_LOAD) -> float:
    """The shortest of :data:`PERIOD_CHOICES` the buses can carry."""
    need = min_period(desc, layout, max_load)
    for p in PERIOD_CHOICES:
        if p >= need:
            return p
    raise BusBudgetError(f"the buses cannot carry the traffic even at {PERIOD_CHOICES[-1] * 1e3:g} ms (need {need * 1e3:.2f} ms)")


def check_budget(desc: RobotDescription, period: float, layout: TrafficLayout = TrafficLayout(), max_load: float = DEFAULT_MAX_LOAD) -> list[BusLoad]:
    """The loads at ``period``; raises :class:`BusBudgetError` naming every channel over
    ``max_load`` with its numbers and the shortest period that would fit."""
    loads = bus_loads(desc, period, layout)
    over = [ld for ld in loads if ld.load > max_load]
    if over:
        need = min_period(desc, layout, max_load)
        lines = "; ".join(ld.describe() for ld in over)
        raise BusBudgetError(
            f"loop period {period * 1e3:g} ms ({1 / period:.0f} Hz) is over the bus budget of {max_load:.0%}: {lines}. "
            f"Shortest period that fits: {need * 1e3:.2f} ms ({1 / need:.0f} Hz); or spread the joints over more channels "
            f"([joints.*.can].channel and [buses.*] in {desc.path})"
        )
    return loads
