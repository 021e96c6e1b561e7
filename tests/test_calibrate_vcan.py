"""Joint calibration against the emulated CiA 402 drives on a virtual CAN bus: the drives'
true zero offsets and direction signs differ from the file; reading raw counts over SDO at
the marks recovers them, and the ``drma-hw calibrate joints --backend vcan`` command writes
them into a new file."""

from __future__ import annotations

import json
import shutil
from dataclasses import replace
from itertools import count

import can
import numpy as np
import pytest

from drma_hw.calibrate.encoders import SdoCountsReader
from drma_hw.calibrate.joints import calibrate_joints, load_references
from drma_hw.calibrate.rehearsal import EmulatedHands, perturbed_encoders
from drma_hw.calibrate.writer import render_update
from drma_hw.can.emulator import emulate_drives
from drma_hw.cli import main
from drma_hw.description import DEFAULT_DESCRIPTION, load_description
from drma_hw.errors import BackendError, BackendTimeoutError

_channels = count()


@pytest.fixture
def bus_pair():
    """Two ends of a private virtual CAN channel (emulator, reader) and the channel's name."""
    channel = f"calibrate-test-{next(_channels)}"
    a, b = can.Bus(interface="virtual", channel=channel), can.Bus(interface="virtual", channel=channel)
    yield a, b, channel
    a.shutdown()
    b.shutdown()


@pytest.fixture(scope="module")
def desc():
    return load_description()


def test_recovers_true_offsets_and_signs_of_emulated_drives(desc, bus_pair):
    truth = perturbed_encoders(desc, np.random.default_rng(42), max_offset=0.05, flips=4)
    assert sum(t.can.sign != j.can.sign for t, j in zip(truth.joints, desc.joints)) == 4
    refs = replace(load_references(desc), reads=3)
    emulator = emulate_drives(bus_pair[0], truth)
    try:
        with SdoCountsReader(desc, {"can0": bus_pair[1]}) as reader:
            reader.check_disabled()
            result = calibrate_joints(desc, refs, reader, EmulatedHands(emulator))
    finally:
        emulator.stop()
    for t in truth.joints:
        fit = result.fits[t.name]
        assert fit.sign == t.can.sign, t.name
        assert abs(fit.zero_offset - t.can.zero_offset) < t.can.gear_ratio, t.name  # below one count × gear ratio
    new = render_update(DEFAULT_DESCRIPTION, result.update()).description
    assert [j.can for j in new.joints] == [t.can for t in truth.joints]


def test_missing_drive_is_a_clear_timeout(desc, bus_pair):
    emulator = emulate_drives(bus_pair[0], desc)
    moved = replace(desc, joints=tuple(replace(j, can=replace(j.can, node_id=99)) if j.name == "left_3" else j for j in desc.joints))
    try:
        with SdoCountsReader(moved, {"can0": bus_pair[1]}, timeout=0.05) as reader:
            assert reader.read_counts("left_2") == desc.joint("left_2").can.rad_to_counts(desc.home[desc.index("left_2")])
            with pytest.raises(BackendTimeoutError, match=r"drive of left_3 \(node 99\) did not answer"):
                reader.read_counts("left_3")
    finally:
        emulator.stop()


def test_refuses_to_start_while_a_drive_is_enabled(desc, bus_pair):
    import canopen

    emulator = emulate_drives(bus_pair[0], desc)
    master_bus = can.Bus(interface="virtual", channel=bus_pair[2])
    try:
        master = canopen.Network(master_bus)
        master.notifier = can.Notifier(master_bus, master.listeners, timeout=0.1)
        node = master.add_node(desc.joint("right_4").can.node_id, canopen.ObjectDictionary())
        for cw in (0x06, 0x07, 0x0F):  # CiA 402 shutdown, switch on, enable operation
            node.sdo.download(0x6040, 0, cw.to_bytes(2, "little"))
        master.notifier.stop()
        with SdoCountsReader(desc, {"can0": bus_pair[1]}) as reader:
            with pytest.raises(BackendError, match="right_4 is in Operation Enabled"):
                reader.check_disabled()
    finally:
        emulator.stop()
        master_bus.shutdown()


def test_calibrate_joints_command_on_vcan(tmp_path, capsys):
    robot = tmp_path / "robot.toml"
    shutil.copy(DEFAULT_DESCRIPTION, robot)
    before = robot.read_bytes()
    args = ["--robot", str(robot), "--json", "calibrate", "joints", "--backend", "vcan", "--emulate-errors", "3", "--joint", "left_1", "--joint", "right_2"]
    assert main(args) == 0
    out = json.loads(capsys.readouterr().out)
    assert [j["joint"] for j in out["joints"]] == ["left_1", "right_2"]
    assert robot.read_bytes() == before and out["backup"] is None
    truth = perturbed_encoders(load_description(robot), np.random.default_rng(3))
    new = load_description(out["written"])
    for name in ("left_1", "right_2"):
        assert new.joint(name).can == truth.joint(name).can
    assert new.joint("left_3").can == load_description(robot).joint("left_3").can  # not calibrated, not touched
