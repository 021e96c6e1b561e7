"""Real-time factor of the MuJoCo twin, headless.

For each scene, the scripted pick-and-place of ``drma-hw sim demo`` (the same trajectory
for every configuration) is played three ways, side by side in one run:

- ``physics``: the trajectory fed straight into the twin (``Twin.advance`` per sample);
- ``loop``: through the shared control loop (``realtime=False``), the safety supervisor and
  the ``mujoco`` backend — what ``drma-hw run --backend mujoco`` does;
- ``loop+video``: the same while recording a 30 fps 640×360 MP4.

RTF = simulated time / wall time (``--clock cpu``: / CPU time of this process, which a
machine shared with other jobs inflates less); the median of ``--repeats`` runs is reported.
The per-tick split (``--split``) times 2 × ``mj_step`` alone, ``Twin.advance`` and the whole
loop tick for the same trajectory.

``rope@12`` is the rope scene as it was before issue 13 (a 12-capsule chain instead of
``ROPE_SEGMENTS``), run side by side in the same process with the same trajectory.

    MUJOCO_GL=egl python benchmarks/bench_twin.py [--repeats 3] [--scenes bottles-1 rope] [--clock cpu] [--split]
"""

from __future__ import annotations

import argparse
import os
import platform
import statistics
import tempfile
import time
from pathlib import Path
from unittest import mock

os.environ.setdefault("MUJOCO_GL", "egl")

from drma_hw.description import load_description
from drma_hw.loop import ControlLoop
from drma_hw.safety import SafetySupervisor
from drma_sim.backend import DEFAULT_PERIOD, MujocoBackend
from drma_sim.demo import choose_picks, plan_demo
from drma_sim.render import VideoRecorder
import drma_sim.scenes as scenes
from drma_sim.scenes import SCENE_NAMES, build_scene
from drma_sim.twin import Twin

clock = time.perf_counter  # --clock cpu: time.process_time
BEFORE_ROPE_SEGMENTS = 12  # the rope's chain before issue 13


def build_variant(name: str, desc, seed: int = 0):
    """``rope@12``: the rope scene with the chain it had before; anything else as built today."""
    if name == "rope@12":
        with mock.patch.object(scenes, "ROPE_SEGMENTS", BEFORE_ROPE_SEGMENTS):
            return build_scene("rope", desc, seed)
    return build_scene(name, desc, seed)


def per_tick_split(scene, traj) -> tuple[float, float, float]:
    """µs per loop tick: 2 × mj_step alone, Twin.advance, the whole loop tick (clock as chosen)."""
    import mujoco

    tw = Twin(scene)
    m, d = tw.model, tw.data
    t = clock()
    for i in range(len(traj)):
        d.ctrl[tw.actuators] = traj.q[i]
        for _ in range(int(round(traj.dt / tw.timestep))):
            mujoco.mj_step(m, d)
    raw = (clock() - t) / len(traj) * 1e6
    adv = _advance_through(Twin(scene), traj)[1] / len(traj) * 1e6
    loop_rtf = run_loop(scene, traj, None)
    return raw, adv, traj.dt / loop_rtf * 1e6


def _advance_through(tw: Twin, traj) -> tuple[Twin, float]:
    """Play ``traj`` (setpoints + suction) on the twin; the twin and the elapsed clock time."""
    t = clock()
    for i in range(len(traj)):
        s = traj.suction_at(i)
        if s is not None:
            tw.set_suction(s)
        tw.advance(traj.q[i], traj.dt)
    return tw, clock() - t


def run_physics(scene, traj) -> float:
    tw, elapsed = _advance_through(Twin(scene), traj)
    return tw.time / elapsed


def run_loop(scene, traj, video_dir: Path | None) -> float:
    desc = scene.description
    with MujocoBackend(desc, scene, period=traj.dt) as be:
        rec = None
        if video_dir is not None:
            rec = VideoRecorder(be.twin.model, video_dir / f"{scene.name}.mp4")
            be.add_observer(rec.maybe_capture)
        be.enable()
        loop = ControlLoop(be, SafetySupervisor.for_robot(desc, traj.dt), traj.dt, realtime=False, handle_signals=False)
        t = clock()
        result = loop.execute(traj)
        if rec is not None:
            rec.close()  # flushing the encoder is part of recording
        wall = clock() - t
        assert result.ok, result.summary()
        return be.twin.time / wall


def cpu_name() -> str:
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return platform.processor() or platform.machine()


def check_rope(n: int) -> None:
    """The scripted demo and the success predicate on the rope scene, seeds 0..n-1."""
    from drma_sim.demo import run_demo

    desc = load_description()
    for name in ("rope", "rope@12"):
        results = [run_demo(build_variant(name, desc, seed)) for seed in range(n)]
        failed = [f"seed {seed}: {r.success.reasons}" for seed, r in enumerate(results) if not r.success.success]
        print(f"{name}: scripted demo succeeds by the physics predicate on {n - len(failed)}/{n} seeds (0-{n - 1})"
              + (f"; failed: {'; '.join(failed)}" if failed else ""), flush=True)


def main() -> None:
    global clock
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--repeats", type=int, default=3)
    variants = [*SCENE_NAMES, "rope@12"]
    ap.add_argument("--scenes", nargs="+", default=variants, choices=variants)
    ap.add_argument("--clock", choices=("wall", "cpu"), default="wall", help="RTF against wall time (default) or this process's CPU time")
    ap.add_argument("--no-video", action="store_true", help="skip the loop+video column")
    ap.add_argument("--split", action="store_true", help="also the per-tick split: mj_step alone, Twin.advance, whole loop tick")
    ap.add_argument("--rope-seeds", type=int, default=0, metavar="N",
                    help="instead: the scripted demo on rope and rope@12, seeds 0..N-1, and the physics success predicate")
    args = ap.parse_args()
    if args.rope_seeds:
        check_rope(args.rope_seeds)
        return
    if args.clock == "cpu":
        clock = time.process_time
    desc = load_description()
    print(f"machine: {cpu_name()}, {os.cpu_count()} CPUs, python {platform.python_version()}, "
          f"MUJOCO_GL={os.environ['MUJOCO_GL']}; twin timestep {desc.twin.timestep} s, loop period {DEFAULT_PERIOD} s; "
          f"clock {args.clock}; load average {' '.join(f'{x:.1f}' for x in os.getloadavg())}")
    print(f"{'scene':<10} {'motion s':>8} {'physics RTF':>12} {'loop RTF':>9} {'loop+video RTF':>15}"
          + (f" {'µs/tick: mj_step':>17} {'advance':>8} {'loop tick':>10}" if args.split else ""))
    with tempfile.TemporaryDirectory() as tmp:
        for name in args.scenes:
            scene = build_variant(name, desc)
            traj = plan_demo(scene, choose_picks(scene), DEFAULT_PERIOD)
            phys, loop, video, split = [], [], [], []
            for _ in range(args.repeats):
                phys.append(run_physics(scene, traj))
                loop.append(run_loop(scene, traj, None))
                if not args.no_video:
                    video.append(run_loop(scene, traj, Path(tmp)))
                if args.split:
                    split.append(per_tick_split(scene, traj))
            row = (f"{name:<10} {traj.duration:8.2f} {statistics.median(phys):11.1f}x {statistics.median(loop):8.1f}x "
                   f"{(f'{statistics.median(video):14.1f}x') if video else f'{chr(8212):>15}'}")
            if split:
                row += " " + " ".join(f"{statistics.median(x[k] for x in split):{w}.0f}" for k, w in ((0, 17), (1, 8), (2, 10)))
            print(row, flush=True)
    print(f"load average after: {' '.join(f'{x:.1f}' for x in os.getloadavg())}")


if __name__ == "__main__":
    main()
