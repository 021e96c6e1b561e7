"""Benchmark of the shared control loop on the vcan backend (15 emulated drives + I/O node).

Side by side, in one run, interleaved: the ControlLoop (absolute deadlines) and a plain
loop doing the same work per tick followed by ``time.sleep(period)``. Lateness of tick k
is its start minus ``t0 + k·period`` (the schedule both loops are meant to keep).

Configurations:
  one-bus  the calibration file as is (15 drives on can0): at the period the bus budget
           allows (5 ms); 250 Hz is refused there (92 % worst-case load).
  two-bus  the right arm moved to can1: 250 Hz (4 ms), the target.
  one-bus 250 Hz (no budget)  software only: the budget lifted (the virtual bus has no bitrate).
  ... FIFO   the control loop's thread at SCHED_FIFO priority 20 (ControlLoop(rt_priority=20)).

Run:  .venv/bin/python benchmarks/bench_loop.py [--seconds 4] [--repeats 3] [--json out.json]
Medians over the repeats are printed; figures go to docs/can.md by hand.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import statistics
import sys
import time
from pathlib import Path

import numpy as np

from drma_hw.can.backend import virtual_backend
from drma_hw.can.config import DriverConfig
from drma_hw.description import load_description, with_channel
from drma_hw.loop import ControlLoop
from drma_hw.safety import SafetySupervisor
from drma_hw.trajectory import JointTrajectory


def sine_trajectory(desc, q0: np.ndarray, period: float, seconds: float) -> JointTrajectory:
    """Every joint swinging ±0.05 rad at 0.5 Hz: setpoints change every tick."""
    t = np.arange(int(seconds / period) + 1) * period
    ramp = np.minimum(1.0, t / 1.0) ** 3  # start at rest
    q = q0[None, :] + 0.05 * ramp[:, None] * np.sin(2 * np.pi * 0.5 * t)[:, None]
    return JointTrajectory(period, q)


def frames_now(be) -> int:
    return be.master.frames_sent + be.emulator.frames_out


def run_control_loop(be, desc, period, traj, rt_priority=None) -> dict:
    # no hold afterwards: the plain loop that runs next must be the only one on the bus
    loop = ControlLoop.for_robot(be, desc, period, handle_signals=False, settle_timeout=0.0, rt_priority=rt_priority, hold_when_idle=False)
    f0, t0, p0 = frames_now(be), time.monotonic(), time.process_time()
    res = loop.execute(traj)
    wall = time.monotonic() - t0
    proc = time.process_time() - p0
    s = res.stats.summary()
    lat = np.asarray(res.stats.lateness)
    return {
        "status": res.status,
        "ticks": s["ticks"],
        "late": s["late_ticks"],
        "skipped": s["skipped_ticks"],
        "p50_ms": s["lateness_p50_ms"],
        "p99_ms": s["lateness_p99_ms"],
        "max_ms": s["lateness_max_ms"],
        "cpu_p50_ms": s["cpu_per_tick_p50_ms"],
        "cpu_p99_ms": float(np.percentile(res.stats.cpu, 99)) * 1e3,
        "achieved_period_ms": wall / max(1, s["ticks"]) * 1e3,
        "frames_per_s": (frames_now(be) - f0) / wall,
        "late_fraction": float(np.mean(lat > 0.1 * period)),
        "process_cpu_per_tick_ms": proc / max(1, s["ticks"]) * 1e3,
    }


def run_plain_sleep_loop(be, desc, period, traj, rt_priority=None) -> dict:
    """Same work per tick, then time.sleep(period): what the deadline loop is compared with."""
    import gc

    sup = SafetySupervisor.for_robot(desc, period)
    gc.collect()
    sup.seed(be.read().q)
    lat, cpu = [], []
    f0 = frames_now(be)
    t0, p0 = time.monotonic(), time.process_time()
    status = "completed"
    for k in range(len(traj)):
        start = time.monotonic()
        c0 = time.thread_time()
        lat.append(start - (t0 + k * period))
        st = be.read()
        if sup.check_feedback(st, start) is not None:
            status = f"faulted ({sup.fault.code})"
            be.estop()
            break
        v = sup.filter(traj.q[k])
        be.write(v.q)
        be.sync()
        cpu.append(time.thread_time() - c0)
        time.sleep(period)
    wall = time.monotonic() - t0
    proc = time.process_time() - p0
    lat_a, cpu_a = np.asarray(lat), np.asarray(cpu)
    n = len(lat)
    return {
        "status": status,
        "ticks": n,
        "late": int(np.sum(lat_a > 0.1 * period)),
        "skipped": int(lat_a[-1] // period),
        "p50_ms": float(np.percentile(lat_a, 50)) * 1e3,
        "p99_ms": float(np.percentile(lat_a, 99)) * 1e3,
        "max_ms": float(lat_a.max()) * 1e3,
        "cpu_p50_ms": float(np.percentile(cpu_a, 50)) * 1e3,
        "cpu_p99_ms": float(np.percentile(cpu_a, 99)) * 1e3,
        "achieved_period_ms": wall / n * 1e3,
        "frames_per_s": (frames_now(be) - f0) / wall,
        "late_fraction": float(np.mean(lat_a > 0.1 * period)),
        "process_cpu_per_tick_ms": proc / n * 1e3,
    }


def bench(name: str, desc, period: float, seconds: float, repeats: int, wait: bool, max_load: float = 0.75, rt_priority: int | None = None) -> dict:
    cfg = DriverConfig.for_robot(desc, period, wait_for_feedback=period if wait else None)
    out: dict[str, list[dict]] = {"control_loop": [], "sleep_loop": []}
    be = virtual_backend(desc, cfg, max_load=max_load)
    with be:
        be.enable()
        for _ in range(repeats):
            for kind, fn in (("control_loop", run_control_loop), ("sleep_loop", run_plain_sleep_loop)):
                if be.lifecycle.value != "active":
                    be.reset()
                    be.enable()
                traj = sine_trajectory(desc, be.read().q, period, seconds)
                out[kind].append(fn(be, desc, period, traj, rt_priority if kind == "control_loop" else None))
    med = {}
    for kind, runs in out.items():
        med[kind] = {k: (statistics.median(r[k] for r in runs) if isinstance(runs[0][k], (int, float)) else runs[-1][k]) for k in runs[0]}
    return {"config": name, "period_ms": period * 1e3, "wait_for_feedback": wait, "repeats": repeats, "seconds": seconds, "median": med, "runs": out}


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--seconds", type=float, default=4.0)
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--json", type=Path, default=None)
    args = ap.parse_args(argv)
    one = load_description()
    two = with_channel(one, one.arms["right"].joints, "can1")
    results = [
        bench("one-bus 200 Hz", one, 0.005, args.seconds, args.repeats, wait=False),
        bench("two-bus 250 Hz", two, 0.004, args.seconds, args.repeats, wait=False),
        bench("two-bus 250 Hz lockstep", two, 0.004, args.seconds, args.repeats, wait=True),
        # Software only: the virtual bus has no bitrate, so this shows what the loop and the
        # stack can do with 15 drives on one channel; a real 1 Mbit/s bus cannot carry it.
        bench("one-bus 250 Hz (no budget)", one, 0.004, args.seconds, args.repeats, wait=False, max_load=1.0),
        # The loop thread with SCHED_FIFO 20 (the sleep loop stays as it is: it is the baseline).
        bench("one-bus 200 Hz FIFO", one, 0.005, args.seconds, args.repeats, wait=False, rt_priority=20),
        bench("two-bus 250 Hz FIFO", two, 0.004, args.seconds, args.repeats, wait=False, rt_priority=20),
    ]
    machine = {"python": sys.version.split()[0], "platform": platform.platform(), "cpus": os.cpu_count(), "load_avg_1min": os.getloadavg()[0]}
    cols = ["config", "loop", "period", "achieved", "p50", "p99", "max", "late", "skipped", "cpu/tick", "proc cpu/tick", "frames/s", "status"]
    print(f"machine: {machine}")
    print(f"median of {args.repeats} runs of {args.seconds:g} s each; periods, lateness and CPU in ms")
    rows = []
    for r in results:
        for kind in ("control_loop", "sleep_loop"):
            m = r["median"][kind]
            rows.append(
                [
                    r["config"],
                    kind,
                    f"{r['period_ms']:.2f}",
                    f"{m['achieved_period_ms']:.3f}",
                    f"{m['p50_ms']:.3f}",
                    f"{m['p99_ms']:.3f}",
                    f"{m['max_ms']:.2f}",
                    f"{m['late']:.0f}",
                    f"{m['skipped']:.0f}",
                    f"{m['cpu_p50_ms']:.3f}",
                    f"{m['process_cpu_per_tick_ms']:.3f}",
                    f"{m['frames_per_s']:.0f}",
                    m["status"],
                ]
            )
    widths = [max(len(str(x)) for x in col) for col in zip(cols, *rows)]
    for row in [cols] + rows:
        print("  ".join(str(c).rjust(w) if i > 1 else str(c).ljust(w) for i, (c, w) in enumerate(zip(row, widths))))
    if args.json:
        args.json.write_text(json.dumps({"machine": machine, "results": results}, indent=1), encoding="utf-8")
    return 0


if __name__ == "__main__":
    sys.exit(main())
