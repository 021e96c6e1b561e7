"""``drma-hw sim list|show|export|demo``: the MuJoCo digital twin's scenes.

Composes ``drma_sim`` (imported inside the command functions; drma_hw itself never imports it).
"""

from __future__ import annotations

import argparse
import os
from pathlib import Path

from ._common import emit, robot_description, seed_arg, table
from ._scenes import SCENE_HELP, load_scene, scene_label, scene_ref


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("sim", help="the MuJoCo twin: scenes, snapshots, scripted demo")
    ssub = p.add_subparsers(dest="sim_command", metavar="ACTION", required=True)

    ls = ssub.add_parser("list", help="the task scenes and their layouts (objects, locations, reach, goal)")
    ls.add_argument("--seed", type=seed_arg, default=0, help="object placement seed (default 0)")
    ls.set_defaults(func=cmd_list)

    show = ssub.add_parser("show", help="render a scene to a PNG")
    show.add_argument("name", nargs="?", default=None, metavar="SCENE", help=SCENE_HELP)
    show.add_argument("--scene", default=None, metavar="NAME|FILE", help="the scene, instead of the positional SCENE")
    show.add_argument("--seed", type=seed_arg, default=0, help="object placement seed (default 0)")
    show.add_argument("-o", "--out", type=Path, required=True, metavar="PNG")
    show.add_argument("--camera", choices=("overview", "top"), default="overview")
    show.set_defaults(func=cmd_show)

    exp = ssub.add_parser("export", help="write a scene's MJCF")
    exp.add_argument("name", nargs="?", default=None, metavar="SCENE", help=SCENE_HELP)
    exp.add_argument("--scene", default=None, metavar="NAME|FILE", help="the scene, instead of the positional SCENE")
    exp.add_argument("--seed", type=seed_arg, default=0, help="object placement seed (default 0)")
    exp.add_argument("-o", "--out", type=Path, required=True, metavar="XML")
    exp.set_defaults(func=cmd_export)

    demo = ssub.add_parser("demo", help="scripted pick-and-place through the planner and the control loop, with video")
    demo.add_argument("name", nargs="?", default=None, metavar="SCENE", help=SCENE_HELP)
    demo.add_argument("--scene", default=None, metavar="NAME|FILE", help="the scene, instead of the positional SCENE")
    demo.add_argument("--seed", type=seed_arg, default=0, help="object placement seed (default 0)")
    demo.add_argument("-o", "--out", type=Path, default=None, metavar="MP4", help="video file (default: demo-<scene>.mp4)")
    demo.add_argument("--no-video", action="store_true", help="do not record a video")
    demo.add_argument("--realtime", action="store_true", help="pace the loop on the wall clock (default: as fast as possible)")
    demo.set_defaults(func=cmd_demo)


def _headless() -> None:
    # MuJoCo picks its GL platform at first import; render offscreen unless the user chose.
    os.environ.setdefault("MUJOCO_GL", "egl")


def _scene(args: argparse.Namespace):
    _headless()
    return load_scene(scene_ref(args, "name"), robot_description(args), args.seed)


def _check_dir(path: Path) -> None:
    if not path.resolve().parent.exists():
        raise OSError(f"cannot write {path}: directory {path.resolve().parent} does not exist")


def _layout_dict(scene) -> dict:
    from dataclasses import asdict

    lay = scene.layout
    return {
        "name": lay.name,
        "seed": lay.seed,
        "task": lay.task,
        "goal": lay.goal,
        "coupled": [list(c) for c in lay.coupled],
        "constraints": list(lay.constraints),
        "objects": [asdict(o) for o in lay.objects],
        "locations": [asdict(loc) for loc in lay.locations],
        "object_reachable_by": lay.extra["object_reachable_by"],
    }


def cmd_list(args: argparse.Namespace) -> int:
    from drma_sim.scenes import SCENE_NAMES, build_scene

    desc = robot_description(args)
    scenes = [build_scene(n, desc, args.seed) for n in SCENE_NAMES]
    text = []
    for s in scenes:
        lay = s.layout
        text.append(f"{lay.name} (seed {lay.seed}): {lay.task}")
        rows = [
            [
                o.name,
                o.kind,
                o.location,
                f"({o.position[0]:.3f}, {o.position[1]:+.3f})",
                ",".join(lay.extra["object_reachable_by"][o.name]),
                lay.goal.get(o.name, ""),
            ]
            for o in lay.objects
        ]
        text.append(table(rows, ["object", "kind", "at", "x, y (m)", "reachable by", "goal"]))
        rows = [
            [loc.name, f"({loc.center[0]:.3f}, {loc.center[1]:+.3f})", f"{loc.size[0]:.2f}×{loc.size[1]:.2f}", ",".join(loc.reachable_by)]
            for loc in lay.locations
        ]
        text.append(table(rows, ["location", "centre (m)", "size (m)", "reachable by"]))
        text.append("")
    emit(args, [_layout_dict(s) for s in scenes], "\n".join(text))
    return 0


def cmd_show(args: argparse.Namespace) -> int:
    from drma_sim.render import snapshot
    from drma_sim.twin import Twin

    _check_dir(args.out)
    scene = _scene(args)
    tw = Twin(scene)
    snapshot(tw.model, tw.data, args.out, camera=args.camera)
    emit(
        args,
        {"scene": scene.name, "seed": scene.seed, "output": str(args.out), "camera": args.camera},
        f"wrote {args.out} ({scene.name}, seed {scene.seed}, camera {args.camera})",
    )
    return 0


def cmd_export(args: argparse.Namespace) -> int:
    _check_dir(args.out)
    scene = _scene(args)
    args.out.write_text(scene.mjcf_xml, encoding="utf-8")
    emit(
        args,
        {"scene": scene.name, "seed": scene.seed, "output": str(args.out), "bytes": len(scene.mjcf_xml)},
        f"wrote MJCF of {scene.name} (seed {scene.seed}) to {args.out}",
    )
    return 0


def cmd_demo(args: argparse.Namespace) -> int:
    from drma_sim.demo import run_demo

    video = None if args.no_video else (args.out or Path(f"demo-{scene_label(scene_ref(args, 'name'))}.mp4"))
    if video is not None:
        _check_dir(video)
    scene = _scene(args)
    r = run_demo(scene, video=None if video is None else str(video), realtime=args.realtime)
    ex = r.execution
    data = {
        "scene": scene.name,
        "seed": scene.seed,
        "picks": [{"arm": p.side, "object": p.object, "location": p.location} for p in r.picks],
        "execution": ex.summary(),
        "success": r.success.success,
        "reasons": list(r.success.reasons()),
        "sim_time_s": r.sim_time,
        "video": None if video is None else str(video),
    }
    lines = [
        f"demo {scene.name} (seed {scene.seed}): " + "; ".join(f"{p.side} arm {p.object} → {p.location}" for p in r.picks),
        f"execution {ex.status}: {ex.stats.ticks} ticks in {ex.stats.wall_time:.2f} s wall; {r.sim_time:.2f} s simulated including the settle at home",
        f"goal reached: {'yes' if r.success.success else 'no'}" + ("" if r.success.success else " — " + "; ".join(r.success.reasons())),
    ]
    if video is not None:
        lines.append(f"video: {video}")
    emit(args, data, "\n".join(lines))
    return 0 if ex.ok else 1
