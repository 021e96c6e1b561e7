"""Emulated CANopen devices: the CiA 301 core (object dictionary, SDO server, NMT, PDO
mapping), a CiA 402 servo drive in cyclic synchronous position mode and a CiA 401 digital
I/O node. Pure state machines — no bus, no threads: :mod:`drma_hw.can.emulator` puts them
on a bus. Why by hand: canopen's LocalNode has an SDO server but no PDO support.
"""

from __future__ import annotations

import logging
import struct
from dataclasses import dataclass

import numpy as np

from ..description import RobotDescription
from . import objects as od
from .cia402 import (SW_FOLLOWING_ERROR, SW_FOLLOWING_TARGET, SW_INTERNAL_LIMIT, SW_REMOTE, SW_TARGET_REACHED, State,
                     next_state, statusword_of)
from .emcy import EMCY_CODES, encode_emcy

log = logging.getLogger(__name__)

T = od.DataType
RO, RW, WO = "ro", "rw", "wo"

# SDO abort codes (CiA 301 table 22)
ABORT_CS = 0x0504_0001
ABORT_TOGGLE = 0x0503_0000
ABORT_WRITE_ONLY = 0x0601_0001
ABORT_READ_ONLY = 0x0601_0002
ABORT_NO_OBJECT = 0x0602_0000
ABORT_NOT_MAPPABLE = 0x0604_0041
ABORT_PDO_LENGTH = 0x0604_0042
ABORT_LENGTH = 0x0607_0010
ABORT_NO_SUBINDEX = 0x0609_0011
ABORT_RANGE = 0x0609_0030
ABORT_STATE = 0x0800_0022

VENDOR_ID = 0x0000_0DA4  # unassigned: marks emulated devices


class SdoAbort(Exception):
    def __init__(self, code: int) -> None:
        self.code = code
        super().__init__(f"SDO abort 0x{code:08X}")


@dataclass
class Entry:
    """One object dictionary entry of an emulated node."""

    dtype: od.DataType
    value: int | str
    access: str = RW
    pdo_mappable: bool = False
    name: str = ""


class EmulatedNode:
    """CiA 301 part of an emulated device: object dictionary, SDO server, NMT, PDOs."""

    device_type = 0
    name = "emulated node"
    n_rpdo = 2
    n_tpdo = 2

    def __init__(self, node_id: int, channel: str) -> None:
        self.node_id = node_id
        self.channel = channel
        self.nmt = od.NmtState.BOOTUP
        self.entries: dict[tuple[int, int], Entry] = {}
        self._segment: tuple[bytes, int, int] | None = None  # upload in progress: data, offset, toggle
        self._rpdo_maps: list[list[tuple[int, int, od.DataType]]] = []
        self._tpdo_maps: list[list[tuple[int, int, od.DataType]]] = []
        self._last_event: dict[int, tuple[bytes, float]] = {}
        self._sync_count = 0
        self.last_heartbeat = 0.0
        self.master_seen = 0.0
        self.reset_od()

    # ------------------------------------------------------------------ object dictionary
    def add(self, index: int, sub: int, dtype: od.DataType, value: int | str, access: str = RW, *,
            pdo: bool = False, name: str = "") -> None:
        self.entries[(index, sub)] = Entry(dtype, value, access, pdo, name)

    def reset_od(self) -> None:
        """Power-on values of every entry."""
        self.entries = {}
        self.add(od.DEVICE_TYPE, 0, T.UNSIGNED32, self.device_type, RO, name="device type")
        self.add(od.ERROR_REGISTER, 0, T.UNSIGNED8, 0, RO, pdo=True, name="error register")
        self.add(od.COMM_CYCLE_PERIOD, 0, T.UNSIGNED32, 0, name="communication cycle period")
        self.add(od.SYNC_WINDOW, 0, T.UNSIGNED32, 0, name="synchronous window length")
        self.add(od.DEVICE_NAME, 0, T.VISIBLE_STRING, self.name, RO, name="device name")
        self.add(od.HW_VERSION, 0, T.VISIBLE_STRING, "emu-1", RO, name="hardware version")
        self.add(od.SW_VERSION, 0, T.VISIBLE_STRING, "drma-emulator 1.0", RO, name="software version")
        self.add(od.CONSUMER_HEARTBEAT, 0, T.UNSIGNED8, 1, RO, name="consumer heartbeat time")
        self.add(od.CONSUMER_HEARTBEAT, 1, T.UNSIGNED32, 0, name="consumer heartbeat time 1")
        self.add(od.PRODUCER_HEARTBEAT, 0, T.UNSIGNED16, 0, name="producer heartbeat time")
        self.add(od.IDENTITY, 0, T.UNSIGNED8, 4, RO, name="identity")
        for sub, (v, n) in enumerate(((VENDOR_ID, "vendor id"), (self.product_code, "product code"),
                                      (0x0001_0000, "revision"), (0xE0000 + self.node_id, "serial number")), start=1):
            self.add(od.IDENTITY, sub, T.UNSIGNED32, v, RO, name=n)
        self.add_application_objects()  # before the PDO maps, which point at these
        for n in range(self.n_rpdo):
            self.add(od.RPDO_COMM + n, 0, T.UNSIGNED8, 2, RO, name=f"RPDO{n + 1} communication")
            cob = od.RPDO_BASE[n] + self.node_id
            self.add(od.RPDO_COMM + n, 1, T.UNSIGNED32, cob if n < len(self.default_rpdo) else cob | od.COB_ID_INVALID, name="COB-ID")
            self.add(od.RPDO_COMM + n, 2, T.UNSIGNED8, 255, name="transmission type")
            self._add_map(od.RPDO_MAP + n, self.default_rpdo[n] if n < len(self.default_rpdo) else (), f"RPDO{n + 1} mapping")
        for n in range(self.n_tpdo):
            self.add(od.TPDO_COMM + n, 0, T.UNSIGNED8, 5, RO, name=f"TPDO{n + 1} communication")
            cob = od.TPDO_BASE[n] + self.node_id
            self.add(od.TPDO_COMM + n, 1, T.UNSIGNED32, cob if n < len(self.default_tpdo) else cob | od.COB_ID_INVALID, name="COB-ID")
            self.add(od.TPDO_COMM + n, 2, T.UNSIGNED8, 1, name="transmission type")
            self.add(od.TPDO_COMM + n, 3, T.UNSIGNED16, 0, name="inhibit time")
            self.add(od.TPDO_COMM + n, 5, T.UNSIGNED16, 0, name="event timer")
            self._add_map(od.TPDO_MAP + n, self.default_tpdo[n] if n < len(self.default_tpdo) else (), f"TPDO{n + 1} mapping")
        self._rebuild_maps()

    def _add_map(self, index: int, mapped: tuple[tuple[int, int], ...], name: str) -> None:
        self.add(index, 0, T.UNSIGNED8, len(mapped), name=name)
        for i in range(8):
            if i < len(mapped):
                idx, sub = mapped[i]
                value = od.pdo_mapping_entry(idx, sub, self.entries[(idx, sub)].dtype.bits) if (idx, sub) in self.entries else 0
            else:
                value = 0
            self.add(index, i + 1, T.UNSIGNED32, value, name=f"mapped object {i + 1}")

    # subclasses
    product_code = 0
    default_rpdo: tuple[tuple[tuple[int, int], ...], ...] = ()
    default_tpdo: tuple[tuple[tuple[int, int], ...], ...] = ()

    def add_application_objects(self) -> None:
        """Profile objects (CiA 402 / 401)."""

    def on_write(self, index: int, sub: int, value: int | str) -> None:
        """Application reaction to a written value (SDO or RPDO)."""

    def get(self, index: int, sub: int = 0) -> int | str:
        return self.entries[(index, sub)].value

    def set(self, index: int, sub: int, value: int | str) -> None:
        self.entries[(index, sub)].value = value

    # ------------------------------------------------------------------ SDO server
    def handle_sdo(self, data: bytes) -> bytes:
        """One SDO request → one response (abort on anything unsupported)."""
        if len(data) != 8:
            return self._abort(0, 0, ABORT_CS)
        ccs = data[0] >> 5
        index, sub = struct.unpack_from("<HB", data, 1)
        try:
            if ccs == 1:  # initiate download
                if not data[0] & 0x02:  # segmented download: no object here needs one
                    raise SdoAbort(ABORT_CS)
                n = 4 - ((data[0] >> 2) & 0x03) if data[0] & 0x01 else 4
                self.sdo_write(index, sub, bytes(data[4:4 + n]))
                return struct.pack("<BHB4x", 0x60, index, sub)
            if ccs == 2:  # initiate upload
                raw = self.sdo_read(index, sub)
                if len(raw) <= 4:
                    return struct.pack("<BHB", 0x43 | ((4 - len(raw)) << 2), index, sub) + raw.ljust(4, b"\0")
                self._segment = (raw, 0, 0)
                return struct.pack("<BHBI", 0x41, index, sub, len(raw))
            if ccs == 3:  # upload segment
                if self._segment is None:
                    raise SdoAbort(ABORT_CS)
                raw, off, toggle = self._segment
                t = (data[0] >> 4) & 1
                if t != toggle:
                    self._segment = None
                    raise SdoAbort(ABORT_TOGGLE)
                chunk = raw[off:off + 7]
                last = off + 7 >= len(raw)
                cmd = (t << 4) | ((7 - len(chunk)) << 1) | (1 if last else 0)
                self._segment = None if last else (raw, off + 7, t ^ 1)
                return bytes([cmd]) + chunk.ljust(7, b"\0")
            if ccs == 4:  # abort from the client
                self._segment = None
                return b""
            raise SdoAbort(ABORT_CS)
        except SdoAbort as exc:
            return self._abort(index, sub, exc.code)

    @staticmethod
    def _abort(index: int, sub: int, code: int) -> bytes:
        return struct.pack("<BHBI", 0x80, index, sub, code)

    def _entry(self, index: int, sub: int) -> Entry:
        e = self.entries.get((index, sub))
        if e is None:
            raise SdoAbort(ABORT_NO_SUBINDEX if any(k[0] == index for k in self.entries) else ABORT_NO_OBJECT)
        return e

    def sdo_read(self, index: int, sub: int) -> bytes:
        e = self._entry(index, sub)
        if e.access == WO:
            raise SdoAbort(ABORT_WRITE_ONLY)
        return e.dtype.encode(e.value)

    def sdo_write(self, index: int, sub: int, raw: bytes) -> None:
        e = self._entry(index, sub)
        if e.access == RO:
            raise SdoAbort(ABORT_READ_ONLY)
        if e.dtype.size is not None and len(raw) != e.dtype.size:
            raise SdoAbort(ABORT_LENGTH)
        value = e.dtype.decode(raw)
        self.write_value(index, sub, value)

    def write_value(self, index: int, sub: int, value: int | str) -> None:
        """Write through the checks a real device makes (PDO configuration rules)."""
        if 0x1400 <= index <= 0x1BFF:
            self._check_pdo_write(index, sub, int(value))
        self.entries[(index, sub)].value = value
        if 0x1400 <= index <= 0x1BFF:
            self._rebuild_maps()
        self.on_write(index, sub, value)

    # ------------------------------------------------------------------ PDOs
    def _check_pdo_write(self, index: int, sub: int, value: int) -> None:
        is_map = (index & 0x0200) != 0  # 0x16xx / 0x1Axx
        if not is_map:
            return
        comm = index - 0x0200
        if not self.get(comm, 1) & od.COB_ID_INVALID and not (sub == 0 and value == 0):
            raise SdoAbort(ABORT_STATE)  # mapping may only change while the PDO is disabled
        if sub == 0:
            if value > 8:
                raise SdoAbort(ABORT_RANGE)
            bits = 0
            for i in range(1, value + 1):
                idx, s, b = od.parse_mapping_entry(int(self.get(index, i)))
                e = self.entries.get((idx, s))
                if e is None or not e.pdo_mappable or e.dtype.bits != b:
                    raise SdoAbort(ABORT_NOT_MAPPABLE)
                bits += b
            if bits > 64:
                raise SdoAbort(ABORT_PDO_LENGTH)
        elif value:
            idx, s, b = od.parse_mapping_entry(value)
            e = self.entries.get((idx, s))
            if e is None or not e.pdo_mappable:
                raise SdoAbort(ABORT_NOT_MAPPABLE)

    def _rebuild_maps(self) -> None:
        def build(base: int, count: int) -> list[list[tuple[int, int, od.DataType]]]:
            maps = []
            for n in range(count):
                entries = []
                for i in range(1, int(self.get(base + n, 0)) + 1):
                    idx, s, _ = od.parse_mapping_entry(int(self.get(base + n, i)))
                    entries.append((idx, s, self.entries[(idx, s)].dtype))
                maps.append(entries)
            return maps

        self._rpdo_maps = build(od.RPDO_MAP, self.n_rpdo)
        self._tpdo_maps = build(od.TPDO_MAP, self.n_tpdo)

    def rpdo_cob_ids(self) -> dict[int, int]:
        """Enabled RPDO COB-ID → PDO number."""
        out = {}
        for n in range(self.n_rpdo):
            cob = int(self.get(od.RPDO_COMM + n, 1))
            if not cob & od.COB_ID_INVALID:
                out[cob & 0x7FF] = n
        return out

    def receive_rpdo(self, n: int, data: bytes) -> str | None:
        """Unpack an RPDO into the dictionary; returns an error name for a bad length."""
        if self.nmt != od.NmtState.OPERATIONAL:
            return None
        mapping = self._rpdo_maps[n]
        size = sum(d.size or 0 for _, _, d in mapping)
        if len(data) < size:
            return "pdo_length"
        off = 0
        for idx, s, d in mapping:
            value = d.decode(data[off:off + (d.size or 0)])
            off += d.size or 0
            self.entries[(idx, s)].value = value
            self.on_write(idx, s, value)
        return None

    def tpdo_payload(self, n: int) -> bytes:
        return b"".join(d.encode(self.entries[(idx, s)].value) for idx, s, d in self._tpdo_maps[n])

    def tpdos_on_sync(self) -> list[tuple[int, bytes]]:
        """(COB-ID, payload) of the synchronous TPDOs due at this SYNC."""
        if self.nmt != od.NmtState.OPERATIONAL:
            return []
        self._sync_count += 1
        out = []
        for n in range(self.n_tpdo):
            cob = int(self.get(od.TPDO_COMM + n, 1))
            ttype = int(self.get(od.TPDO_COMM + n, 2))
            if cob & od.COB_ID_INVALID or not 1 <= ttype <= 240 or not self._tpdo_maps[n]:
                continue
            if self._sync_count % ttype == 0:
                out.append((cob & 0x7FF, self.tpdo_payload(n)))
        return out

    def tpdos_on_event(self, now: float) -> list[tuple[int, bytes]]:
        """Event-driven TPDOs (type 254/255): on change, or every event-timer ms."""
        if self.nmt != od.NmtState.OPERATIONAL:
            return []
        out = []
        for n in range(self.n_tpdo):
            cob = int(self.get(od.TPDO_COMM + n, 1))
            ttype = int(self.get(od.TPDO_COMM + n, 2))
            if cob & od.COB_ID_INVALID or ttype < 254 or not self._tpdo_maps[n]:
                continue
            payload = self.tpdo_payload(n)
            last = self._last_event.get(n)
            timer = int(self.get(od.TPDO_COMM + n, 5)) / 1e3
            if last is None or last[0] != payload or (timer > 0 and now - last[1] >= timer):
                self._last_event[n] = (payload, now)
                out.append((cob & 0x7FF, payload))
        return out

    # ------------------------------------------------------------------ NMT
    def nmt_command(self, cmd: int) -> bool:
        """Apply an NMT command; True if a boot-up message is due."""
        if cmd == od.NmtCommand.START:
            self.nmt = od.NmtState.OPERATIONAL
        elif cmd == od.NmtCommand.STOP:
            self.nmt = od.NmtState.STOPPED
        elif cmd == od.NmtCommand.PRE_OPERATIONAL:
            self.nmt = od.NmtState.PRE_OPERATIONAL
        elif cmd in (od.NmtCommand.RESET_NODE, od.NmtCommand.RESET_COMMUNICATION):
            self.reset(application=cmd == od.NmtCommand.RESET_NODE)
            self.nmt = od.NmtState.PRE_OPERATIONAL
            return True
        return False

    def reset(self, application: bool) -> None:
        """Reset communication (and application) objects to power-on values."""
        keep = {k: e.value for k, e in self.entries.items() if k[0] >= 0x2000} if not application else {}
        self.reset_od()
        for k, v in keep.items():
            self.entries[k].value = v
        self._last_event.clear()
        self._sync_count = 0
        self.master_seen = 0.0

    def heartbeat_period(self) -> float:
        return int(self.get(od.PRODUCER_HEARTBEAT, 0)) / 1e3

    def cycle_period(self) -> float:
        """0x1006 communication cycle period in s (0: SYNC not supervised)."""
        return int(self.get(od.COMM_CYCLE_PERIOD, 0)) / 1e6

    def sync_window(self) -> float:
        """0x1007 synchronous window length in s (0: no window)."""
        return int(self.get(od.SYNC_WINDOW, 0)) / 1e6

    def consumer_timeout(self) -> float:
        v = int(self.get(od.CONSUMER_HEARTBEAT, 1))
        return (v & 0xFFFF) / 1e3 if (v >> 16) & 0xFF == od.MASTER_NODE_ID else 0.0


class EmulatedDrive(EmulatedNode):
    """A CiA 402 servo drive on one joint (cyclic synchronous position mode)."""

    device_type = od.DEVICE_TYPE_SERVO
    name = "DRMA emulated CiA402 servo"
    product_code = 0x0402_0001
    default_rpdo = (((od.CONTROLWORD, 0), (od.TARGET_POSITION, 0)),)
    default_tpdo = (((od.STATUSWORD, 0), (od.POSITION_ACTUAL, 0)), ((od.VELOCITY_ACTUAL, 0),))
    QUICK_STOP_DECEL_FACTOR = 2.0  # quick stop ramp: twice the joint's acceleration limit
    # SYNC loss: no SYNC for this many communication cycle periods (0x1006) while in
    # Operation Enabled and streaming → FAULT, EMCY 0x8700. Armed by the first cyclic target
    # (RPDO) after enabling: until then the drive holds its position on its own. Real CSP drives are about this strict or
    # stricter (a few cycles). 100 (0.5 s at 5 ms): the master's hold is a Python thread, and
    # a native call that keeps the GIL in the main thread (collision sweeps, planning) or a
    # host at load 20 (seen while testing) stalls it for more than 100 ms.
    SYNC_LOSS_CYCLES = 100

    def __init__(self, node_id: int, channel: str, joint_index: int, desc: RobotDescription) -> None:
        self.joint_index = joint_index
        self.spec = desc.joints[joint_index]
        self.map = self.spec.can
        self.state = State.SWITCH_ON_DISABLED
        self._prev_cw = 0
        self.q_target = 0.0  # rad, what the plant is told
        self.qs_velocity = 0.0  # quick stop ramp velocity (rad/s)
        self.emcy_pending: list[bytes] = []
        self.sync_seen = 0.0  # last SYNC while streaming in Operation Enabled (0: supervision not armed)
        self.streaming = False  # a cyclic target arrived since entering Operation Enabled
        super().__init__(node_id, channel)

    def add_application_objects(self) -> None:
        a = self.add
        a(od.ERROR_CODE, 0, T.UNSIGNED16, 0, RO, pdo=True, name="error code")
        a(od.CONTROLWORD, 0, T.UNSIGNED16, 0, RW, pdo=True, name="controlword")
        a(od.STATUSWORD, 0, T.UNSIGNED16, statusword_of(State.SWITCH_ON_DISABLED) | SW_REMOTE, RO, pdo=True, name="statusword")
        a(od.QUICK_STOP_OPTION, 0, T.INTEGER16, 2, RW, name="quick stop option code")
        a(od.MODES_OF_OPERATION, 0, T.INTEGER8, 0, RW, pdo=True, name="modes of operation")
        a(od.MODES_DISPLAY, 0, T.INTEGER8, 0, RO, pdo=True, name="modes of operation display")
        a(od.POSITION_ACTUAL, 0, T.INTEGER32, 0, RO, pdo=True, name="position actual value")
        a(od.FOLLOWING_ERROR_WINDOW, 0, T.UNSIGNED32, 0xFFFF_FFFF, RW, name="following error window")
        a(od.VELOCITY_ACTUAL, 0, T.INTEGER32, 0, RO, pdo=True, name="velocity actual value")
        a(od.TORQUE_ACTUAL, 0, T.INTEGER16, 0, RO, pdo=True, name="torque actual value")
        a(od.TARGET_POSITION, 0, T.INTEGER32, 0, RW, pdo=True, name="target position")
        a(od.SOFTWARE_POSITION_LIMIT, 0, T.UNSIGNED8, 2, RO, name="software position limit")
        a(od.SOFTWARE_POSITION_LIMIT, 1, T.INTEGER32, -(2**31), RW, name="min position limit")
        a(od.SOFTWARE_POSITION_LIMIT, 2, T.INTEGER32, 2**31 - 1, RW, name="max position limit")
        a(od.INTERPOLATION_PERIOD, 0, T.UNSIGNED8, 2, RO, name="interpolation time period")
        a(od.INTERPOLATION_PERIOD, 1, T.UNSIGNED8, 1, RW, name="interpolation time period value")
        a(od.INTERPOLATION_PERIOD, 2, T.INTEGER8, -3, RW, name="interpolation time index")
        a(od.SUPPORTED_DRIVE_MODES, 0, T.UNSIGNED32, od.SUPPORTED_CSP | 0x01, RO, name="supported drive modes")

    def interpolation_period(self) -> float:
        return int(self.get(od.INTERPOLATION_PERIOD, 1)) * 10.0 ** int(self.get(od.INTERPOLATION_PERIOD, 2))

    def on_write(self, index: int, sub: int, value: int | str) -> None:
        if index == od.CONTROLWORD:
            self._controlword(int(value))
        elif index == od.MODES_OF_OPERATION:
            self.set(od.MODES_DISPLAY, 0, int(value))
        elif index == od.TARGET_POSITION and self.state == State.OPERATION_ENABLED:
            self.streaming = True

    def write_value(self, index: int, sub: int, value: int | str) -> None:
        if index == od.MODES_OF_OPERATION and int(value) not in (0, 1, od.MODE_CSP):
            raise SdoAbort(ABORT_RANGE)
        super().write_value(index, sub, value)

    def _controlword(self, cw: int) -> None:
        new, number = next_state(self.state, cw, self._prev_cw)
        self._prev_cw = cw
        if number is None or new == self.state:
            return
        if new == State.OPERATION_ENABLED and self.state != State.QUICK_STOP_ACTIVE:
            # Enabling never moves: the target starts where the joint is.
            self.set(od.TARGET_POSITION, 0, int(self.get(od.POSITION_ACTUAL, 0)))
        if new == State.SWITCH_ON_DISABLED and self.state == State.FAULT:
            self.set(od.ERROR_CODE, 0, 0)
            self.set(od.ERROR_REGISTER, 0, 0)
            self.emcy_pending.append(encode_emcy(0x0000, 0))
        if new == State.QUICK_STOP_ACTIVE:
            self.qs_velocity = float("nan")  # taken from the plant at the next step
        if new == State.OPERATION_ENABLED:
            self.sync_seen = 0.0
            self.streaming = False
        log.debug("node %d: %s → %s (transition %d)", self.node_id, self.state.name, new.name, number)
        self.state = new
        self._update_statusword(0.0, False)

    def on_sync(self, now: float) -> None:
        """A SYNC arrived (``now``: its bus time, wall clock)."""
        if self.state == State.OPERATION_ENABLED and self.streaming:
            self.sync_seen = now

    def supervise_sync(self, now: float) -> None:
        """SYNC consumer supervision: the master stopped cycling while the drive is powered."""
        period = self.cycle_period()
        if (self.state == State.OPERATION_ENABLED and period > 0 and self.sync_seen
                and now - self.sync_seen > self.SYNC_LOSS_CYCLES * period):
            log.info("node %d (%s): no SYNC for %.0f ms", self.node_id, self.spec.name, (now - self.sync_seen) * 1e3)
            self.fault(0x8700)

    def fault(self, code: int) -> None:
        """Enter FAULT with an EMCY (brake holds the joint)."""
        if self.state == State.FAULT:
            return
        self.state = State.FAULT
        self.set(od.ERROR_CODE, 0, code)
        self.set(od.ERROR_REGISTER, 0, 0x01 | (0x10 if code >> 12 == 8 else 0x02 if code >> 12 == 2 else 0))
        self.emcy_pending.append(encode_emcy(code, int(self.get(od.ERROR_REGISTER, 0))))
        log.info("node %d (%s): fault 0x%04X %s", self.node_id, self.spec.name, code, EMCY_CODES.get(code, ("", ""))[1])
        self._update_statusword(0.0, False)

    def target_for_plant(self, q: float, dq: float, dt: float) -> float:
        """Position target this drive gives its position loop for the next ``dt``."""
        if self.state == State.OPERATION_ENABLED and int(self.get(od.MODES_DISPLAY, 0)) == od.MODE_CSP:
            counts = int(self.get(od.TARGET_POSITION, 0))
            lo, hi = int(self.get(od.SOFTWARE_POSITION_LIMIT, 1)), int(self.get(od.SOFTWARE_POSITION_LIMIT, 2))
            self._limited = not lo <= counts <= hi
            counts = min(max(counts, lo), hi)
            self.q_target = self.map.counts_to_rad(counts)
        elif self.state == State.QUICK_STOP_ACTIVE:
            if self.qs_velocity != self.qs_velocity:  # NaN: start of the ramp
                self.qs_velocity = dq
            dec = self.QUICK_STOP_DECEL_FACTOR * self.spec.acceleration * dt
            self.qs_velocity = float(np.sign(self.qs_velocity) * max(abs(self.qs_velocity) - dec, 0.0))
            self.q_target = q + self.qs_velocity * dt
            if self.qs_velocity == 0.0 and abs(dq) < 1e-3:
                self.state = State.SWITCH_ON_DISABLED  # quick stop option 2: then switch on disabled
        else:
            self.q_target = q  # brake: hold where it is
        return self.q_target

    def update_feedback(self, q: float, dq: float) -> None:
        self._feedback = (q, dq)
        counts = self.map.rad_to_counts(q)
        self.set(od.POSITION_ACTUAL, 0, max(min(counts, 2**31 - 1), -(2**31)))
        self.set(od.VELOCITY_ACTUAL, 0, max(min(self.map.rad_s_to_counts_s(dq), 2**31 - 1), -(2**31)))
        ferr = False
        if self.state == State.OPERATION_ENABLED:
            err = abs(int(self.get(od.TARGET_POSITION, 0)) - counts)
            ferr = err > int(self.get(od.FOLLOWING_ERROR_WINDOW, 0))
            if ferr:
                self.fault(0x8611)
        self._update_statusword(abs(self.q_target - q), ferr)

    _limited = False

    def _update_statusword(self, err: float, ferr: bool) -> None:
        sw = statusword_of(self.state) | SW_REMOTE
        if self.state == State.OPERATION_ENABLED:
            sw |= SW_FOLLOWING_TARGET
            if err < 1e-3:
                sw |= SW_TARGET_REACHED
            if self._limited:
                sw |= SW_INTERNAL_LIMIT
        if ferr:
            sw |= SW_FOLLOWING_ERROR
        self.set(od.STATUSWORD, 0, sw)

    _feedback = (0.0, 0.0)

    def reset(self, application: bool) -> None:
        super().reset(application)
        if application and self.state != State.FAULT:
            self.state = State.SWITCH_ON_DISABLED
        q, dq = self._feedback
        self.update_feedback(q, dq)  # the encoder does not forget where the joint is


class EmulatedIONode(EmulatedNode):
    """A CiA 401 digital I/O node: outputs switch the vacuum valves, inputs are the
    vacuum-ok pressure switches."""

    device_type = od.DEVICE_TYPE_IO
    name = "DRMA emulated CiA401 suction I/O"
    product_code = 0x0401_0001
    n_rpdo = 1
    n_tpdo = 1
    default_rpdo = (((od.DIGITAL_OUTPUTS, 1),),)
    default_tpdo = (((od.DIGITAL_INPUTS, 1),),)

    def add_application_objects(self) -> None:
        self.add(od.DIGITAL_INPUTS, 0, T.UNSIGNED8, 1, RO, name="read input 8-bit")
        self.add(od.DIGITAL_INPUTS, 1, T.UNSIGNED8, 0, RO, pdo=True, name="inputs 1-8")
        self.add(od.DIGITAL_OUTPUTS, 0, T.UNSIGNED8, 1, RO, name="write output 8-bit")
        self.add(od.DIGITAL_OUTPUTS, 1, T.UNSIGNED8, 0, RW, pdo=True, name="outputs 1-8")


def canopen_object_dictionary(node: EmulatedNode):  # -> canopen.ObjectDictionary
    """The node's object dictionary as a ``canopen.ObjectDictionary``, for third-party
    masters (canopen's RemoteNode / BaseNode402) that want names and types."""
    import canopen
    from canopen.objectdictionary import ODRecord, ODVariable
    from canopen.objectdictionary import datatypes as dt

    types = {T.BOOLEAN: dt.BOOLEAN, T.INTEGER8: dt.INTEGER8, T.INTEGER16: dt.INTEGER16, T.INTEGER32: dt.INTEGER32,
             T.UNSIGNED8: dt.UNSIGNED8, T.UNSIGNED16: dt.UNSIGNED16, T.UNSIGNED32: dt.UNSIGNED32,
             T.VISIBLE_STRING: dt.VISIBLE_STRING}
    result = canopen.ObjectDictionary()
    result.node_id = node.node_id
    by_index: dict[int, list[tuple[int, Entry]]] = {}
    for (idx, sub), e in sorted(node.entries.items()):
        by_index.setdefault(idx, []).append((sub, e))

    def var(name: str, idx: int, sub: int, e: Entry) -> ODVariable:
        v = ODVariable(name, idx, sub)
        v.data_type = types[e.dtype]
        v.access_type = {RO: "ro", RW: "rw", WO: "wo"}[e.access]
        v.pdo_mappable = e.pdo_mappable
        if not isinstance(e.value, str):
            v.default = e.value
        return v

    for idx, subs in by_index.items():
        if len(subs) == 1 and subs[0][0] == 0:
            sub, e = subs[0]
            result.add_object(var(e.name or f"0x{idx:04X}", idx, 0, e))
            continue
        rec = ODRecord(subs[0][1].name or f"0x{idx:04X}", idx)
        for sub, e in subs:
            rec.add_member(var(e.name or f"sub{sub}", idx, sub, e))
        result.add_object(rec)
    return result

