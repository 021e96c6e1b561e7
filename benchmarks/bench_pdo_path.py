"""What the cyclic CAN path costs, hand-written vs canopen's PDO objects, and the master
before and after it moved its bring-up onto canopen.

Two measurements, each side by side in one run:

``codec`` (in process, interleaved): one cycle of the robot's hot path for 15 drives —
encode 15 RPDO1 (controlword + target position) and decode 15 TPDO1 (statusword +
position actual) —
  hand      what :mod:`drma_hw.can.cyclic` does: ``struct`` pack into the frame, the TPDO
            callback of :class:`~drma_hw.can.cyclic.CyclicMaster` (unpack, SYNC-cycle
            bookkeeping, store under the lock);
  canopen   the same through canopen's objects on the same maps: ``PdoVariable.raw`` setters
            on a ``PdoMap`` (its encoder), ``PdoMap.on_message`` with BaseNode402's
            ``on_TPDOs_update_callback`` (the path canopen's CiA 402 node uses for TPDOs).

``loop`` (subprocesses, alternating): ``connect()`` + ``enable()`` time and a ControlLoop run
on the vcan backend (15 emulated drives + I/O node, one bus, 200 Hz), once per source tree
given with ``--tree`` — e.g. the commit before the change and the branch — alternating
A B A B so both see the same host load.

Run:  .venv/bin/python benchmarks/bench_pdo_path.py [--cycles 2000] [--repeats 5]
          [--tree BEFORE_DIR --tree AFTER_DIR --seconds 4 --loop-repeats 3]
Medians are printed; figures go to docs/can.md by hand.
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import subprocess
import sys
import time

import numpy as np


# --------------------------------------------------------------------- codec
def codec(cycles: int, repeats: int) -> dict:
    import can
    from canopen.profiles.p402 import BaseNode402

    from drma_hw.can import objects as od
    from drma_hw.can.bringup import CanopenMaster
    from drma_hw.can.config import DriverConfig
    from drma_hw.can.frames import RPDO1
    from drma_hw.can.dictionary import drive_dictionary
    from drma_hw.description import load_description

    desc = load_description()
    bus = can.Bus(interface="virtual", channel=f"bench-pdo-{os.getpid()}")
    master = CanopenMaster(desc, {"can0": bus}, DriverConfig.for_robot(desc, 0.005))
    nids = master.node_of_joint
    tpdo_cbs = [master._cb_tpdo1(j, nid) for j, nid in enumerate(nids)]
    frames = [bytes(RPDO1.pack(0x0237, 1000 + j)) for j in range(len(nids))]

    nodes = []
    for nid in nids:
        node = BaseNode402(nid, drive_dictionary(nid))
        rp, tp = node.rpdo[1], node.tpdo[1]
        for m, objs in ((rp, (od.CONTROLWORD, od.TARGET_POSITION)), (tp, (od.STATUSWORD, od.POSITION_ACTUAL))):
            m.clear()
            for index in objs:
                m.add_variable(index)
            m.cob_id, m.trans_type, m.enabled = m.predefined_cob_id, 1, True
        tp.add_callback(node.on_TPDOs_update_callback)
        nodes.append((node, rp, tp, rp[od.CONTROLWORD], rp[od.TARGET_POSITION]))

    def hand() -> None:
        cw = 0x000F
        for j, msg in master._rpdo_msgs.items():
            msg.data = bytearray(RPDO1.pack(cw, int(master.targets[j])))
        master._next_cycle()
        for j, cb in enumerate(tpdo_cbs):
            cb(0x180 + nids[j], frames[j], 0.0)

    def with_canopen() -> None:
        for j, (_node, rp, _tp, cw_var, target_var) in enumerate(nodes):
            cw_var.raw = 0x000F
            target_var.raw = int(master.targets[j])
            bytes(rp.data)  # the frame canopen's transmit() would send
        for j, (_node, _rp, tp, *_rest) in enumerate(nodes):
            tp.on_message(tp.cob_id, bytearray(frames[j]), 0.0)

    # the two must agree on the bytes before their cost is compared
    hand()
    with_canopen()
    assert all(bytes(nodes[j][1].data) == bytes(master._rpdo_msgs[j].data) for j in range(len(nids)))
    assert all(nodes[j][0].tpdo_values[od.POSITION_ACTUAL] == master.counts[j] for j in range(len(nids)))

    res: dict[str, list[float]] = {"hand": [], "canopen": []}
    for _ in range(repeats):
        for name, fn in (("hand", hand), ("canopen", with_canopen)):
            t0 = time.perf_counter()
            for _ in range(cycles):
                fn()
            res[name].append((time.perf_counter() - t0) / cycles * 1e6)
    bus.shutdown()
    med = {k: statistics.median(v) for k, v in res.items()}
    return {"us_per_cycle": med, "runs": res, "drives": len(nids), "cycles": cycles, "repeats": repeats, "ratio": med["canopen"] / med["hand"]}


# --------------------------------------------------------------------- loop (one tree, in a child process)
def loop_child(seconds: float) -> dict:
    from drma_hw.can.backend import virtual_backend

    try:
        from drma_hw.can.config import DriverConfig
    except ImportError:  # the tree before the split: DriverConfig lived in can/driver.py
        from drma_hw.can.driver import DriverConfig
    from drma_hw.description import load_description
    from drma_hw.loop import ControlLoop
    from drma_hw.trajectory import JointTrajectory

    desc, period = load_description(), 0.005
    be = virtual_backend(desc, DriverConfig.for_robot(desc, period))
    t0 = time.monotonic()
    be.connect()
    t1 = time.monotonic()
    be.enable()
    t2 = time.monotonic()
    try:
        q0 = be.read().q
        t = np.arange(int(seconds / period) + 1) * period
        q = q0[None, :] + 0.05 * (np.minimum(1.0, t) ** 3)[:, None] * np.sin(np.pi * t)[:, None]
        loop = ControlLoop.for_robot(be, desc, period, handle_signals=False, settle_timeout=0.0, hold_when_idle=False)
        p0 = time.process_time()
        res = loop.execute(JointTrajectory(period, q))
        proc = time.process_time() - p0
        s = res.stats.summary()
        return {
            "status": str(res.status),
            "connect_ms": (t1 - t0) * 1e3,
            "enable_ms": (t2 - t1) * 1e3,
            "p50_ms": s["lateness_p50_ms"],
            "p99_ms": s["lateness_p99_ms"],
            "cpu_per_tick_ms": s["cpu_per_tick_p50_ms"],
            "process_cpu_per_tick_ms": proc / max(1, s["ticks"]) * 1e3,
            "ticks": s["ticks"],
        }
    finally:
        be.close()


def loops(trees: list[str], seconds: float, repeats: int) -> dict:
    out: dict[str, list[dict]] = {t: [] for t in trees}
    for _ in range(repeats):
        for tree in trees:
            env = {**os.environ, "PYTHONPATH": tree}
            cp = subprocess.run(
                [sys.executable, __file__, "--loop-child", "--seconds", str(seconds)], env=env, capture_output=True, text=True, check=True, cwd=tree
            )
            out[tree].append(json.loads(cp.stdout.strip().splitlines()[-1]))
    med = {t: {k: statistics.median(r[k] for r in runs) for k in runs[0] if isinstance(runs[0][k], (int, float))} for t, runs in out.items()}
    return {"median": med, "runs": out, "seconds": seconds, "repeats": repeats}


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--cycles", type=int, default=2000)
    ap.add_argument("--repeats", type=int, default=5)
    ap.add_argument("--tree", action="append", default=[], help="source tree for the loop comparison (give two)")
    ap.add_argument("--seconds", type=float, default=4.0)
    ap.add_argument("--loop-repeats", type=int, default=3)
    ap.add_argument("--loop-child", action="store_true", help=argparse.SUPPRESS)
    args = ap.parse_args(argv)
    if args.loop_child:
        print(json.dumps(loop_child(args.seconds)))
        return 0
    print(f"load average (1 min) at start: {os.getloadavg()[0]:.2f}; python {sys.version.split()[0]}, {os.cpu_count()} cpus")
    c = codec(args.cycles, args.repeats)
    print(f"codec, one cycle of {c['drives']} drives (15 RPDO1 encoded + 15 TPDO1 decoded), median of {c['repeats']} x {c['cycles']} cycles:")
    for k, v in c["us_per_cycle"].items():
        print(f"  {k:8s} {v:8.1f} us/cycle   ({v / 5000 * 100:.2f} % of a 5 ms period)")
    print(f"  canopen / hand = {c['ratio']:.1f}x")
    if args.tree:
        lp = loops(args.tree, args.seconds, args.loop_repeats)
        print(f"loop on vcan, one bus 200 Hz, {args.seconds:g} s, median of {args.loop_repeats} alternating runs per tree:")
        cols = ["connect_ms", "enable_ms", "p50_ms", "p99_ms", "cpu_per_tick_ms", "process_cpu_per_tick_ms"]
        print("  " + "tree".ljust(28) + "".join(k.rjust(24) for k in cols))
        for tree, m in lp["median"].items():
            print("  " + tree[-28:].ljust(28) + "".join(f"{m[k]:24.3f}" for k in cols))
    print(f"load average (1 min) at end: {os.getloadavg()[0]:.2f}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
