"""Real-time factor of the MuJoCo twin, headless.

For each scene, the scripted pick-and-place of ``drma-hw sim demo`` (the same trajectory
for every configuration) is played three ways, side by side in one run:

- ``physics``: the trajectory fed straight into the twin (``Twin.advance`` per sample);
- ``loop``: through the shared control loop (``realtime=False``), the safety supervisor and
  the ``mujoco`` backend — what ``drma-hw run --backend mujoco`` does;
- ``loop+video``: the same while recording a 30 fps 640×360 MP4.

RTF = simulated time / wall time; the median of ``--repeats`` runs is reported.

    MUJOCO_GL=egl python benchmarks/bench_twin.py [--repeats 3] [--scenes bottles-1 rope]
"""

from __future__ import annotations

import argparse
import os
import platform
import statistics
import tempfile
import time
from pathlib import Path

os.environ.setdefault("MUJOCO_GL", "egl")

from drma_hw.description import load_description  # noqa: E402
from drma_hw.loop import ControlLoop  # noqa: E402
from drma_hw.safety import SafetySupervisor  # noqa: E402
from drma_sim.backend import DEFAULT_PERIOD, MujocoBackend  # noqa: E402
from drma_sim.demo import choose_picks, plan_demo  # noqa: E402
from drma_sim.render import VideoRecorder  # noqa: E402
from drma_sim.scenes import SCENE_NAMES, build_scene  # noqa: E402
from drma_sim.twin import Twin  # noqa: E402


def run_physics(scene, traj) -> float:
    tw = Twin(scene)
    t = time.perf_counter()
    for i in range(len(traj)):
        s = traj.suction_at(i)
        if s is not None:
            tw.set_suction(s)
        tw.advance(traj.q[i], traj.dt)
    return tw.time / (time.perf_counter() - t)


def run_loop(scene, traj, video_dir: Path | None) -> float:
    desc = scene.description
    with MujocoBackend(desc, scene, period=traj.dt) as be:
        rec = None
        if video_dir is not None:
            rec = VideoRecorder(be.twin.model, video_dir / f"{scene.name}.mp4")
            be.add_observer(rec.maybe_capture)
        be.enable()
        loop = ControlLoop(be, SafetySupervisor.for_robot(desc, traj.dt), traj.dt, realtime=False, handle_signals=False)
        t = time.perf_counter()
        result = loop.execute(traj)
        if rec is not None:
            rec.close()  # flushing the encoder is part of recording
        wall = time.perf_counter() - t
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


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--scenes", nargs="+", default=list(SCENE_NAMES), choices=SCENE_NAMES)
    args = ap.parse_args()
    desc = load_description()
    print(f"machine: {cpu_name()}, {os.cpu_count()} CPUs, python {platform.python_version()}, "
          f"MUJOCO_GL={os.environ['MUJOCO_GL']}; twin timestep {desc.twin.timestep} s, loop period {DEFAULT_PERIOD} s")
    print(f"{'scene':<10} {'motion s':>8} {'physics RTF':>12} {'loop RTF':>9} {'loop+video RTF':>15}")
    with tempfile.TemporaryDirectory() as tmp:
        for name in args.scenes:
            scene = build_scene(name, desc, 0)
            traj = plan_demo(scene, choose_picks(scene), DEFAULT_PERIOD)
            phys, loop, video = [], [], []
            for _ in range(args.repeats):
                phys.append(run_physics(scene, traj))
                loop.append(run_loop(scene, traj, None))
                video.append(run_loop(scene, traj, Path(tmp)))
            print(f"{name:<10} {traj.duration:8.2f} {statistics.median(phys):11.1f}x {statistics.median(loop):8.1f}x "
                  f"{statistics.median(video):14.1f}x")


if __name__ == "__main__":
    main()
