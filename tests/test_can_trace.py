"""A bus trace names each bus once: ``canplayer`` must replay one bus onto one interface."""

from __future__ import annotations

from drma_hw.can.backend import virtual_backend
from drma_hw.can.config import LOCKSTEP_PERIODS, DriverConfig
from drma_hw.can.trace import read_trace
from drma_hw.loop import ControlLoop
from drma_hw.trajectory import JointTrajectory
from test_can_budget import two_bus_description

PERIOD = 0.005


def test_each_bus_has_one_channel_name_in_both_directions(tmp_path) -> None:
    d2 = two_bus_description()
    path = tmp_path / "bus.log"
    be = virtual_backend(d2, DriverConfig.for_robot(d2, PERIOD, wait_for_feedback=LOCKSTEP_PERIODS * PERIOD), trace=path)
    with be:
        be.enable()
        loop = ControlLoop.for_robot(be, d2, PERIOD, realtime=False, handle_signals=False)
        assert loop.execute(JointTrajectory.hold(be.read().q, PERIOD, 0.05)).ok
    frames = read_trace(path)
    assert {m.channel for m in frames} == {"can0", "can1"}  # the description's channels, not the private virtual ids
    for ch in ("can0", "can1"):
        on_bus = [m for m in frames if m.channel == ch]
        assert any(m.is_rx for m in on_bus) and any(not m.is_rx for m in on_bus)  # sent and received under the same name
    assert "drma-vcan" not in path.read_text()
