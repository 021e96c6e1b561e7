"""``drma-hw motion attractor-1d|compare``: the paper's attractor comparisons (Fig. 5, §3.4)."""

from __future__ import annotations

import argparse
import math
from pathlib import Path

from ..motion.limits import DEFAULT_PERIOD
from ._common import add_timing_arguments, emit, millis, renamed, robot_description, seed_arg, table


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("motion", help="motion planning comparisons (improved attractor, attractor, RRT)")
    msub = p.add_subparsers(dest="motion_command", metavar="ACTION", required=True)

    one = msub.add_parser("attractor-1d", help="1-D plain / tanh / arctan attractor comparison (paper Fig. 5)")
    one.add_argument("--y0", type=float, default=0.0, help="start position (default 0)")
    one.add_argument("--goal", type=float, default=5.0, help="goal position (default 5)")
    one.add_argument("--alpha", type=float, default=3.0, help="α_y [1/s] (default 3)")
    one.add_argument("--beta", type=float, default=0.75, help="β_y [1/s] (default 0.75)")
    one.add_argument("--mu", type=float, default=5.0, help="μ, constraint strength (default 5)")
    one.add_argument("--c", type=float, default=0.4, help="c, constraint velocity scale (default 0.4)")
    one.add_argument("--duration", type=float, default=20.0, help="simulated time [s] (default 20)")
    one.add_argument("-o", "--out", type=Path, metavar="PNG", help="write the Fig. 5 style plot here")
    renamed(one, "--plot", "-o/--out PNG", takes_value=True)
    one.set_defaults(func=cmd_attractor_1d)

    cmp_ = msub.add_parser("compare", help="plan one grasp with improved attractor, attractor and RRT; metrics and plots")
    cmp_.add_argument("--forward", type=float, default=0.12, help="goal offset forward of the home tool pose [m] (default 0.12)")
    cmp_.add_argument("--down", type=float, default=0.10, help="goal offset below the home tool pose [m] (default 0.10)")
    cmp_.add_argument("--arms", choices=("both", "left", "right"), default="both", help="which arms get a goal (default both)")
    cmp_.add_argument("--orientation", choices=("full", "axis", "none"), default="full", help="orientation matching (default full)")
    cmp_.add_argument(
        "--period",
        type=millis,
        default=DEFAULT_PERIOD,
        metavar="MS",
        help=f"control period of the limited trajectories in ms (default {DEFAULT_PERIOD * 1e3:g})",
    )
    cmp_.add_argument("--seed", type=seed_arg, default=0, help="RRT seed (default 0)")
    add_timing_arguments(cmp_)
    cmp_.add_argument(
        "--bound",
        action="store_true",
        help="also the time-optimal duration of each attractor path under the velocity and acceleration limits (TOPP-RA; "
        "needs the optional toppra: pip install 'drma[bench]')",
    )
    cmp_.add_argument("-o", "--out", type=Path, metavar="DIR", help="write the PNG figures (Fig. 10-13 style) into DIR")
    cmp_.set_defaults(func=cmd_compare)


def _check_positive(name: str, value: float) -> None:
    if not (math.isfinite(value) and value > 0):
        raise ValueError(f"--{name} must be a positive number, got {value}")


def cmd_attractor_1d(args: argparse.Namespace) -> int:
    from ..motion.attractor import PAPER_1D_SPEED_BOUND, compare_1d

    _check_positive("duration", args.duration)
    series = compare_1d(y0=args.y0, g=args.goal, alpha=args.alpha, beta=args.beta, mu=args.mu, c=args.c, duration=args.duration)
    data = {
        name: {
            "peak_velocity": s.peak_velocity,
            "converged": s.converged,
            "time_to_converge": s.time_to_converge if math.isfinite(s.time_to_converge) else None,
            "final_position": float(s.y[-1]),
        }
        for name, s in series.items()
    }
    if args.out:
        from ..motion.plots import plot_attractor_1d

        if not args.out.parent.exists():
            raise OSError(f"cannot write {args.out}: directory {args.out.parent} does not exist")
        plot_attractor_1d(series, args.out)
    rows = [[n, f"{d['peak_velocity']:.3f}", "yes" if d["converged"] else "no", _fmt(d["time_to_converge"], ".2f")] for n, d in data.items()]
    text = [
        f"1-D attractor y0 = {args.y0:g} → g = {args.goal:g}, α = {args.alpha:g}, β = {args.beta:g}, μ = {args.mu:g}, c = {args.c:g}",
        "",
        table(rows, ["model", "peak velocity [m/s]", "converged", "time to 1 mm [s]"]),
        "",
        f"paper bound: {PAPER_1D_SPEED_BOUND} m/s",
    ]
    if args.out:
        text.append(f"wrote {args.out}")
    emit(args, data, "\n".join(text))
    return 0


def _fmt(value: float, spec: str) -> str:
    return "—" if value is None or (isinstance(value, float) and math.isnan(value)) else format(value, spec)


def cmd_compare(args: argparse.Namespace) -> int:
    from ..kinematics import build_model
    from ..motion.compare import compare_planners, grasp_goals

    _check_positive("period", args.period)
    desc = robot_description(args)
    robot = build_model(desc)
    sides = ("left", "right") if args.arms == "both" else (args.arms,)
    goals = grasp_goals(robot, desc.home, forward=args.forward, down=args.down, sides=sides)
    from ..motion.timescale import TimeScaling, time_optimal_duration

    timing = TimeScaling.of(desc)
    runs = compare_planners(robot, desc.home, goals, orientation=args.orientation, period=args.period, seed=args.seed, timing=timing)
    data = {name: run.as_dict() for name, run in runs.items()}
    for name, run in runs.items():
        if name != "rrt" and run.trajectory is not None:
            data[name]["timing"] = run.trajectory.meta.get("timing")
            data[name]["speed"] = run.trajectory.meta.get("speed")
            data[name]["jerk_fraction"] = run.trajectory.meta.get("jerk_fraction")
            if args.bound:
                bound = time_optimal_duration(desc, run.plan.q)  # type: ignore[union-attr]  # an attractor run has its plan
                data[name]["time_optimal_bound"] = bound
                data[name]["duration_over_bound"] = run.trajectory.duration / bound
    figures = []
    if args.out:
        from ..motion import plots

        out: Path = args.out
        out.mkdir(parents=True, exist_ok=True)
        trajs = {n: r.trajectory for n, r in runs.items() if r.trajectory is not None}
        if trajs:
            figures.append(
                plots.plot_joint_velocities(robot, {n: trajs[n] for n in ("rrt", "attractor", "improved") if n in trajs}, out / "fig10_joint_velocities.png")
            )
        if "improved" in trajs:
            figures.append(plots.plot_joint_positions(robot, trajs["improved"], out / "fig11_joint_positions.png"))
            figures.append(plots.plot_tool_poses(robot, trajs["improved"], out / "fig12_tool_pose.png"))
            figures.append(plots.plot_workspace(robot, trajs["improved"], out / "fig13_workspace.png"))
        data["figures"] = [str(f) for f in figures]
    rows = []
    for name, d in data.items():
        if name == "figures":
            continue
        if not d["success"]:
            rows.append([name, "FAILED"] + ["—"] * 8)
            continue
        rows.append(
            [
                name,
                _fmt(d["planning_time"] * 1000, ".1f"),
                _fmt(d.get("real_time_factor", math.nan), ".0f"),
                _fmt(d["duration"], ".2f"),
                _fmt(d["time_to_converge"], ".2f"),
                _fmt(d["peak_joint_speed"], ".3f"),
                _fmt(d["rms_jerk"], ".3f"),
                _fmt(d["sparc"], ".3f"),
                _fmt(d["joint_path_length"], ".3f"),
                " / ".join(_fmt(v, ".3f") for v in d["tool_path_length"].values()),
            ]
        )
    header = [
        "model",
        "plan [ms]",
        "RTF",
        "duration [s]",
        "converge [s]",
        "peak q̇ [rad/s]",
        "RMS jerk [rad/s³]",
        "SPARC",
        "joint path [rad]",
        "tool path L/R [m]",
    ]
    used = data.get("improved", {}).get("jerk_fraction")
    timed = (
        f"timing: limits, speed {timing.speed:g} (jerk {timing.jerk:.3g} to {timing.speed:g}, slack {timing.jerk_slack:g}"
        + (f"; the improved grasp's: {used:.3g})" if used is not None else ")")
        if timing.mode == "limits"
        else "timing: paper (the paper's gains)"
    )
    text = [
        f"grasp from home: {args.forward:g} m forward, {args.down:g} m down, arms: {args.arms}, orientation: {args.orientation}; attractors' {timed}",
        "",
        table(rows, header),
        "",
        "duration, speeds and jerk are of the streamed trajectories (after the ruckig limit stage, "
        f"{1 / args.period:.0f} Hz); RTF = planned motion time / planning time",
    ]
    if args.bound:
        text += [
            f"{name}: duration / time-optimal bound (TOPP-RA, same path, velocity + acceleration limits) = "
            f"{d['duration']:.3f} / {d['time_optimal_bound']:.3f} s = {d['duration_over_bound']:.2f}"
            for name, d in data.items()
            if isinstance(d, dict) and "time_optimal_bound" in d
        ]
    text += [f"{name} failed: {d['reason']}" for name, d in data.items() if name != "figures" and not d["success"]]
    text += [f"wrote {f}" for f in figures]
    emit(args, data, "\n".join(text))
    return 0 if all(r.success for r in runs.values()) else 1
