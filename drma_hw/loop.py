"""The shared control loop: one fixed-period loop for every backend.

Each tick: ``backend.read()`` → supervisor feedback check → next trajectory sample →
supervisor setpoint filter → ``backend.write()`` → ``backend.sync()``. The loop is the same
for the MuJoCo twin, emulated drives on a virtual bus and the real robot.

Timing: deadlines are absolute on ``time.monotonic()`` (``t0 + k·period``), so sleeping
late on one tick never shifts the next (no drift). A tick that starts more than one whole
period late skips the deadlines it missed (counted as skipped) instead of bursting to catch
up; the trajectory is *not* skipped ahead with them — a skipped sample would double the
step, which the supervisor would clamp anyway — so the motion stretches a little instead.
The garbage collector is kept out of the hot path: collected before the run, disabled
during it, and given a young-generation pass only in ticks with slack to spare.

``realtime=False`` runs ticks back to back without sleeping, for backends whose ``sync()``
advances simulated time (the twin) and for tests.

Faults: a fault in the feedback (drive fault, EMCY, heartbeat, stale or implausible
feedback, bus-off) → ``backend.estop()`` at once, no further setpoint. A setpoint the
supervisor refuses, an ``request_stop()`` or SIGINT/SIGTERM → controlled stop: ramp to
zero velocity at the acceleration limits, then ``backend.disable()`` (quick stop and power
down in the driver). A second signal during the ramp → e-stop.
"""

from __future__ import annotations

import gc
import logging
import math
import os
import signal
import sys
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass, field

import numpy as np

from .backend import Backend, Fault, Lifecycle, RobotState
from .errors import BackendError, SafetyError
from .safety import SafetySupervisor, Verdict
from .trajectory import JointTrajectory

log = logging.getLogger(__name__)

# Statuses of an execution.
COMPLETED = "completed"  # trajectory played and the joints settled on its end
STOPPED = "stopped"  # controlled stop (signal, request_stop, refused setpoint), drives disabled
FAULTED = "faulted"  # feedback fault → e-stop (latched, needs reset)


@dataclass
class LoopStats:
    """Timing of one execution (seconds unless stated)."""

    period: float
    realtime: bool
    ticks: int = 0
    late_ticks: int = 0  # started later than late_threshold after their deadline
    skipped: int = 0  # deadlines missed entirely (more than a period late)
    late_threshold: float = 0.0
    lateness: list[float] = field(default_factory=list, repr=False)  # per tick
    cpu: list[float] = field(default_factory=list, repr=False)  # thread CPU time per tick
    work: list[float] = field(default_factory=list, repr=False)  # wall time of read→sync per tick
    wall_time: float = 0.0

    def summary(self) -> dict[str, float | int | bool]:
        """Numbers for the CLI and the run log (lateness and CPU in milliseconds)."""
        lat = np.asarray(self.lateness) if self.lateness else np.zeros(1)
        cpu = np.asarray(self.cpu) if self.cpu else np.zeros(1)
        work = np.asarray(self.work) if self.work else np.zeros(1)
        return {
            "period_ms": self.period * 1e3,
            "realtime": self.realtime,
            "ticks": self.ticks,
            "late_ticks": self.late_ticks,
            "skipped_ticks": self.skipped,
            "lateness_p50_ms": float(np.percentile(lat, 50)) * 1e3,
            "lateness_p99_ms": float(np.percentile(lat, 99)) * 1e3,
            "lateness_max_ms": float(lat.max()) * 1e3,
            "cpu_per_tick_p50_ms": float(np.percentile(cpu, 50)) * 1e3,
            "cpu_per_tick_max_ms": float(cpu.max()) * 1e3,
            "work_per_tick_p99_ms": float(np.percentile(work, 99)) * 1e3,
            "wall_time_s": self.wall_time,
        }


@dataclass
class ExecutionResult:
    """How an execution ended."""

    status: str  # COMPLETED | STOPPED | FAULTED
    fault: Fault | None  # the fault that ended it (None when completed or stopped by request)
    stats: LoopStats
    samples_played: int  # trajectory samples sent (the controlled stop ramp not included)
    fault_tick: int | None = None  # tick at which the fault was detected
    final_state: RobotState | None = None
    final_error: float = math.nan  # max |measured − final sample| (rad) at the end
    clamped_ticks: int = 0
    clamp_notes: tuple[str, ...] = ()
    stop_reason: str = ""

    @property
    def ok(self) -> bool:
        return self.status == COMPLETED

    def summary(self) -> dict:
        d = {
            "status": self.status, "samples_played": self.samples_played, "fault_tick": self.fault_tick,
            "final_error_rad": self.final_error, "clamped_ticks": self.clamped_ticks,
            "clamp_notes": list(self.clamp_notes), "stop_reason": self.stop_reason,
            "fault": None if self.fault is None else {"source": self.fault.source, "code": self.fault.code, "message": self.fault.message},
        }
        d["loop"] = self.stats.summary()
        return d


TickCallback = Callable[[int, RobotState, Verdict], None]


class ControlLoop:
    """Plays trajectories on a backend through a safety supervisor at a fixed period.

    ``backend`` must be ACTIVE (enabled) when :meth:`execute` is called; the supervisor is
    seeded from the measured positions at the start of every execution.
    """

    def __init__(
        self,
        backend: Backend,
        supervisor: SafetySupervisor,
        period: float,
        *,
        realtime: bool = True,
        settle_tolerance: float = 0.01,
        settle_timeout: float = 1.0,
        start_tolerance: float = 0.02,
        late_fraction: float = 0.1,
        handle_signals: bool = True,
        rt_priority: int | None = None,
    ) -> None:
        if not (period > 0 and math.isfinite(period)):
            raise ValueError(f"loop period must be a positive number of seconds, got {period}")
        if abs(supervisor.period - period) > 1e-12:
            raise ValueError(f"supervisor period {supervisor.period} s differs from the loop period {period} s")
        self.backend = backend
        self.supervisor = supervisor
        self.period = float(period)
        self.realtime = realtime
        self.settle_tolerance = settle_tolerance  # rad, end of motion: measured vs last sample
        self.settle_timeout = settle_timeout  # s of holding the last sample before giving up settling
        self.start_tolerance = start_tolerance  # rad, first sample vs measured position
        self.late_fraction = late_fraction  # a tick this fraction of a period late counts as late
        self.handle_signals = handle_signals
        # SCHED_FIFO priority (1..99) of the loop's thread while it runs on the wall clock: on
        # a loaded host the kernel otherwise lets the woken loop wait for another task's
        # time slice (measured: ~3 ms late ticks every 100-150 ms). Needs CAP_SYS_NICE.
        self.rt_priority = rt_priority
        self._stop = threading.Event()
        self._stop_reason = ""
        self._signals = 0

    # ------------------------------------------------------------------ control
    def request_stop(self, reason: str = "stop requested") -> None:
        """Ask the running execution for a controlled stop (thread-safe)."""
        self._stop_reason = reason
        self._stop.set()

    def _on_signal(self, signum: int, frame: object) -> None:
        self._signals += 1
        self.request_stop(f"{signal.Signals(signum).name} received")

    # ------------------------------------------------------------------ run
    def execute(self, trajectory: JointTrajectory, *, on_tick: TickCallback | None = None) -> ExecutionResult:
        """Play ``trajectory`` one sample per tick, then hold its last sample until the joints
        settle (or ``settle_timeout``). Returns how it ended; never raises for a fault that
        happened during the motion (it is in the result, named)."""
        if abs(trajectory.dt - self.period) > 1e-9:
            raise ValueError(f"trajectory dt {trajectory.dt} s differs from the loop period {self.period} s; resample it")
        if self.backend.lifecycle != Lifecycle.ACTIVE:
            raise BackendError(f"backend {self.backend.name} is {self.backend.lifecycle.value}, enable it before executing a motion")
        nq = self.backend.description.n_joints
        if trajectory.q.shape[1] != nq:
            raise ValueError(f"trajectory has {trajectory.q.shape[1]} joints, the robot {nq}")
        sup = self.supervisor
        if sup.fault is not None:
            raise SafetyError(f"latched fault {sup.fault.code} ({sup.fault.message}): reset before moving")
        gc_was_enabled = gc.isenabled()
        gc.collect()  # before the first read: the collection must not age the feedback
        try:
            return self._checked_run(trajectory, on_tick)
        finally:
            if gc_was_enabled:
                gc.enable()

    def _checked_run(self, trajectory: JointTrajectory, on_tick: TickCallback | None) -> ExecutionResult:
        sup = self.supervisor
        gc.disable()
        state = self.backend.read()
        pre = sup.check_feedback(state)
        if pre is not None:
            self.backend.estop()
            raise SafetyError(f"{pre.source}: {pre.message} ({pre.code}); motion not started")
        gap = np.abs(trajectory.q[0] - state.q)
        if np.any(gap > self.start_tolerance):
            j = int(np.argmax(gap))
            name = self.backend.description.joint_names[j]
            raise SafetyError(f"trajectory starts {gap[j]:.4f} rad away from the measured position of {name} "
                              f"(tolerance {self.start_tolerance} rad): plan from the current position")
        sup.seed(state.q)
        self._stop.clear()
        self._signals = 0
        self._stop_reason = ""

        old_handlers = self._install_signals()
        old_switch = sys.getswitchinterval()
        old_sched = self._raise_priority() if self.realtime and self.rt_priority else None
        if self.realtime:
            # The bus threads (Notifier, emulator) hold the GIL for up to the switch interval
            # (5 ms by default) when the loop wakes up; a shorter slice bounds that wait.
            sys.setswitchinterval(min(old_switch, self.period / 20))
        try:
            return self._run(trajectory, on_tick)
        finally:
            sys.setswitchinterval(old_switch)
            if old_sched is not None:
                os.sched_setscheduler(0, old_sched[0], os.sched_param(old_sched[1]))
            self._restore_signals(old_handlers)

    def _raise_priority(self) -> tuple[int, int] | None:
        """SCHED_FIFO for this thread; the old (policy, priority), None if not permitted."""
        try:
            old = (os.sched_getscheduler(0), os.sched_getparam(0).sched_priority)
            os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(int(self.rt_priority)))
            return old
        except (OSError, AttributeError, ValueError) as exc:
            log.warning("cannot run the loop with SCHED_FIFO priority %s (%s): continuing without", self.rt_priority, exc)
            return None

    def _run(self, traj: JointTrajectory, on_tick: TickCallback | None) -> ExecutionResult:
        be, sup, period = self.backend, self.supervisor, self.period
        stats = LoopStats(period, self.realtime, late_threshold=self.late_fraction * period)
        n = len(traj)
        settle_ticks = max(1, int(math.ceil(self.settle_timeout / period)))
        q_end = traj.q[-1]
        i = 0  # next trajectory sample
        held = 0  # ticks spent holding the end sample
        status, fault, fault_tick, stop_reason = COMPLETED, None, None, ""
        state: RobotState | None = None
        clock, cpu_clock, sleep = time.monotonic, time.thread_time, time.sleep
        t_start = clock()
        deadline = t_start
        tick = 0
        while True:
            if self.realtime:
                now = clock()
                if now < deadline:
                    sleep(deadline - now)
                    now = clock()
                late = now - deadline
                if late > period:
                    missed = int(late // period)
                    stats.skipped += missed
                    deadline += missed * period
                    late = now - deadline
            else:
                now = clock()
                late = 0.0
            c0 = cpu_clock()
            stats.lateness.append(late)
            if late > stats.late_threshold:
                stats.late_ticks += 1

            state = be.read()
            f = sup.check_feedback(state, now)
            if f is not None:
                # Feedback fault: quick stop right here, no further setpoint.
                status, fault, fault_tick = FAULTED, f, tick
                self._safe_estop(f)
                stats.cpu.append(cpu_clock() - c0)
                stats.work.append(clock() - now)
                tick += 1
                break
            if self._stop.is_set() and not sup.stopping:
                if self._signals > 1:
                    f = sup.estop(f"{self._stop_reason} twice: e-stop")
                    status, fault, fault_tick = FAULTED, f, tick
                    self._safe_estop(f)
                    tick += 1
                    break
                stop_reason = self._stop_reason
                log.warning("controlled stop: %s", stop_reason)
                sup.request_stop()
            if self._signals > 1 and sup.stopping:
                f = sup.estop("second stop signal during the controlled stop: e-stop")
                status, fault, fault_tick = FAULTED, f, tick
                self._safe_estop(f)
                tick += 1
                break

            if sup.stopping:
                verdict = sup.filter(None)
                suction = None
            elif i < n:
                verdict = sup.filter(traj.q[i])
                suction = traj.suction_at(i)
                if verdict.fault is None:
                    i += 1
                else:
                    fault, fault_tick, stop_reason = verdict.fault, tick, verdict.fault.message
                    log.error("setpoint refused, controlled stop: %s", verdict.fault.message)
            else:
                verdict = sup.filter(q_end)
                suction = None
                held += 1
            try:
                if verdict.q is not None:
                    be.write(verdict.q, suction)
                be.sync()
            except BackendError as exc:
                f = sup.latch(Fault("bus", "write_failed", str(exc), clock()))
                status, fault, fault_tick = FAULTED, f, tick
                self._safe_estop(f)
                tick += 1
                break
            if on_tick is not None:
                on_tick(tick, state, verdict)
            stats.cpu.append(cpu_clock() - c0)
            stats.work.append(clock() - now)
            tick += 1
            deadline += period

            if sup.stopping and verdict.at_rest:
                status = STOPPED
                try:
                    be.disable()
                except BackendError as exc:
                    log.error("disable after the controlled stop failed: %s", exc)
                    be.estop()
                break
            if i >= n and not sup.stopping:
                err = float(np.max(np.abs(state.q - q_end)))
                if err <= self.settle_tolerance and held > 0:
                    break
                if held >= settle_ticks:
                    log.warning("joints did not settle within %.2f s: max error %.4f rad", self.settle_timeout, err)
                    break
            if self.realtime and clock() - deadline < -0.5 * period:
                # Slack to spare: let the young generation go (a few tens of µs at most).
                gc.collect(0)

        stats.ticks = tick
        stats.wall_time = clock() - t_start
        final = state
        try:
            final = be.read()
        except BackendError:
            pass
        if fault is not None and status == COMPLETED:
            status = STOPPED
        final_err = float(np.max(np.abs(final.q - q_end))) if final is not None else math.nan
        rep = sup.report
        result = ExecutionResult(status, fault, stats, i, fault_tick, final, final_err,
                                 rep.clamped_ticks, tuple(rep.notes), stop_reason)
        log.info("execution %s after %d ticks: %s", status, tick, stats.summary())
        return result

    def _safe_estop(self, fault: Fault) -> None:
        log.error("e-stop on %s from %s", fault.code, fault.source)
        try:
            self.backend.estop()
        except Exception:  # the e-stop path must not raise out of the loop
            log.exception("backend e-stop failed")

    # ------------------------------------------------------------------ signals
    def _install_signals(self) -> dict:
        if not self.handle_signals or threading.current_thread() is not threading.main_thread():
            return {}
        old = {}
        for sig in (signal.SIGINT, signal.SIGTERM):
            old[sig] = signal.signal(sig, self._on_signal)
        return old

    @staticmethod
    def _restore_signals(old: dict) -> None:
        for sig, handler in old.items():
            signal.signal(sig, handler)
