"""The fault matrix of docs/can.md: every fault the injector has, a raising tick, a refused
setpoint and SYNC loss, injected in each phase of a motion (start, cruise, end = holding the
last sample while settling, idle = the hold between motions) on emulated drives, the loop on
the wall clock. Each case asserts the reaction, the fault named and the ticks from the
injection to the first stop setpoint.

``DRMA_FAULT_MATRIX=FILE pytest tests/test_fault_matrix.py`` also writes the table as
markdown (the one in docs/can.md was produced this way).

Tick arithmetic: a fault switched on in tick k's callback (after tick k's SYNC) first
affects the SYNC of tick k+1, whose answers the loop reads in tick k+2. So a drive fault or a
corrupted frame is seen and stopped in k+2 (2 ticks); lost feedback is stale after two
missed answers, read in k+3 (3 ticks); an exception in tick k stops from k+1 (1 tick); a
refused setpoint stops in the tick it is refused (0). From detection to the first stop
setpoint: 0 ticks for an e-stop or a refusal, 1 for an exception.
"""

from __future__ import annotations

import os
import time
from pathlib import Path

import numpy as np
import pytest

from drma_hw.can.backend import virtual_backend
from drma_hw.can.config import LOCKSTEP_PERIODS, DriverConfig
from drma_hw.loop import FAULTED, STOPPED, ControlLoop, Reaction
from drma_hw.motion import plan_joint_move
from drma_hw.safety import SafetySupervisor
from drma_hw.trajectory import JointTrajectory

PERIOD = 0.005
PHASES = ("start", "cruise", "end", "idle")
JOINT = "left_3"

# kind → (how to switch it on (injector, node, channel), expected code(s), reaction, max ticks injection → stop)
BUS_FAULTS = {
    "drop": (lambda inj, n, ch: inj.drop(n), ("stale_feedback",), Reaction.ESTOP, 3),
    # longer than two lockstep waits (10 periods each): shorter delays leave the feedback one
    # cycle behind (tolerated, counted) or only make the ticks late
    "delay": (lambda inj, n, ch: inj.delay(n, 0.2), ("stale_feedback",), Reaction.ESTOP, 3),
    "corrupt (length)": (lambda inj, n, ch: inj.corrupt(n, mode="length"), ("malformed_pdo",), Reaction.ESTOP, 2),
    "corrupt (position)": (lambda inj, n, ch: inj.corrupt(n, mode="position"), ("following_error", "position_limit"), Reaction.ESTOP, 2),
    "silence": (lambda inj, n, ch: inj.silence(n), ("stale_feedback",), Reaction.ESTOP, 3),
    "drive fault": (lambda inj, n, ch: inj.drive_fault(n), ("emcy_overcurrent", "drive_fault"), Reaction.ESTOP, 2),
    "bus-off": (lambda inj, n, ch: inj.bus_off(ch), ("bus_off",), Reaction.ESTOP, 2),
    # the drives hear no SYNC, so they do not answer: stale after two missed answers; their own
    # SYNC-loss fault (0.5 s) would come later (accepted should the loop stall that long)
    "SYNC loss": (lambda inj, n, ch: inj.lose_sync(ch), ("stale_feedback", "emcy_sync_lost"), Reaction.ESTOP, 3),
}
OTHER = {
    "raising tick": (("tick_raised",), Reaction.CONTROLLED_STOP, 1),
    "refused setpoint": (("setpoint_rejected",), Reaction.CONTROLLED_STOP, 0),
}
CASES = [(k, p) for k in (*BUS_FAULTS, *OTHER) for p in PHASES if not (k == "refused setpoint" and p == "idle")]

_rows: list[dict] = []


@pytest.fixture(scope="module", autouse=True)
def _write_matrix():
    yield
    out = os.environ.get("DRMA_FAULT_MATRIX")
    if out and _rows:
        lines = ["| fault | phase | reaction | status | ticks injection → stop | named |", "|---|---|---|---|---|---|"]
        for r in sorted(_rows, key=lambda r: (list(BUS_FAULTS) + list(OTHER)).index(r["kind"]) * 10 + PHASES.index(r["phase"])):
            lines.append(f"| {r['kind']} | {r['phase']} | {r['reaction']} | {r['status']} | {r['ticks']} | `{r['code']}` from {r['source']} |")
        Path(out).write_text("\n".join(lines) + "\n", encoding="utf-8")


def _inject_tick(phase: str, n: int) -> int:
    return {"start": 2, "cruise": n // 2, "end": n + 1}[phase]


@pytest.mark.parametrize("kind, phase", CASES)
def test_fault_matrix(desc, kind, phase):
    be = virtual_backend(desc, DriverConfig.for_robot(desc, PERIOD, wait_for_feedback=LOCKSTEP_PERIODS * PERIOD), q0=desc.home - 0.05)
    try:
        be.connect()
        be.enable()
        sup = SafetySupervisor.for_robot(desc, PERIOD)
        # end: the loop holds the last sample while settling (tolerance tight, so it keeps holding)
        loop = ControlLoop(be, sup, PERIOD, realtime=True, handle_signals=False, settle_tolerance=1e-9 if phase == "end" else 0.01, settle_timeout=0.3)
        traj = plan_joint_move(desc, be.read().q, desc.home, PERIOD)
        n = len(traj)
        node = desc.joint(JOINT).can.node_id
        channel = next(iter(be.emulator.buses))
        raised = None
        if phase == "idle":
            res, k = _idle_case(be, loop, sup, traj, kind, node, channel)
        else:
            k = _inject_tick(phase, n)
            on_tick = None
            if kind in BUS_FAULTS:
                switch = BUS_FAULTS[kind][0]

                def on_tick(tick, state, verdict):
                    if tick == k:
                        switch(be.emulator.inject, node, channel)
            elif kind == "raising tick":

                def on_tick(tick, state, verdict):
                    if tick == k:
                        raise RuntimeError("callback failed")
            else:  # refused setpoint: a 0.5 rad jump in the trajectory at sample k
                q = traj.q.copy()
                if k >= n:  # end: append the jump after the settle hold's first samples
                    q = np.vstack([q, np.repeat(q[-1:], k - n + 1, axis=0)])
                q[k:, desc.index(JOINT)] += 0.5
                traj = JointTrajectory(PERIOD, q)
            try:
                res = loop.execute(traj, on_tick=on_tick)
            except RuntimeError as exc:
                raised = exc
                res = loop.last_result
        codes, reaction, bound = BUS_FAULTS[kind][1:] if kind in BUS_FAULTS else OTHER[kind]
        assert res.fault is not None and res.fault.code in codes, (kind, phase, res.summary())
        assert res.reaction == reaction, (kind, phase, res.summary())
        assert res.status == (FAULTED if reaction == Reaction.ESTOP else STOPPED)
        assert be.lifecycle.value == ("error" if reaction == Reaction.ESTOP else "inactive")
        if kind == "raising tick" and phase != "idle":
            assert raised is not None  # re-raised after the stop
        ticks = res.stop_tick - k
        assert 0 <= ticks <= bound, (kind, phase, ticks, res.summary())
        _rows.append(
            {
                "kind": kind,
                "phase": phase,
                "reaction": str(res.reaction),
                "status": str(res.status),
                "ticks": ticks,
                "code": res.fault.code,
                "source": res.fault.source,
            }
        )
    finally:
        be.close()


def _idle_case(be, loop, sup, traj, kind, node, channel):
    """Complete a motion, let the hold run, switch the fault on during it; the hold's result."""
    res = loop.execute(traj)
    assert res.ok, res.summary()
    deadline = time.monotonic() + 2.0
    while (loop.hold_run is None or loop.hold_run.tick < 10) and time.monotonic() < deadline:
        time.sleep(0.005)
    hold = loop.hold_run
    if kind in BUS_FAULTS:
        with be.lock:  # between two hold ticks: the injection lands after a SYNC, as in a callback
            k = hold.tick - 1
            BUS_FAULTS[kind][0](be.emulator.inject, node, channel)
    else:  # raising tick: the hold's setpoint source fails once
        real = sup.filter

        def failing(q):
            sup.filter = real
            raise RuntimeError("setpoint source failed")

        with be.lock:
            k = hold.tick
            sup.filter = failing
    while loop.idle_result is None and time.monotonic() < deadline + 2.0:
        time.sleep(0.005)
    assert loop.idle_result is not None, "the hold did not react"
    return loop.idle_result, k
