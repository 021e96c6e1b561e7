"""Decoders and servers fed arbitrary bytes: named results or clean refusals, never a crash."""

from __future__ import annotations

import struct

from hypothesis import given, settings, strategies as st

from drma_hw.can import objects as od
from drma_hw.can.emcy import decode_error_frame, emergency
from drma_hw.can.emulator import EmulatedDrive, EmulatedIONode
from drma_hw.description import load_description

DESC = load_description()


@given(st.integers(0, 0xFFFF), st.integers(0, 0xFF))
def test_every_emcy_code_gets_a_name(code, register):
    e = emergency(code, register)
    assert e.name and e.text and e.code == code


def test_known_emcy_codes_are_named():
    assert emergency(0x2310).name == "overcurrent"
    assert emergency(0x8611).name == "following_error"
    assert emergency(0x8130).name == "heartbeat"
    assert emergency(0x2311).name == "overcurrent"  # same class of code
    assert emergency(0x0000).is_reset
    assert emergency(0x5123).name.startswith("hardware_")


@given(st.integers(0, 0x1FFFFFFF), st.binary(max_size=8))
def test_error_frames_always_decode(cls, data):
    code, text, fatal = decode_error_frame(cls, data)
    assert code.startswith("bus_") and text
    if cls & 0x40:
        assert code == "bus_off" and fatal


@settings(max_examples=300, derandomize=True)
@given(st.binary(min_size=0, max_size=10))
def test_sdo_server_answers_any_request_without_crashing(data):
    for node in (EmulatedDrive(3, "can0", 2, DESC), EmulatedIONode(20, "can0")):
        resp = node.handle_sdo(data)
        assert resp == b"" or len(resp) == 8
        if len(data) != 8:
            assert resp[0] == 0x80  # abort


@settings(max_examples=200, derandomize=True)
@given(
    st.lists(st.tuples(st.sampled_from([od.RPDO_MAP, od.TPDO_MAP, od.RPDO_COMM, od.TPDO_COMM]), st.integers(0, 8), st.integers(0, 2**32 - 1)), max_size=12),
    st.binary(max_size=8),
)
def test_hostile_pdo_configuration_is_refused_not_fatal(writes, rpdo):
    node = EmulatedDrive(3, "can0", 2, DESC)
    for index, sub, value in writes:
        count = sub == 0 and index in (od.RPDO_MAP, od.TPDO_MAP)  # a mapping's entry count is one byte
        raw = struct.pack("<B" if count else "<I", value & (0xFF if count else 0xFFFFFFFF))
        req = bytes([0x23 | ((4 - len(raw)) << 2)]) + struct.pack("<HB", index, sub) + raw.ljust(4, b"\0")
        resp = node.handle_sdo(req)
        assert len(resp) == 8
    node.nmt = od.NmtState.OPERATIONAL
    for n in node.rpdo_cob_ids().values():
        node.receive_rpdo(n, rpdo)  # returns an error name for short frames, never raises
    node.tpdos_on_sync()
