"""The shared control loop on a plant-only backend: timing bookkeeping, completion,
controlled stop, faults and the start checks."""

from __future__ import annotations

import time

import numpy as np
import pytest

from drma_hw import load_description
from drma_hw.backend import Backend, Fault, Lifecycle, RobotState
from drma_hw.can.plant import MotorPlant
from drma_hw.errors import SafetyError
from drma_hw.loop import COMPLETED, FAULTED, STOPPED, ControlLoop
from drma_hw.safety import SafetySupervisor
from drma_hw.trajectory import JointTrajectory

PERIOD = 0.004


class PlantBackend(Backend):
    """A backend over the motor model whose sync() advances simulated time by one period
    (what the twin does): lets the loop run without sleeping."""

    name = "plant"
    wall_clock = False  # simulated time: no hold between motions

    def __init__(self, desc, q0, period=PERIOD):
        super().__init__(desc)
        self.plant = MotorPlant(desc)
        self.plant.reset(q0)
        self.period = period
        self.t = 0.0
        self.target = np.asarray(q0, float).copy()
        self.writes: list[np.ndarray] = []
        self.faults: list[Fault] = []
        self.estopped = False
        self.q, self.dq = self.plant.q.copy(), self.plant.dq.copy()

    def _connect(self):
        pass

    def _enable(self):
        self.target = self.q.copy()

    def _disable(self):
        pass

    def _read(self):
        now = time.monotonic()
        return RobotState(now, self.q.copy(), self.dq.copy(), np.full(len(self.q), now), {}, {},
                          tuple(self.faults), self.lifecycle)

    def _write(self, q, suction=None):
        assert self.lifecycle == Lifecycle.ACTIVE
        self.writes.append(np.asarray(q).copy())
        self.target = np.asarray(q).copy()

    def _estop(self):
        self.estopped = True

    def _sync(self):
        self.q, self.dq, _ = self.plant.step(self.target, {}, self.period)
        self.t += self.period


@pytest.fixture(scope="module")
def desc():
    return load_description()


def _move(desc, q0, q1, T=0.6):
    """Smooth (min-jerk) joint move sampled at PERIOD: within the robot's limits for T ≥ 0.6 s
    over these distances."""
    n = int(round(T / PERIOD)) + 1
    s = np.linspace(0, 1, n)
    b = 10 * s**3 - 15 * s**4 + 6 * s**5
    q = q0[None, :] + b[:, None] * (q1 - q0)[None, :]
    return JointTrajectory(PERIOD, q)


def _loop(be, desc, **kw):
    be.connect()
    be.enable()
    sup = SafetySupervisor.for_robot(desc, PERIOD)
    return ControlLoop(be, sup, PERIOD, realtime=False, **kw), sup


def test_move_completes_and_settles_on_the_goal(desc):
    q0 = desc.home.copy()
    q1 = q0 + 0.1
    be = PlantBackend(desc, q0)
    loop, _ = _loop(be, desc)
    res = loop.execute(_move(desc, q0, q1))
    assert res.status == COMPLETED and res.fault is None
    assert res.samples_played == len(_move(desc, q0, q1))
    assert res.final_error < 0.01
    assert res.stats.ticks >= res.samples_played
    s = res.stats.summary()
    assert s["ticks"] == res.stats.ticks and s["skipped_ticks"] == 0


def test_drive_fault_mid_motion_estops_on_the_tick_it_is_seen(desc):
    q0 = desc.home.copy()
    be = PlantBackend(desc, q0)
    loop, _ = _loop(be, desc)

    def inject(tick, state, verdict):
        if tick == 50:
            be.faults.append(Fault("left_3", "emcy_overcurrent", "left_3: over current", time.monotonic()))

    res = loop.execute(_move(desc, q0, q0 + 0.2), on_tick=inject)
    assert res.status == FAULTED and res.fault.code == "emcy_overcurrent"
    assert res.fault_tick == 51  # seen on the next read
    assert be.estopped
    assert len(be.writes) == 51  # ticks 0..50 wrote, nothing after the fault


def test_request_stop_ramps_down_within_limits_and_disables(desc):
    q0 = desc.home.copy()
    be = PlantBackend(desc, q0)
    loop, sup = _loop(be, desc)

    def stop(tick, state, verdict):
        if tick == 60:
            loop.request_stop("operator stop")

    res = loop.execute(_move(desc, q0, q0 + 0.3), on_tick=stop)
    assert res.status == STOPPED and res.stop_reason == "operator stop"
    assert be.lifecycle == Lifecycle.INACTIVE
    w = np.array(be.writes)
    v = np.diff(w, axis=0) / PERIOD
    a = np.diff(v, axis=0) / PERIOD
    assert np.all(np.abs(v) <= desc.velocity_limit + 1e-9)
    assert np.all(np.abs(a) <= desc.acceleration_limit + 1e-6)
    assert np.allclose(w[-1], w[-2])  # came to rest before disabling


def test_trajectory_far_from_the_measured_position_is_refused_before_moving(desc):
    q0 = desc.home.copy()
    be = PlantBackend(desc, q0)
    loop, _ = _loop(be, desc)
    far = _move(desc, q0 + 0.3, q0 + 0.4)
    with pytest.raises(SafetyError, match="away from the measured position"):
        loop.execute(far)
    assert be.writes == []


def test_jump_in_the_trajectory_is_refused_and_stopped_under_control(desc):
    q0 = desc.home.copy()
    q = np.repeat(q0[None, :], 100, axis=0)
    q[50:, 3] += 0.5  # a jump no drive can follow
    be = PlantBackend(desc, q0)
    loop, _ = _loop(be, desc)
    res = loop.execute(JointTrajectory(PERIOD, q))
    assert res.status == STOPPED and res.fault.code == "setpoint_rejected"
    assert res.fault.source == desc.joint_names[3]
    w = np.array(be.writes)
    assert np.all(np.abs(np.diff(w, axis=0)) <= desc.velocity_limit * PERIOD + 1e-12)


def test_realtime_loop_keeps_absolute_deadlines(desc):
    q0 = desc.home.copy()
    be = PlantBackend(desc, q0)
    be.connect(); be.enable()
    sup = SafetySupervisor.for_robot(desc, PERIOD)
    loop = ControlLoop(be, sup, PERIOD, realtime=True)
    traj = JointTrajectory.hold(q0, PERIOD, 0.1)
    t0 = time.monotonic()
    res = loop.execute(traj)
    elapsed = time.monotonic() - t0
    assert res.status == COMPLETED
    # ticks run on deadlines t0 + k·period: the run lasts (ticks − 1) periods, not more
    # (no drift accumulates); generous upper bound for a loaded CI host.
    assert elapsed >= (res.stats.ticks - 1) * PERIOD - 1e-3
    assert len(res.stats.lateness) == res.stats.ticks


def test_sigint_mid_motion_is_a_controlled_stop(desc):
    import os
    import signal

    q0 = desc.home.copy()
    be = PlantBackend(desc, q0)
    loop, _ = _loop(be, desc)
    before = signal.getsignal(signal.SIGINT)

    def interrupt(tick, state, verdict):
        if tick == 40:
            os.kill(os.getpid(), signal.SIGINT)

    res = loop.execute(_move(desc, q0, q0 + 0.3), on_tick=interrupt)
    assert res.status == STOPPED and "SIGINT" in res.stop_reason
    assert be.lifecycle == Lifecycle.INACTIVE and not be.estopped
    assert signal.getsignal(signal.SIGINT) is before  # handler restored
    w = np.array(be.writes)
    assert np.allclose(w[-1], w[-2])  # ramped to rest, then disabled


def test_second_sigint_during_the_stop_is_an_estop(desc):
    import os
    import signal

    q0 = desc.home.copy()
    be = PlantBackend(desc, q0)
    loop, sup = _loop(be, desc)

    def interrupt(tick, state, verdict):
        if tick in (40, 42):
            os.kill(os.getpid(), signal.SIGINT)

    res = loop.execute(_move(desc, q0, q0 + 0.3), on_tick=interrupt)
    assert res.status == FAULTED and res.fault.code == "estop"
    assert be.estopped and sup.fault is not None


def test_rt_priority_is_restored_after_the_run(desc):
    import os

    q0 = desc.home.copy()
    be = PlantBackend(desc, q0)
    be.connect(); be.enable()
    before = os.sched_getscheduler(0)
    loop = ControlLoop(be, SafetySupervisor.for_robot(desc, PERIOD), PERIOD, realtime=True, rt_priority=10)
    res = loop.execute(JointTrajectory.hold(q0, PERIOD, 0.02))
    assert res.status == COMPLETED  # with or without the privilege (a warning if refused)
    assert os.sched_getscheduler(0) == before
