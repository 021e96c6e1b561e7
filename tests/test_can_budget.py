"""Bus budget: frame lengths with worst-case stuffing, per-channel load, refusal with numbers."""

from __future__ import annotations

import re

import pytest
from hypothesis import given, strategies as st

from drma_hw.can.budget import BusBudgetError, TrafficLayout, bus_loads, check_budget, default_period, frame_bits, min_period
from drma_hw.description import RobotDescription, load_description, with_channel


def two_bus_description() -> RobotDescription:
    """The robot with its right arm (nodes 9..15) on a second channel, can1."""
    desc = load_description()
    return with_channel(desc, desc.arms["right"].joints, "can1")


@pytest.fixture(scope="module")
def two_bus_desc() -> RobotDescription:
    return two_bus_description()


def test_frame_lengths_match_the_classic_can_figures():
    # 2.0A: 47 + 8n bits with interframe space, worst case ⌊(34 + 8n − 1)/4⌋ stuff bits;
    # the familiar maximum of a full 8-byte frame is 135 bits.
    assert frame_bits(8) == 135
    assert frame_bits(8, worst_case=False) == 111
    assert frame_bits(0) == 55
    assert frame_bits(8, extended=True) == 160
    with pytest.raises(ValueError):
        frame_bits(9)


@given(st.integers(0, 8))
def test_stuffing_never_shortens_a_frame(n):
    assert frame_bits(n) >= frame_bits(n, worst_case=False)
    assert frame_bits(n, extended=True) > frame_bits(n)


def test_one_bus_with_15_drives_cannot_carry_250_hz(desc):
    (load,) = bus_loads(desc, 0.004)
    assert load.frames_per_cycle == 1 + 15 * 2 + 2
    assert load.bits_per_cycle == 55 + 15 * 2 * 115 + 2 * 65
    with pytest.raises(BusBudgetError) as e:
        check_budget(desc, 0.004)
    msg = str(e.value)
    assert "can0" in msg and "15 drives" in msg and "3635 bits" in msg and "92.0%" in msg
    assert re.search(r"Shortest period that fits: 4\.\d\d ms", msg)
    assert default_period(desc) == 0.005
    assert min_period(desc) < 0.005


def test_velocity_feedback_costs_a_frame_per_drive(desc):
    (plain,) = bus_loads(desc, 0.01)
    (vel,) = bus_loads(desc, 0.01, TrafficLayout.with_velocity(True))
    assert vel.frames_per_cycle == plain.frames_per_cycle + 15
    assert default_period(desc, TrafficLayout.with_velocity(True)) == 0.008


def test_joints_spread_over_two_channels_fit_250_hz(two_bus_desc):
    loads = {ld.channel: ld for ld in check_budget(two_bus_desc, 0.004)}
    assert loads["can0"].drives == 8 and loads["can1"].drives == 7
    assert loads["can0"].io_node and not loads["can1"].io_node
    assert all(ld.load < 0.75 for ld in loads.values())
