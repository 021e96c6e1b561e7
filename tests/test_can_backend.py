"""CanBackend on emulated drives (virtual bus): bring-up, homing through CSP setpoints,
suction, traces, several channels, and the guarantee that no setpoint outside a joint's
limits ever reaches the bus, whatever trajectory the loop is handed."""

from __future__ import annotations

import struct

import can
import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings, strategies as st

from drma_hw.backend import Lifecycle
from drma_hw.can.backend import virtual_backend
from drma_hw.can.cia402 import State
from drma_hw.can.config import LOCKSTEP_PERIODS, DriverConfig
from drma_hw.can.trace import read_trace
from drma_hw.errors import BackendError, BackendTimeoutError
from drma_hw.loop import COMPLETED, ControlLoop
from drma_hw.motion import plan_joint_move
from drma_hw.trajectory import JointTrajectory

from test_can_budget import two_bus_description

PERIOD = 0.005


def _spy(be, ch="can0"):
    return can.Bus(interface="virtual", channel=be.virtual_channels[ch])


def _drain(bus):
    out = []
    while (m := bus.recv(0)) is not None:
        out.append(m)
    return out


def _targets(frames, desc):
    """joint index → list of RPDO1 target counts sent with controlword enable operation."""
    idx = {j.can.node_id: i for i, j in enumerate(desc.joints)}
    out: dict[int, list[int]] = {i: [] for i in range(desc.n_joints)}
    for m in frames:
        nid = m.arbitration_id - 0x200
        if nid in idx and len(m.data) == 6:
            cw, t = struct.unpack("<Hi", bytes(m.data))
            if cw == 0x000F:
                out[idx[nid]].append(t)
    return out


def _loop(be, desc, realtime=True):
    return ControlLoop.for_robot(be, desc, PERIOD, realtime=realtime, handle_signals=False)


def test_home_brings_every_drive_up_and_arrives_within_tolerance(desc):
    q0 = np.clip(desc.home + 0.15, desc.lower, desc.upper)
    be = virtual_backend(desc, DriverConfig.for_robot(desc, PERIOD, wait_for_feedback=LOCKSTEP_PERIODS * PERIOD), q0=q0)
    spy = _spy(be)
    try:
        be.connect()
        assert be.lifecycle == Lifecycle.INACTIVE
        be.enable()
        assert set(be.master.drive_states().values()) == {State.OPERATION_ENABLED}
        assert {d.state for d in be.emulator.drives} == {State.OPERATION_ENABLED}
        start = be.read()
        assert np.allclose(start.q, q0, atol=1e-5)
        _drain(spy)
        traj = plan_joint_move(desc, start.q, desc.home, PERIOD)
        res = _loop(be, desc).execute(traj)
        assert res.status == COMPLETED, res.summary()
        assert np.max(np.abs(be.read().q - desc.home)) < 1e-3
        assert np.max(np.abs(be.emulator.positions() - desc.home)) < 1e-3  # the joints really are there
        sent = _targets(_drain(spy), desc)
        for j, spec in enumerate(desc.joints):
            # one CSP setpoint per tick per drive; then the hold between motions repeats the last
            assert len(sent[j]) >= res.stats.ticks
            assert sent[j][0] == spec.can.rad_to_counts(start.q[j]) or abs(sent[j][0] - spec.can.rad_to_counts(start.q[j])) <= 1
            assert set(sent[j][res.stats.ticks - 1 :]) == {spec.can.rad_to_counts(desc.home[j])}
        be.disable()
        assert {d.state for d in be.emulator.drives} == {State.SWITCH_ON_DISABLED}
    finally:
        be.close()
        spy.shutdown()


def test_suction_valves_and_vacuum_switches_go_through_the_io_node(desc):
    be = virtual_backend(desc, DriverConfig.for_robot(desc, PERIOD, wait_for_feedback=LOCKSTEP_PERIODS * PERIOD))
    with be:
        be.enable()
        q = be.read().q
        traj = JointTrajectory.hold(q, PERIOD, 0.05, suction={"left": True, "right": False})
        res = _loop(be, desc, realtime=False).execute(traj)
        assert res.ok
        out = int(be.emulator.io.get(0x6200, 1))
        assert out == 1 << desc.suction.cups["left"].output_bit
        st = be.read()
        assert st.suction_command == {"left": True, "right": False}
        assert st.vacuum_ok == {"left": True, "right": False}


def test_trace_records_both_directions_in_candump_and_asc(desc, tmp_path):
    for suffix in (".log", ".asc"):
        path = tmp_path / f"run{suffix}"
        be = virtual_backend(desc, DriverConfig.for_robot(desc, PERIOD, wait_for_feedback=LOCKSTEP_PERIODS * PERIOD), trace=path)
        with be:
            be.enable()
            res = _loop(be, desc, realtime=False).execute(JointTrajectory.hold(be.read().q, PERIOD, 0.05))
            assert res.ok
        frames = read_trace(path)
        ids = {m.arbitration_id for m in frames}
        assert 0x080 in ids  # SYNC (sent)
        assert 0x201 in ids and 0x181 in ids  # RPDO1 to and TPDO1 from the torso drive
        assert 0x601 in ids and 0x581 in ids  # SDO configuration
        assert any(not m.is_rx for m in frames) and any(m.is_rx for m in frames)


def test_two_channels_carry_250_hz(desc):
    d2 = two_bus_description()
    P = 0.004
    be = virtual_backend(d2, DriverConfig.for_robot(d2, P, wait_for_feedback=LOCKSTEP_PERIODS * P), q0=d2.home - 0.05)
    assert set(be.virtual_channels) == {"can0", "can1"}
    with be:
        assert {ld.channel for ld in be.loads} == {"can0", "can1"}
        be.enable()
        traj = plan_joint_move(d2, be.read().q, d2.home, P)
        loop = ControlLoop.for_robot(be, d2, P, handle_signals=False)
        res = loop.execute(traj)
        assert res.status == COMPLETED, res.summary()
        assert np.max(np.abs(be.read().q - d2.home)) < 1e-3


def test_missing_node_is_named_at_connect(desc):
    be = virtual_backend(desc, DriverConfig.for_robot(desc, PERIOD, boot_timeout=0.3))
    be.emulator.inject.silence(desc.joint("right_4").can.node_id)
    with pytest.raises(BackendTimeoutError, match=r"right_4 \(node 12 on can0\)"):
        be.connect()
    assert be.emulator._threads == []  # a failed connect leaves nothing running


def test_enable_refuses_a_faulted_drive_until_reset(desc):
    be = virtual_backend(desc, DriverConfig.for_robot(desc, PERIOD))
    with be:
        with be.emulator._lock:
            be.emulator.drive("left_2").fault(0x4310)
        with pytest.raises(BackendError, match="left_2"):
            be.enable()
        be.reset()
        be.enable()
        assert be.lifecycle == Lifecycle.ACTIVE


def test_write_is_refused_unless_active(desc):
    be = virtual_backend(desc, DriverConfig.for_robot(desc, PERIOD))
    with be:
        with pytest.raises(BackendError, match="needs an active backend"):
            be.write(desc.home)


# ------------------------------------------------------------------ property: nothing outside the limits
@pytest.fixture(scope="module")
def rig():
    from drma_hw.description import load_description

    d = load_description()
    be = virtual_backend(d, DriverConfig.for_robot(d, PERIOD, wait_for_feedback=LOCKSTEP_PERIODS * PERIOD))
    be.connect()
    spy = _spy(be)
    yield d, be, spy
    be.close()
    spy.shutdown()


hostile_step = st.one_of(st.floats(-0.02, 0.02), st.floats(-5.0, 5.0), st.sampled_from([1e3, -1e3, 1e9, -1e9, 0.0]))


@settings(max_examples=20, deadline=None, derandomize=True, suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(st.lists(st.lists(hostile_step, min_size=15, max_size=15), min_size=2, max_size=25), st.booleans())
def test_no_setpoint_outside_the_limits_reaches_the_bus(rig, steps, cumulative):
    desc, be, spy = rig
    if be.lifecycle == Lifecycle.ERROR:
        be.reset()
    be.enable()
    q0 = be.read().q
    d = np.asarray(steps)
    q = q0 + (np.cumsum(d, axis=0) if cumulative else d)
    q = np.vstack([q0, q])
    _drain(spy)
    ControlLoop.for_robot(be, desc, PERIOD, realtime=False, handle_signals=False).execute(JointTrajectory(PERIOD, q))
    if be.lifecycle == Lifecycle.ACTIVE:
        be.disable()
    sent = _targets(_drain(spy), desc)
    for j, spec in enumerate(desc.joints):
        lo, hi = sorted((spec.can.rad_to_counts(spec.lower), spec.can.rad_to_counts(spec.upper)))
        assert all(lo <= t <= hi for t in sent[j]), spec.name
        # and no step larger than the velocity limit allows
        step = spec.velocity * PERIOD * spec.can.counts_per_rad + 1
        assert all(abs(b - a) <= step for a, b in zip(sent[j], sent[j][1:])), spec.name


def test_nan_smuggled_past_trajectory_validation_never_reaches_the_bus(rig):
    desc, be, spy = rig
    if be.lifecycle == Lifecycle.ERROR:
        be.reset()
    be.enable()
    q0 = be.read().q
    traj = JointTrajectory(PERIOD, np.repeat(q0[None, :], 40, axis=0))
    hostile = traj.q.copy()
    hostile[20:, 2] = np.nan
    hostile[25:, 7] = np.inf
    object.__setattr__(traj, "q", hostile)  # what a buggy planner could hand over without the constructor
    _drain(spy)
    res = ControlLoop.for_robot(be, desc, PERIOD, realtime=False, handle_signals=False).execute(traj)
    assert res.fault is not None and res.fault.code == "invalid_setpoint" and res.fault.source == desc.joint_names[2]
    assert res.status == "stopped" and be.lifecycle == Lifecycle.INACTIVE
    sent = _targets(_drain(spy), desc)
    for j, spec in enumerate(desc.joints):
        lo, hi = sorted((spec.can.rad_to_counts(spec.lower), spec.can.rad_to_counts(spec.upper)))
        assert sent[j] and all(lo <= t <= hi for t in sent[j])
        assert len(set(sent[j][20:])) <= 1  # held still from the refused sample on


def test_disable_leaves_a_faulted_drive_faulted(desc):
    be = virtual_backend(desc, DriverConfig.for_robot(desc, PERIOD))
    with be:
        be.enable()
        with be.emulator._lock:
            be.emulator.drive("right_6").fault(0x7121)
        be.disable()
        assert be.emulator.drive("right_6").state == State.FAULT  # not silently reset
        assert be.emulator.drive("right_5").state == State.SWITCH_ON_DISABLED


def test_velocity_feedback_from_the_second_tpdo(desc):
    cfg = DriverConfig.for_robot(desc, 0.008, velocity_feedback=True, wait_for_feedback=LOCKSTEP_PERIODS * 0.008)
    be = virtual_backend(desc, cfg, q0=desc.home - 0.1)
    speeds = []
    with be:
        assert be.loads[0].frames_per_cycle == 48
        be.enable()
        traj = plan_joint_move(desc, be.read().q, desc.home, 0.008)
        loop = ControlLoop.for_robot(be, desc, 0.008, realtime=False, handle_signals=False)
        res = loop.execute(traj, on_tick=lambda tick, st, v: speeds.append(st.dq.copy()))
        assert res.ok
    speeds = np.array(speeds)
    planned = np.abs(np.diff(traj.q, axis=0) / 0.008).max(axis=0)
    measured = np.abs(speeds).max(axis=0)
    assert np.all(measured > 0.5 * planned) and np.all(measured < 1.5 * planned + 1e-6)


def test_the_twin_plant_is_passed_in_not_looked_up_by_drma_hw(desc) -> None:
    """drma_hw does not import drma_sim: ``plant="twin"`` needs the twin itself, which the CLI
    builds for ``--plant twin``; anything that is not a plant is refused when the spec is built."""
    from drma_hw.backend_spec import BackendSpec, make_backend

    with pytest.raises(BackendError, match="pass the twin itself as the plant"):
        make_backend(BackendSpec("vcan", PERIOD, plant="twin"), desc)
    with pytest.raises(BackendError, match="not a drive emulator plant"):
        BackendSpec("vcan", PERIOD, plant=object())
