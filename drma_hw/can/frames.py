"""Byte layouts of the cyclic frames: what the master packs and decodes every tick
(:mod:`~drma_hw.can.cyclic`), maps into the nodes at bring-up (:mod:`~drma_hw.can.bringup`,
which checks canopen's maps against these sizes) and what the bus budget counts
(:mod:`~drma_hw.can.budget`)."""

from __future__ import annotations

import struct

RPDO1 = struct.Struct("<Hi")  # drive: controlword 0x6040, target position 0x607A
TPDO1 = struct.Struct("<Hi")  # drive: statusword 0x6041, position actual 0x6064
TPDO2 = struct.Struct("<i")  # drive: velocity actual 0x606C (with velocity feedback)
IO_PDO = struct.Struct("<B")  # I/O node: digital outputs 0x6200:01 (RPDO) / inputs 0x6000:01 (TPDO)
