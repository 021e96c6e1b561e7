"""Raw encoder reads for the joint calibration: SDO uploads of CiA 402 ``position actual``.

Why SDO and not the control loop's PDOs: during joint calibration the drives stay disabled
(NMT pre-operational, no SYNC, nobody streaming setpoints), so a person can move the joints.
An expedited SDO upload of 0x6064 works in that state on every CiA 402 drive, needs no PDO
mapping and never changes anything on the drive. The ``canopen`` package's SDO client does
the protocol; this module only maps joints to nodes and turns failures into clear errors.
"""

from __future__ import annotations

import logging
import struct

import can
import canopen
from canopen.sdo.exceptions import SdoAbortedError, SdoCommunicationError

from ..can.cia402 import State, decode_statusword
from ..can.objects import POSITION_ACTUAL, STATUSWORD
from ..description import RobotDescription
from ..errors import BackendError, BackendTimeoutError

log = logging.getLogger(__name__)


class SdoCountsReader:
    """Reads raw joint encoder counts over SDO, one python-can bus per channel of the robot.

    The buses are used, not owned: the caller opens and shuts them down. A canopen Network
    (with its own Notifier) is attached to each bus, so nothing else may receive on it.
    """

    def __init__(self, desc: RobotDescription, buses: dict[str, can.BusABC], *, timeout: float = 0.3) -> None:
        self.desc = desc
        self._networks: dict[str, canopen.Network] = {}
        self._nodes: dict[str, canopen.RemoteNode] = {}
        single = len(buses) == 1
        only = next(iter(buses))
        for spec in desc.joints:
            channel = only if single else spec.can.channel
            if channel not in buses:
                raise BackendError(f"joint {spec.name} is on CAN channel {spec.can.channel!r}, no bus was opened for it")
            net = self._networks.get(channel)
            if net is None:
                net = canopen.Network(buses[channel])
                net.notifier = can.Notifier(buses[channel], net.listeners, timeout=0.1)
                self._networks[channel] = net
            node = canopen.RemoteNode(spec.can.node_id, canopen.ObjectDictionary())
            node.sdo.RESPONSE_TIMEOUT = timeout
            net.add_node(node)
            self._nodes[spec.name] = node

    def _upload(self, joint: str, index: int) -> bytes:
        node = self._nodes[joint]
        try:
            return node.sdo.upload(index, 0)
        except SdoCommunicationError as exc:
            raise BackendTimeoutError(
                f"drive of {joint} (node {node.id}) did not answer an SDO read of 0x{index:04X}: {exc}; "
                "is it powered and on the bus, and is the node id right in the calibration file?"
            ) from None
        except SdoAbortedError as exc:
            raise BackendError(f"drive of {joint} (node {node.id}) refused to read 0x{index:04X}: {exc}") from None

    def read_counts(self, joint: str) -> int:
        """Position actual value (counts) of ``joint``'s drive."""
        data = self._upload(joint, POSITION_ACTUAL)
        if len(data) != 4:
            raise BackendError(f"drive of {joint} returned {len(data)} bytes for 0x{POSITION_ACTUAL:04X}, expected 4 (INTEGER32)")
        return struct.unpack("<i", data)[0]

    def check_disabled(self) -> None:
        """Refuse to calibrate while any drive is powered (Operation Enabled): a person is
        about to move the joints by hand."""
        for joint in self.desc.joint_names:
            sw = struct.unpack("<H", self._upload(joint, STATUSWORD)[:2])[0]
            if decode_statusword(sw) == State.OPERATION_ENABLED:
                raise BackendError(f"drive of {joint} is in Operation Enabled: disable the drives before calibrating joints")

    def close(self) -> None:
        """Stop the notifiers (the buses stay open). Safe to call twice."""
        for net in self._networks.values():
            if net.notifier is not None:
                net.notifier.stop()
                net.notifier = None
        self._networks.clear()

    def __enter__(self) -> "SdoCountsReader":
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()
