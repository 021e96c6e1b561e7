"""The drive emulator answers like a CiA 402 drive: a third-party master (canopen's
BaseNode402) drives it through its state machine over SDO and PDO; SDO aborts, NMT and
PDO mapping rules behave as the standards say."""

from __future__ import annotations

import itertools
import time

import can
import canopen
import pytest
from canopen.profiles.p402 import BaseNode402

from drma_hw import emulate_drives
from drma_hw.can import objects as od
from drma_hw.can.cia402 import NEXT_STEP, PATH, State, Command, decode_statusword, next_state, statusword_of
from drma_hw.can.emulator import canopen_object_dictionary

_ids = itertools.count()


@pytest.fixture
def net(desc):
    """Emulated robot on a private virtual channel + a canopen Network on the same channel."""
    channel = f"test-emu-{next(_ids)}"
    emu_bus = can.Bus(interface="virtual", channel=channel)
    emu = emulate_drives(emu_bus, desc)
    network = canopen.Network(can.Bus(interface="virtual", channel=channel))
    network.NOTIFIER_CYCLE = 0.1
    network.connect()
    yield network, emu
    network.disconnect()
    emu.stop()
    emu_bus.shutdown()


def test_third_party_master_drives_the_state_machine_over_sdo_and_pdo(net, desc):
    network, emu = net
    joint = "left_4"
    nid = desc.joint(joint).can.node_id
    node = BaseNode402(nid, canopen_object_dictionary(emu.node(nid)))
    network.add_node(node)
    node.nmt.state = "PRE-OPERATIONAL"
    node.sdo[0x60C2][1].raw = 10  # 10 ms interpolation period, the SYNC period below
    node.setup_402_state_machine()  # reads the PDO configuration over SDO
    assert 0x6041 in node.tpdo_values and 0x6040 in node.rpdo_pointers
    node.nmt.state = "OPERATIONAL"
    network.sync.start(0.01)
    try:
        time.sleep(0.05)
        assert node.state == "SWITCH ON DISABLED"
        node.op_mode = "CYCLIC SYNCHRONOUS POSITION"
        node.state = "OPERATION ENABLED"  # 2, 3, 4 through RPDO controlwords, statusword from TPDOs
        assert node.state == "OPERATION ENABLED"
        assert emu.drive(joint).state == State.OPERATION_ENABLED
        start = node.tpdo_values[0x6064]
        goal = start + 20000
        node.rpdo_pointers[0x607A].raw = goal
        node.rpdo_pointers[0x607A].pdo_parent.transmit()
        deadline = time.monotonic() + 3.0
        while abs(node.tpdo_values[0x6064] - goal) > 50 and time.monotonic() < deadline:
            time.sleep(0.02)
        assert abs(node.tpdo_values[0x6064] - goal) <= 50  # the joint followed the CSP target
        node.state = "SWITCH ON DISABLED"
        assert emu.drive(joint).state == State.SWITCH_ON_DISABLED
    finally:
        network.sync.stop()


def test_sdo_reads_identity_and_refuses_bad_writes(net, desc):
    network, emu = net
    node = network.add_node(2, canopen.ObjectDictionary())
    assert node.sdo.upload(od.DEVICE_NAME, 0).decode() == "DRMA emulated CiA402 servo"  # segmented upload
    assert int.from_bytes(node.sdo.upload(od.DEVICE_TYPE, 0), "little") == od.DEVICE_TYPE_SERVO
    with pytest.raises(canopen.SdoAbortedError) as e:
        node.sdo.download(od.STATUSWORD, 0, b"\x00\x00")
    assert e.value.code == 0x0601_0002  # read only
    with pytest.raises(canopen.SdoAbortedError) as e:
        node.sdo.upload(0x2345, 0)
    assert e.value.code == 0x0602_0000  # no such object
    with pytest.raises(canopen.SdoAbortedError) as e:
        node.sdo.download(od.MODES_OF_OPERATION, 0, bytes([3]))  # profile velocity: not supported
    assert e.value.code == 0x0609_0030
    # PDO mapping may only change while the PDO is disabled
    with pytest.raises(canopen.SdoAbortedError) as e:
        node.sdo.download(od.TPDO_MAP, 1, od.pdo_mapping_entry(od.VELOCITY_ACTUAL, 0, 32).to_bytes(4, "little"))
    assert e.value.code == 0x0800_0022


def test_nmt_reset_sends_boot_up_and_heartbeats_follow_the_configured_time(net, desc):
    network, emu = net
    node = network.add_node(7, canopen.ObjectDictionary())
    node.nmt.state = "RESET COMMUNICATION"
    node.nmt.wait_for_bootup(1.0)
    node.sdo.download(od.PRODUCER_HEARTBEAT, 0, (20).to_bytes(2, "little"))
    node.nmt.state = "OPERATIONAL"
    node.nmt.wait_for_heartbeat(0.5)
    assert node.nmt.state == "OPERATIONAL"


def test_software_limits_clamp_the_target_and_report_it(desc):
    from drma_hw.can.emulator import EmulatedDrive

    d = EmulatedDrive(5, "can0", desc.index("left_4"), desc)
    d.nmt = od.NmtState.OPERATIONAL
    d.update_feedback(2.0, 0.0)
    d.write_value(od.MODES_OF_OPERATION, 0, od.MODE_CSP)
    for cw in (0x06, 0x07, 0x0F):
        d.write_value(od.CONTROLWORD, 0, cw)
    assert d.state == State.OPERATION_ENABLED
    hi = d.map.rad_to_counts(2.1)
    d.write_value(od.SOFTWARE_POSITION_LIMIT, 2, hi)
    d.write_value(od.TARGET_POSITION, 0, d.map.rad_to_counts(3.0))
    q_target = d.target_for_plant(2.0, 0.0, 0.004)
    assert q_target == pytest.approx(2.1, abs=1e-6)
    d.update_feedback(2.0, 0.0)
    assert int(d.get(od.STATUSWORD, 0)) & (1 << 11)  # internal limit active


def test_state_machine_tables_round_trip():
    for s in State:
        assert decode_statusword(statusword_of(s)) == s
    # every master step is a transition the drive accepts
    for (frm, to), (cw, number) in PATH.items():
        got, num = next_state(frm, int(cw), 0)
        assert got == to and num == number, (frm, to)
    assert PATH[(State.SWITCH_ON_DISABLED, NEXT_STEP[(State.SWITCH_ON_DISABLED, State.OPERATION_ENABLED)])] == (Command.SHUTDOWN, 2)
    assert PATH[(State.FAULT, NEXT_STEP[(State.FAULT, State.OPERATION_ENABLED)])] == (Command.FAULT_RESET, 15)
    # after a quick stop the master re-enables from Switch On Disabled (12, 2, 3, 4), never
    # through 16, which would resume the old target without seeding it
    route, s = [], State.QUICK_STOP_ACTIVE
    while s != State.OPERATION_ENABLED:
        s = NEXT_STEP[(s, State.OPERATION_ENABLED)]
        route.append(s)
    assert route == [State.SWITCH_ON_DISABLED, State.READY_TO_SWITCH_ON, State.SWITCHED_ON, State.OPERATION_ENABLED]
    assert next_state(State.OPERATION_ENABLED, 0x000B) == (State.QUICK_STOP_ACTIVE, 11)
    assert next_state(State.FAULT, 0x80, 0x80)[0] == State.FAULT  # reset needs a rising edge


def test_every_route_of_the_master_reaches_its_target_with_the_controlwords_canopen_uses():
    """NEXT_STEP (derived from PATH) leads from every state the master can leave to each
    target, and each step's controlword is the one canopen's CiA 402 table sends."""
    from canopen.profiles.p402 import State402

    name = {s: s.name.replace("_", " ") for s in State}
    for (frm, to), (cmd, _number) in PATH.items():
        assert State402.TRANSITIONTABLE[(name[frm], name[to])] == int(cmd), (frm, to)
    for target in (State.OPERATION_ENABLED, State.SWITCH_ON_DISABLED):
        for start in State:
            if start in (target, State.NOT_READY_TO_SWITCH_ON, State.FAULT_REACTION_ACTIVE):
                continue
            s, steps = start, 0
            while s != target and steps < 6:
                s, steps = NEXT_STEP[(s, target)], steps + 1
            assert s == target, (start, target)


def test_reset_node_keeps_the_encoder_position(desc):
    from drma_hw.can.emulator import EmulatedDrive

    d = EmulatedDrive(5, "can0", desc.index("left_4"), desc)
    d.update_feedback(1.234, 0.0)
    before = d.get(od.POSITION_ACTUAL, 0)
    d.nmt_command(od.NmtCommand.RESET_NODE)
    assert d.get(od.POSITION_ACTUAL, 0) == before == d.map.rad_to_counts(1.234)
    assert d.nmt == od.NmtState.PRE_OPERATIONAL and d.state == State.SWITCH_ON_DISABLED
