"""The CANopen master of the robot: CiA 301 network management and configuration, the
CiA 402 drives in cyclic synchronous position mode and the CiA 401 suction I/O node.

Threads and ownership: per channel one ``canopen.Network`` owns the bus's single Notifier
(python-can ≥ 4.6 allows one per bus); its thread runs the receive callbacks below, which
only decode frames and store the results under ``_lock``. The master's heartbeat is a
python-can periodic task. Everything else — SDO configuration, state machine, RPDOs and
SYNC — is called from the owner's thread (the control loop). Timestamps are
``time.monotonic()``.

canopen provides the SDO client and NMT; PDO encoding, heartbeat/EMCY supervision and the
CiA 402 sequencing are done here because they sit on the hot path (one RPDO per drive and
a SYNC every tick) and need our own fault naming.
"""

from __future__ import annotations

import logging
import struct
import threading
import time
from dataclasses import dataclass
from typing import Any

import can
import numpy as np

from ..backend import Fault
from ..description import SIDES, RobotDescription
from ..errors import BackendError, BackendTimeoutError
from . import objects as od
from .budget import TrafficLayout
from .cia402 import Command, State, decode_statusword, step_towards
from .emcy import decode_emcy, decode_error_frame
from .trace import BusTrace

log = logging.getLogger(__name__)

MASTER_NODE_ID = 0x7F  # node id of the master's heartbeat (drives consume it)
# vcan lockstep: a SYNC waits up to this many periods for the emulated drives' answers. They
# share the CPU with the loop; on a loaded host (load 11 on 2 cores seen) one period is not
# always enough, and a missing answer counts as a missed cycle (two in a row: stale).
LOCKSTEP_PERIODS = 10
SYNC_HISTORY = 1024  # SYNC send times kept, by cycle number modulo this (covers the heartbeat timeout)
_TPDO1 = struct.Struct("<Hi")  # statusword, position actual
_RPDO1 = struct.Struct("<Hi")  # controlword, target position
_VEL = struct.Struct("<i")


@dataclass
class NodeInfo:
    """What ``bus check`` shows of one node."""

    node_id: int
    channel: str
    role: str  # joint name or "suction_io"
    device_type: int = 0
    name: str = ""
    hw_version: str = ""
    sw_version: str = ""
    identity: tuple[int, int, int, int] = (0, 0, 0, 0)  # vendor, product, revision, serial
    nmt_state: str = "unknown"
    drive_state: str = ""
    statusword: int = 0
    error_code: int = 0
    last_heartbeat: float = 0.0


@dataclass
class DriverConfig:
    """Settings of the cyclic traffic. Build it with :meth:`for_robot`: the heartbeat times
    and the drives' following-error window are robot numbers from the description's
    ``[safety]`` table."""

    period: float  # s, SYNC and interpolation period
    heartbeat_period: float  # s, producer heartbeat of every node and of the master
    heartbeat_timeout: float  # s, consumer time (master → nodes and nodes → master)
    following_error_window: float  # rad, drive-side backstop behind the supervisor's limit
    velocity_feedback: bool = False  # second TPDO with 0x606C (costs one frame per drive per cycle)
    boot_timeout: float = 2.0  # s to wait for boot-up messages
    state_timeout: float = 1.0  # s for a state machine step
    sdo_timeout: float = 0.3  # s per SDO response
    wait_for_feedback: float | None = None  # s: sync() waits for every TPDO of the cycle (lockstep)

    @classmethod
    def for_robot(cls, desc: RobotDescription, period: float, **overrides: Any) -> "DriverConfig":
        """Config for ``desc`` at ``period`` s; keyword arguments override any field."""
        s = desc.safety
        fields = {"heartbeat_period": s.heartbeat_period, "heartbeat_timeout": s.heartbeat_timeout,
                  "following_error_window": s.drive_following_error, **overrides}
        return cls(period=period, **fields)

    @property
    def layout(self) -> TrafficLayout:
        """The frame layout the bus budget is computed for."""
        return TrafficLayout(tpdo_bytes=(6, 4) if self.velocity_feedback else (6,), heartbeat_period=self.heartbeat_period)


class _ErrorFrames(can.Listener):
    """Notifier listener for error frames (canopen's listener drops them)."""

    def __init__(self, master: "CanopenMaster", channel: str) -> None:
        self.master, self.channel = master, channel

    def on_message_received(self, msg: can.Message) -> None:
        if msg.is_error_frame:
            self.master._on_error_frame(self.channel, msg)

    def on_error(self, exc: Exception) -> None:
        self.master._raise_fault(Fault("bus", "bus_receive_failed", f"{self.channel}: receive failed: {exc}", time.monotonic()))


class CanopenMaster:
    """Master of the robot's drives and I/O node over one bus per channel."""

    def __init__(self, desc: RobotDescription, buses: dict[str, can.BusABC], config: DriverConfig,
                 *, trace: BusTrace | None = None) -> None:
        import canopen

        self.desc = desc
        self.config = config
        self.buses = buses
        self.trace = trace
        n = desc.n_joints
        self._lock = threading.Lock()
        self._fed = threading.Condition(self._lock)
        # Feedback, written by the Notifier threads.
        self.counts = np.zeros(n, dtype=np.int64)
        self.vel_counts = np.zeros(n, dtype=np.int64)
        self.statuswords = np.zeros(n, dtype=np.int64)
        self.stamps = np.zeros(n)
        self.inputs = 0
        self.inputs_stamp = 0.0
        self._faults: list[Fault] = []
        # SYNC cycles: cycle c (1, 2, ...) was sent at _sync_times[c % SYNC_HISTORY]; each
        # drive's newest TPDO1 answers reply_cycle[j] (0: none yet). A drive answers every
        # SYNC once and a node's frames stay in order on CAN, so a TPDO1 answers the oldest
        # SYNC the drive has not answered yet — a late frame of an earlier cycle is never
        # taken for this cycle's answer, and its stamp is the time of the SYNC it answers.
        self.reply_cycle = np.zeros(n, dtype=np.int64)
        self._sync_times = np.zeros(SYNC_HISTORY)
        self._wait_cycle = 0  # lockstep: the cycle whose answers sync() waits for
        self._replies = 0
        self._expect = 0
        # Command side, written by the owner's thread.
        self.targets = np.zeros(n, dtype=np.int64)
        self.controlword = int(Command.SHUTDOWN)
        self.outputs = 0
        self.sync_count = 0
        self.frames_sent = 0
        self.last_sync = 0.0

        self.joint_channel = {}
        self.node_of_joint: list[int] = []
        self._joint_of: dict[tuple[str, int], int] = {}
        single = len(buses) == 1
        only = next(iter(buses))
        for j, spec in enumerate(desc.joints):
            ch = only if single else spec.can.channel
            if ch not in buses:
                raise BackendError(f"joint {spec.name} is on channel {spec.can.channel!r} but no bus is open for it")
            self.joint_channel[j] = ch
            self.node_of_joint.append(spec.can.node_id)
            if (ch, spec.can.node_id) in self._joint_of:
                raise BackendError(f"node id {spec.can.node_id} is used twice on channel {ch}")
            self._joint_of[(ch, spec.can.node_id)] = j
        self.io_channel = only if single else desc.suction.channel
        self.io_node = desc.suction.node_id
        self.nodes: dict[tuple[str, int], NodeInfo] = {}
        for (ch, nid), j in self._joint_of.items():
            self.nodes[(ch, nid)] = NodeInfo(nid, ch, desc.joints[j].name)
        self.nodes[(self.io_channel, self.io_node)] = NodeInfo(self.io_node, self.io_channel, "suction_io")

        self.networks: dict[str, canopen.Network] = {}
        self.sdo_nodes: dict[tuple[str, int], canopen.RemoteNode] = {}
        self._heartbeat_tasks: list = []
        self._rpdo_msgs: dict[int, can.Message] = {}
        self._sync_msg = can.Message(arbitration_id=od.SYNC, data=b"", is_extended_id=False)
        self._bootups: set[tuple[str, int]] = set()
        self._started = False
        self.started_at = 0.0

    # ------------------------------------------------------------------ start / stop
    def start(self) -> None:
        """Attach to the buses (one Notifier each) and start the master heartbeat."""
        import canopen

        for ch, bus in self.buses.items():
            net = canopen.Network(bus)
            net.NOTIFIER_CYCLE = 0.1  # s the Notifier blocks in recv: bounds how long close() waits
            net.listeners.append(_ErrorFrames(self, ch))
            if self.trace is not None:
                net.listeners.append(self.trace)
            net.connect()
            if self.trace is not None:
                net.send_message = self._traced_send(net, ch)  # canopen's own frames (SDO, NMT) into the trace
            self.networks[ch] = net
            for (c, nid), info in self.nodes.items():
                if c != ch:
                    continue
                node = canopen.RemoteNode(nid, canopen.ObjectDictionary())
                node.sdo.RESPONSE_TIMEOUT = self.config.sdo_timeout
                net.add_node(node)
                self.sdo_nodes[(ch, nid)] = node
                net.subscribe(od.HEARTBEAT + nid, self._cb_heartbeat(ch, nid))
                net.subscribe(od.EMCY_BASE + nid, self._cb_emcy(ch, nid))
                if (ch, nid) in self._joint_of:
                    j = self._joint_of[(ch, nid)]
                    net.subscribe(od.TPDO_BASE[0] + nid, self._cb_tpdo1(j, nid))
                    net.subscribe(od.TPDO_BASE[1] + nid, self._cb_tpdo2(j, nid))
                    self._rpdo_msgs[j] = can.Message(arbitration_id=od.RPDO_BASE[0] + nid, data=bytes(6), is_extended_id=False)
                else:
                    net.subscribe(od.TPDO_BASE[0] + nid, self._cb_inputs(nid))
        self._started = True

    def _traced_send(self, net, ch: str):
        send = net.send_message

        def traced(can_id: int, data: bytes, remote: bool = False) -> None:
            send(can_id, data, remote)
            self.trace.sent(can.Message(arbitration_id=can_id, data=bytes(data), is_extended_id=can_id > 0x7FF,
                                        is_remote_frame=remote, timestamp=time.time()), ch)
        return traced

    def start_heartbeat(self) -> None:
        hb = can.Message(arbitration_id=od.HEARTBEAT + MASTER_NODE_ID, data=bytes([od.NmtState.OPERATIONAL]), is_extended_id=False)
        for bus in self.buses.values():
            self._heartbeat_tasks.append(bus.send_periodic(hb, self.config.heartbeat_period))

    def close(self) -> None:
        """Stop the heartbeat and the Notifiers, shut the buses down. Idempotent."""
        for task in self._heartbeat_tasks:
            try:
                task.stop()
            except Exception:  # a bus already gone
                pass
        self._heartbeat_tasks = []
        for net in self.networks.values():
            try:
                net.disconnect()
            except Exception as exc:
                log.debug("disconnect: %s", exc)
        self.networks = {}
        for bus in self.buses.values():
            bus.shutdown()  # idempotent; covers buses that never got a Network
        if self.trace is not None:
            self.trace.stop()

    # ------------------------------------------------------------------ receive callbacks (Notifier threads)
    def _cb_tpdo1(self, j: int, nid: int):
        def cb(can_id: int, data: bytearray, timestamp: float) -> None:
            now = time.monotonic()
            if len(data) != 6:
                self._raise_fault(Fault(self.desc.joints[j].name, "malformed_pdo",
                                        f"{self.desc.joints[j].name} (node {nid}) sent TPDO1 with {len(data)} bytes, 6 expected", now))
                return
            sw, pos = _TPDO1.unpack(data)
            with self._lock:
                c = self._answered_cycle(j, now)
                self.statuswords[j] = sw
                self.counts[j] = pos
                self.stamps[j] = self._sync_times[c % SYNC_HISTORY] if c else now
                self.reply_cycle[j] = c
                if c and c == self._wait_cycle:
                    self._replies += 1
                    if self._replies >= self._expect:
                        self._fed.notify_all()
        return cb

    def _answered_cycle(self, j: int, now: float) -> int:
        """The SYNC cycle a TPDO1 of drive ``j`` received at ``now`` answers (lock held): the
        oldest one it has not answered — except SYNCs older than the heartbeat timeout, whose
        answers are taken as lost (a dropped frame must not age every later one for ever)."""
        newest = self.sync_count
        c = int(self.reply_cycle[j]) + 1
        if c > newest:
            return newest
        c = max(c, newest - SYNC_HISTORY + 1)
        lost_before = now - self.config.heartbeat_timeout
        while c < newest and self._sync_times[c % SYNC_HISTORY] < lost_before:
            c += 1
        return c

    def missed_cycles(self, now: float) -> np.ndarray:
        """Per joint: SYNC cycles whose answer is due but has not come, counted from the newest
        due cycle back to the drive's newest answer. Due: every SYNC in lockstep (sync()
        waited for it); otherwise a SYNC sent at least half a period ago."""
        with self._lock:
            due = self.sync_count
            if not self.config.wait_for_feedback:
                while due > 0 and self._sync_times[due % SYNC_HISTORY] > now - 0.5 * self.config.period:
                    due -= 1
            return np.maximum(due - self.reply_cycle, 0)

    def _cb_tpdo2(self, j: int, nid: int):
        def cb(can_id: int, data: bytearray, timestamp: float) -> None:
            if len(data) != 4:
                self._raise_fault(Fault(self.desc.joints[j].name, "malformed_pdo",
                                        f"{self.desc.joints[j].name} (node {nid}) sent TPDO2 with {len(data)} bytes, 4 expected", time.monotonic()))
                return
            with self._lock:
                self.vel_counts[j] = _VEL.unpack(data)[0]
        return cb

    def _cb_inputs(self, nid: int):
        def cb(can_id: int, data: bytearray, timestamp: float) -> None:
            if len(data) < 1:
                self._raise_fault(Fault("suction_io", "malformed_pdo", f"suction I/O node {nid} sent an empty TPDO", time.monotonic()))
                return
            with self._lock:
                self.inputs = data[0]
                self.inputs_stamp = time.monotonic()
        return cb

    def _cb_heartbeat(self, ch: str, nid: int):
        info = self.nodes[(ch, nid)]

        def cb(can_id: int, data: bytearray, timestamp: float) -> None:
            if not data:
                return
            state = data[0] & 0x7F
            try:
                name = od.NmtState(state).name.lower()
            except ValueError:
                name = f"0x{state:02X}"
            with self._lock:  # read by check_heartbeats() in the owner's thread
                info.last_heartbeat = time.monotonic()
                info.nmt_state = name
                if state == od.NmtState.BOOTUP:
                    self._bootups.add((ch, nid))
            if state == od.NmtState.BOOTUP:
                if self._started and self.controlword == Command.ENABLE_OPERATION:
                    self._raise_fault(Fault(info.role, "node_reset", f"{info.role} (node {nid}) rebooted while enabled", time.monotonic()))
        return cb

    def _cb_emcy(self, ch: str, nid: int):
        info = self.nodes[(ch, nid)]

        def cb(can_id: int, data: bytearray, timestamp: float) -> None:
            now = time.monotonic()
            try:
                e = decode_emcy(bytes(data))
            except ValueError as exc:
                self._raise_fault(Fault(info.role, "malformed_emcy", f"{info.role} (node {nid}): {exc}", now))
                return
            with self._lock:
                info.error_code = e.code
            if e.is_reset:
                log.info("%s (node %d): EMCY error reset", info.role, nid)
                return
            self._raise_fault(Fault(info.role, f"emcy_{e.name}", f"{info.role} (node {nid}): {e.text} (EMCY 0x{e.code:04X})", now))
        return cb

    def _on_error_frame(self, channel: str, msg: can.Message) -> None:
        code, text, fatal = decode_error_frame(msg.arbitration_id, bytes(msg.data))
        if fatal:
            self._raise_fault(Fault("bus", code, f"{channel}: {text}", time.monotonic()))
        else:
            log.warning("%s: %s", channel, text)

    def _raise_fault(self, fault: Fault) -> None:
        with self._lock:
            if not any(f.code == fault.code and f.source == fault.source for f in self._faults):
                self._faults.append(fault)
                log.warning("%s (%s)", fault.message, fault.code)

    # ------------------------------------------------------------------ faults
    def faults(self) -> tuple[Fault, ...]:
        with self._lock:
            return tuple(self._faults)

    def clear_faults(self) -> None:
        with self._lock:
            self._faults.clear()

    def check_heartbeats(self, now: float) -> None:
        """Raise heartbeat_lost for every node silent longer than the consumer time."""
        with self._lock:
            seen = [(info, info.last_heartbeat) for info in self.nodes.values()]
        for info, last in seen:
            if last and now - last > self.config.heartbeat_timeout:
                self._raise_fault(Fault(info.role, "heartbeat_lost",
                                        f"no heartbeat from {info.role} (node {info.node_id} on {info.channel}) for "
                                        f"{(now - last) * 1e3:.0f} ms (limit {self.config.heartbeat_timeout * 1e3:.0f} ms)", now))

    # ------------------------------------------------------------------ sending
    def _send(self, channel: str, msg: can.Message) -> None:
        try:
            self.buses[channel].send(msg)
        except can.CanError as exc:
            fault = Fault("bus", "bus_send_failed", f"{channel}: cannot send 0x{msg.arbitration_id:03X}: {exc}", time.monotonic())
            self._raise_fault(fault)
            raise BackendError(fault.message) from exc
        self.frames_sent += 1
        if self.trace is not None:
            self.trace.sent(can.Message(arbitration_id=msg.arbitration_id, data=msg.data, is_extended_id=False,
                                        timestamp=time.time()), channel)

    def nmt(self, command: od.NmtCommand, node_id: int = 0) -> None:
        msg = can.Message(arbitration_id=od.NMT, data=bytes([int(command), node_id]), is_extended_id=False)
        for ch in self.buses:
            self._send(ch, msg)

    def send_rpdos(self) -> None:
        """One RPDO1 per drive: the present controlword and target; the outputs to the I/O node."""
        cw = self.controlword
        for j, msg in self._rpdo_msgs.items():
            msg.data = bytearray(_RPDO1.pack(cw, int(self.targets[j])))
            self._send(self.joint_channel[j], msg)

    def seed_targets(self) -> None:
        """Targets := measured positions (enabling must not move a joint)."""
        with self._lock:
            self.targets[:] = self.counts

    def snapshot(self) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, int]:
        """Consistent copy of the feedback: counts, stamps, statuswords, velocity counts, inputs."""
        with self._lock:
            return self.counts.copy(), self.stamps.copy(), self.statuswords.copy(), self.vel_counts.copy(), self.inputs

    def quick_stop(self) -> None:
        """Quick stop (transition 11) to every drive in one burst, then SYNC so synchronous
        RPDOs take effect; the targets stay where they were."""
        self.controlword = int(Command.QUICK_STOP)
        cw, errors = self.controlword, []
        # Best effort to every drive and channel: one dead channel must not keep the quick
        # stop from the others (the drives on it fall back on their heartbeat consumer).
        for j, msg in self._rpdo_msgs.items():
            msg.data = bytearray(_RPDO1.pack(cw, int(self.targets[j])))
            try:
                self._send(self.joint_channel[j], msg)
            except BackendError as exc:
                errors.append(str(exc))
        self._next_cycle()
        for ch in self.buses:
            try:
                self._send(ch, self._sync_msg)
            except BackendError as exc:
                errors.append(str(exc))
        if errors:
            raise BackendError(f"quick stop: {len(errors)} frames not delivered, first: {errors[0]}")

    def send_outputs(self) -> None:
        self._send(self.io_channel, can.Message(arbitration_id=od.RPDO_BASE[0] + self.io_node, data=bytes([self.outputs]), is_extended_id=False))

    def send_sync(self) -> None:
        """SYNC on every channel; with ``wait_for_feedback`` wait for the cycle's TPDOs."""
        self._sync_and_wait(self.config.wait_for_feedback)

    def refresh(self, cycles: int = 2, timeout: float = 0.05) -> None:
        """Outside the loop: a few SYNCs, each waiting for the TPDOs, so the feedback is fresh."""
        for _ in range(cycles):
            self._sync_and_wait(timeout)

    def _next_cycle(self, wait: bool = False) -> int:
        """Number and time the SYNC about to be sent — before it goes out, so an answer that
        comes back at once is already attributed to it."""
        with self._lock:
            self.sync_count += 1
            c = self.sync_count
            self.last_sync = self._sync_times[c % SYNC_HISTORY] = time.monotonic()
            self._wait_cycle = c if wait else 0
            self._replies = 0
            self._expect = len(self._rpdo_msgs)
        return c

    def _sync_and_wait(self, wait: float | None) -> None:
        """One SYNC on every channel; if ``wait`` (s), block until every drive's TPDO of this
        cycle arrived or the wait is over."""
        cycle = self._next_cycle(wait=bool(wait))
        for ch in self.buses:
            self._send(ch, self._sync_msg)
        if wait:
            deadline = self._sync_times[cycle % SYNC_HISTORY] + wait
            with self._fed:
                while self._replies < self._expect:
                    left = deadline - time.monotonic()
                    if left <= 0:
                        break
                    self._fed.wait(left)

    # ------------------------------------------------------------------ SDO
    def _sdo(self, ch: str, nid: int):
        return self.sdo_nodes[(ch, nid)].sdo

    def sdo_write(self, ch: str, nid: int, index: int, sub: int, dtype: od.DataType, value: int) -> None:
        self._sdo_call(ch, nid, index, sub, lambda s: s.download(index, sub, dtype.encode(value)), f"write {value}")

    def sdo_read(self, ch: str, nid: int, index: int, sub: int, dtype: od.DataType) -> int | str:
        raw = self._sdo_call(ch, nid, index, sub, lambda s: s.upload(index, sub), "read")
        return dtype.decode(raw)

    def _sdo_call(self, ch: str, nid: int, index: int, sub: int, fn, what: str):
        import canopen

        role = self.nodes[(ch, nid)].role
        try:
            return fn(self._sdo(ch, nid))
        except canopen.SdoAbortedError as exc:
            raise BackendError(f"{role} (node {nid} on {ch}) refused SDO {what} of 0x{index:04X}:{sub:02X}: {exc}") from None
        except canopen.SdoCommunicationError as exc:
            raise BackendTimeoutError(f"{role} (node {nid} on {ch}) did not answer SDO {what} of 0x{index:04X}:{sub:02X} "
                                      f"within {self.config.sdo_timeout * 1e3:.0f} ms: {exc}") from None
        except can.CanError as exc:
            raise BackendError(f"{ch}: SDO to {role} (node {nid}) failed: {exc}") from None

    # ------------------------------------------------------------------ bring-up
    def boot(self) -> None:
        """NMT reset communication; wait for every node's boot-up."""
        with self._lock:
            self._bootups.clear()
        self.nmt(od.NmtCommand.RESET_COMMUNICATION)
        deadline = time.monotonic() + self.config.boot_timeout
        want = set(self.nodes)
        while time.monotonic() < deadline:
            with self._lock:
                if want <= self._bootups:
                    break
            time.sleep(0.005)
        with self._lock:
            missing = sorted(want - self._bootups)
        if missing:
            names = ", ".join(f"{self.nodes[k].role} (node {k[1]} on {k[0]})" for k in missing)
            raise BackendTimeoutError(f"no boot-up within {self.config.boot_timeout:.1f} s from {len(missing)} of {len(want)} nodes: {names}. "
                                      "Check power, wiring, termination, node ids and bitrate.")

    def configure(self) -> None:
        """SDO configuration of every node (pre-operational), then NMT start."""
        U8, U16, U32, I8, I16, I32 = (od.DataType.UNSIGNED8, od.DataType.UNSIGNED16, od.DataType.UNSIGNED32,
                                      od.DataType.INTEGER8, od.DataType.INTEGER16, od.DataType.INTEGER32)
        cfg = self.config
        value, exp = od.interpolation_period(cfg.period)
        hb_ms = int(round(cfg.heartbeat_period * 1e3))
        consumer = (MASTER_NODE_ID << 16) | int(round(cfg.heartbeat_timeout * 1e3))
        for (ch, nid), info in self.nodes.items():
            w = lambda idx, sub, t, v: self.sdo_write(ch, nid, idx, sub, t, v)  # noqa: E731
            self._identify(ch, nid, info)
            if (ch, nid) in self._joint_of:
                j = self._joint_of[(ch, nid)]
                spec = self.desc.joints[j]
                if info.device_type & 0xFFFF != 402:
                    raise BackendError(f"{spec.name} (node {nid} on {ch}) is not a CiA 402 drive (device type 0x{info.device_type:08X})")
                w(od.MODES_OF_OPERATION, 0, I8, od.MODE_CSP)
                w(od.INTERPOLATION_PERIOD, 1, U8, value)
                w(od.INTERPOLATION_PERIOD, 2, I8, exp)
                w(od.COMM_CYCLE_PERIOD, 0, U32, int(round(cfg.period * 1e6)))
                w(od.SYNC_WINDOW, 0, U32, int(round(cfg.period * 1e6)))  # synchronous PDOs within one cycle of their SYNC
                lo, hi = sorted((spec.can.rad_to_counts(spec.lower), spec.can.rad_to_counts(spec.upper)))
                w(od.SOFTWARE_POSITION_LIMIT, 1, I32, lo)
                w(od.SOFTWARE_POSITION_LIMIT, 2, I32, hi)
                w(od.FOLLOWING_ERROR_WINDOW, 0, U32, int(round(cfg.following_error_window * spec.can.counts_per_rad)))
                w(od.QUICK_STOP_OPTION, 0, I16, 2)
                self._map_pdo(ch, nid, od.RPDO_COMM, od.RPDO_MAP, od.RPDO_BASE[0] + nid, 1,
                              [(od.CONTROLWORD, 0, 16), (od.TARGET_POSITION, 0, 32)])
                self._map_pdo(ch, nid, od.RPDO_COMM + 1, od.RPDO_MAP + 1, od.RPDO_BASE[1] + nid, 1, [])
                self._map_pdo(ch, nid, od.TPDO_COMM, od.TPDO_MAP, od.TPDO_BASE[0] + nid, 1,
                              [(od.STATUSWORD, 0, 16), (od.POSITION_ACTUAL, 0, 32)])
                self._map_pdo(ch, nid, od.TPDO_COMM + 1, od.TPDO_MAP + 1, od.TPDO_BASE[1] + nid, 1,
                              [(od.VELOCITY_ACTUAL, 0, 32)] if cfg.velocity_feedback else [])
                sw = int(self.sdo_read(ch, nid, od.STATUSWORD, 0, U16))
                info.statusword, info.drive_state = sw, decode_statusword(sw).name.lower()
                pos = int(self.sdo_read(ch, nid, od.POSITION_ACTUAL, 0, I32))
                with self._lock:
                    self.counts[j] = pos
                    self.statuswords[j] = sw
            else:
                if info.device_type & 0xFFFF != 401:
                    raise BackendError(f"suction I/O node {nid} on {ch} is not a CiA 401 device (device type 0x{info.device_type:08X})")
                self._map_pdo(ch, nid, od.RPDO_COMM, od.RPDO_MAP, od.RPDO_BASE[0] + nid, 255, [(od.DIGITAL_OUTPUTS, 1, 8)])
                self._map_pdo(ch, nid, od.TPDO_COMM, od.TPDO_MAP, od.TPDO_BASE[0] + nid, 1, [(od.DIGITAL_INPUTS, 1, 8)])
                w(od.DIGITAL_OUTPUTS, 1, U8, 0)
            w(od.PRODUCER_HEARTBEAT, 0, U16, hb_ms)
            w(od.CONSUMER_HEARTBEAT, 1, U32, consumer)

    def _identify(self, ch: str, nid: int, info: NodeInfo) -> None:
        S, U32 = od.DataType.VISIBLE_STRING, od.DataType.UNSIGNED32
        info.device_type = int(self.sdo_read(ch, nid, od.DEVICE_TYPE, 0, U32))
        for attr, idx in (("name", od.DEVICE_NAME), ("hw_version", od.HW_VERSION), ("sw_version", od.SW_VERSION)):
            try:
                setattr(info, attr, str(self.sdo_read(ch, nid, idx, 0, S)).rstrip("\0"))
            except BackendTimeoutError:
                raise
            except BackendError:
                setattr(info, attr, "")  # optional objects
        ident = []
        for sub in (1, 2, 3, 4):
            try:
                ident.append(int(self.sdo_read(ch, nid, od.IDENTITY, sub, U32)))
            except BackendTimeoutError:
                raise
            except BackendError:
                ident.append(0)
        info.identity = tuple(ident)  # type: ignore[assignment]

    def _map_pdo(self, ch: str, nid: int, comm: int, mapping: int, cob: int, ttype: int, entries: list[tuple[int, int, int]]) -> None:
        """CiA 301 §7.4.8 sequence: disable, clear, map, count, transmission type, enable."""
        U8, U32 = od.DataType.UNSIGNED8, od.DataType.UNSIGNED32
        self.sdo_write(ch, nid, comm, 1, U32, cob | od.COB_ID_INVALID)
        self.sdo_write(ch, nid, mapping, 0, U8, 0)
        for i, (idx, sub, bits) in enumerate(entries, start=1):
            self.sdo_write(ch, nid, mapping, i, U32, od.pdo_mapping_entry(idx, sub, bits))
        self.sdo_write(ch, nid, mapping, 0, U8, len(entries))
        self.sdo_write(ch, nid, comm, 2, U8, ttype)
        if entries:
            self.sdo_write(ch, nid, comm, 1, U32, cob)

    def operational(self) -> None:
        self.nmt(od.NmtCommand.START)
        now = self.started_at = time.monotonic()
        for info in self.nodes.values():
            info.last_heartbeat = max(info.last_heartbeat, now)  # heartbeats start now

    # ------------------------------------------------------------------ CiA 402
    def drive_states(self) -> dict[int, State]:
        """joint index → state, from the last statusword of each drive."""
        with self._lock:
            return {j: decode_statusword(int(sw)) for j, sw in enumerate(self.statuswords)}

    def read_states(self, joints: list[int]) -> dict[int, State]:
        """joint index → state, read over SDO (outside the cycle)."""
        out = {}
        for j in joints:
            ch, nid = self.joint_channel[j], self.node_of_joint[j]
            sw = int(self.sdo_read(ch, nid, od.STATUSWORD, 0, od.DataType.UNSIGNED16))
            with self._lock:
                self.statuswords[j] = sw
            out[j] = decode_statusword(sw)
        return out

    def drive_to(self, target: State, joints: list[int] | None = None, *, reset_faults: bool = False) -> None:
        """Walk every drive's state machine to ``target`` through SDO controlwords (all
        drives step together); raises naming the drives that did not follow. A drive in
        FAULT is only reset with ``reset_faults``; otherwise it counts as powered down when
        ``target`` is SWITCH_ON_DISABLED and as an error when it is OPERATION_ENABLED."""
        joints = list(range(self.desc.n_joints)) if joints is None else joints
        for _ in range(6):
            states = self.read_states(joints)
            if not reset_faults:
                faulted = [j for j, s in states.items() if s == State.FAULT]
                if faulted and target == State.OPERATION_ENABLED:
                    raise BackendError("drives in FAULT: " + ", ".join(self.desc.joints[j].name for j in faulted) + "; reset them first")
                states = {j: s for j, s in states.items() if s != State.FAULT}
            todo = {j: step_towards(s, target) for j, s in states.items() if s != target}
            if not todo:
                return
            stuck = [j for j, st in todo.items() if st is None]
            if stuck:
                raise BackendError("cannot bring " + ", ".join(f"{self.desc.joints[j].name} from {states[j].name}" for j in stuck)
                                   + f" to {target.name}")
            for j, (cw, _num) in todo.items():
                ch, nid = self.joint_channel[j], self.node_of_joint[j]
                if cw == Command.FAULT_RESET:  # the reset acts on a rising edge of bit 7
                    self.sdo_write(ch, nid, od.CONTROLWORD, 0, od.DataType.UNSIGNED16, 0)
                self.sdo_write(ch, nid, od.CONTROLWORD, 0, od.DataType.UNSIGNED16, int(cw))
            # Wait until every drive has left the state it was asked to leave.
            deadline = time.monotonic() + self.config.state_timeout
            pending = dict(todo)
            while pending and time.monotonic() < deadline:
                states = self.read_states(list(pending))
                pending = {j: st for j, st in pending.items() if states[j] == _STEP[st[1]][0]}
                if pending:
                    time.sleep(0.002)
        states = self.read_states(joints)
        bad = [j for j, s in states.items() if s != target and not (s == State.FAULT and not reset_faults and target == State.SWITCH_ON_DISABLED)]
        if bad:
            raise BackendTimeoutError("drives did not reach " + target.name + ": "
                                      + ", ".join(f"{self.desc.joints[j].name} is {states[j].name}" for j in bad))


# Transition number → (from, to), for waiting on a step.
_STEP: dict[int, tuple[State, State]] = {
    2: (State.SWITCH_ON_DISABLED, State.READY_TO_SWITCH_ON), 3: (State.READY_TO_SWITCH_ON, State.SWITCHED_ON),
    4: (State.SWITCHED_ON, State.OPERATION_ENABLED), 5: (State.OPERATION_ENABLED, State.SWITCHED_ON),
    6: (State.SWITCHED_ON, State.READY_TO_SWITCH_ON), 7: (State.READY_TO_SWITCH_ON, State.SWITCH_ON_DISABLED),
    8: (State.OPERATION_ENABLED, State.READY_TO_SWITCH_ON), 11: (State.OPERATION_ENABLED, State.QUICK_STOP_ACTIVE),
    12: (State.QUICK_STOP_ACTIVE, State.SWITCH_ON_DISABLED), 15: (State.FAULT, State.SWITCH_ON_DISABLED),
}

def suction_outputs(desc: RobotDescription, suction: dict[str, bool], current: int) -> int:
    """Output byte of the I/O node for valve commands (sides not given keep their bit)."""
    out = current
    for side in SIDES:
        if side in suction:
            bit = 1 << desc.suction.cups[side].output_bit
            out = (out | bit) if suction[side] else (out & ~bit)
    return out


def vacuum_inputs(desc: RobotDescription, inputs: int) -> dict[str, bool]:
    return {side: bool(inputs >> desc.suction.cups[side].vacuum_ok_bit & 1) for side in SIDES}

