"""Motion planning benchmark: planning time against trajectory duration (real-time factor)
for the improved attractor, the plain attractor and RRT-Connect, the smoothness table of
the paper's grasp, and a profile of where the attractor planner's time goes.

Run by hand (not a test), one process, single-threaded BLAS:

    /work/venv/bin/python benchmarks/bench_motion.py [--reps 5] [--goals 10] [--json]

Real-time factor (RTF) = duration of the planned motion / wall-clock planning time. For
the attractors the duration is that of the planned path (Algorithm 2 output); for RRT it is
the ruckig-timed trajectory it hands over. The limit stage (ruckig) is timed separately.
"""

from __future__ import annotations

import os

for _var in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ.setdefault(_var, "1")  # one core, as the target says

import argparse  # noqa: E402
import cProfile  # noqa: E402
import io  # noqa: E402
import json  # noqa: E402
import platform  # noqa: E402
import pstats  # noqa: E402
import statistics  # noqa: E402
import time  # noqa: E402

import numpy as np  # noqa: E402

from drma_hw.description import load_description  # noqa: E402
from drma_hw.errors import PlanningError  # noqa: E402
from drma_hw.kinematics import build_model, kinematic_state, tool_poses  # noqa: E402
from drma_hw.motion import AttractorParams, limit_trajectory, plan_cartesian, plan_rrt, trajectory_metrics  # noqa: E402
from drma_hw.motion.compare import grasp_goals  # noqa: E402


def _goal_sets(robot, desc, n: int, seed: int = 7) -> list[tuple[str, dict]]:  # noqa: ANN001
    sets = [("paper grasp", grasp_goals(robot, desc.home))]
    rng = np.random.default_rng(seed)
    data = robot.create_data()
    for i in range(n):
        q = np.clip(desc.home + rng.uniform(-0.3, 0.3, desc.n_joints), desc.lower, desc.upper)
        sets.append((f"random {i}", tool_poses(robot, data, q)))
    return sets


def _median_plan(fn, reps: int):  # noqa: ANN001, ANN202
    times, result = [], None
    for _ in range(reps):
        t = time.perf_counter()
        result = fn()
        times.append(time.perf_counter() - t)
    return statistics.median(times), result


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--reps", type=int, default=5, help="repetitions per plan; the median is reported")
    ap.add_argument("--goals", type=int, default=10, help="random reachable goal pairs besides the paper grasp")
    ap.add_argument("--json", action="store_true")
    args = ap.parse_args()

    desc = load_description()
    robot = build_model(desc)
    plain = AttractorParams.plain()
    rows = []
    for name, goals in _goal_sets(robot, desc, args.goals):
        t_imp, imp = _median_plan(lambda: plan_cartesian(robot, desc.home, goals), args.reps)
        t_pl, pl = _median_plan(lambda: plan_cartesian(robot, desc.home, goals, plain), args.reps)
        try:
            t_rrt, rrt = _median_plan(lambda: plan_rrt(robot, desc.home, goals, seed=0), max(1, args.reps // 2))
            rrt_row = {"success": rrt.success, "plan_s": t_rrt, "reason": rrt.reason,
                       "duration_s": rrt.trajectory.duration if rrt.trajectory is not None else float("nan"),
                       "rtf": (rrt.trajectory.duration / t_rrt) if rrt.trajectory is not None else float("nan"),
                       "collision_checks": rrt.collision_checks}
        except PlanningError as exc:  # e.g. the IK goal configuration collides with the torso
            rrt_row = {"success": False, "plan_s": float("nan"), "duration_s": float("nan"), "rtf": float("nan"), "reason": str(exc)}
        t_lim, _ = _median_plan(lambda: limit_trajectory(desc, imp.q, imp.dt), max(1, args.reps // 2))
        rows.append({
            "goals": name,
            "improved": {"success": imp.success, "plan_s": t_imp, "duration_s": imp.duration, "rtf": imp.duration / t_imp,
                         "steps": len(imp.q), "us_per_step": t_imp / len(imp.q) * 1e6, "limit_stage_s": t_lim,
                         "rtf_with_limit_stage": imp.duration / (t_imp + t_lim)},
            "attractor": {"success": pl.success, "plan_s": t_pl, "duration_s": pl.duration, "rtf": pl.duration / t_pl},
            "rrt": rrt_row,
        })

    # Smoothness table of the paper grasp, on the streamed (limited) trajectories.
    goals = grasp_goals(robot, desc.home)
    smooth = {}
    for label, params in (("improved", AttractorParams()), ("attractor", plain)):
        plan = plan_cartesian(robot, desc.home, goals, params)
        traj = plan.trajectory()
        smooth[label] = trajectory_metrics(traj, robot, goals, planning_time=plan.planning_time).as_dict()
    rrt = plan_rrt(robot, desc.home, goals, seed=0)
    smooth["rrt"] = trajectory_metrics(rrt.trajectory, robot, goals, planning_time=rrt.planning_time).as_dict()

    # Where the time goes: a profile of one improved plan, and the per-step kinematics cost.
    prof = cProfile.Profile()
    prof.enable()
    plan = plan_cartesian(robot, desc.home, goals)
    prof.disable()
    buf = io.StringIO()
    pstats.Stats(prof, stream=buf).sort_stats("tottime").print_stats(8)
    data = robot.create_data()
    q, v = desc.home.copy(), np.full(desc.n_joints, 0.1)
    ks = kinematic_state(robot, data, q, v)
    J = np.concatenate([ks.jacobians["left"], ks.jacobians["right"]])
    A = J @ J.T + 1e-6 * np.eye(12)
    R, Rg = ks.poses["left"][:3, :3], goals["left"][:3, :3]
    from scipy.linalg.lapack import dposv

    def cost(fn, n: int = 3000) -> float:  # µs per call
        t = time.perf_counter()
        for _ in range(n):
            fn()
        return (time.perf_counter() - t) / n * 1e6

    kin_us = cost(lambda: kinematic_state(robot, data, q, v))
    parts = {
        "kinematic_state (FK, 2 Jacobians, 2 J̇q̇: one pinocchio pass)": kin_us,
        "J W Jᵀ (12×15)": cost(lambda: J @ J.T),
        "Cholesky solve (LAPACK dposv, 12×12, 15 rhs)": cost(lambda: dposv(A, J)),
        "eigvalsh 12×12 (every 5th step)": cost(lambda: np.linalg.eigvalsh(A)) / 5,
        "one small numpy op (e.g. R.T @ Rg)": cost(lambda: R.T @ Rg),
    }

    result = {"machine": f"{platform.processor() or platform.machine()}, {os.cpu_count()} cores, Python {platform.python_version()}",
              "reps": args.reps, "runs": rows, "smoothness": smooth, "kinematic_state_us": kin_us, "step_parts_us": parts}
    if args.json:
        print(json.dumps(result, indent=2, default=float))
        return 0

    def med(model: str, key: str) -> float:
        vals = [r[model][key] for r in rows if r[model]["success"]]
        return statistics.median(vals) if vals else float("nan")

    print(f"machine: {result['machine']}; medians of {args.reps} runs per plan; {len(rows)} goal pairs\n")
    print("| goals | improved plan [ms] | duration [s] | RTF | attractor plan [ms] | RTF | RRT plan [ms] | duration [s] | RTF | limit stage [ms] |")
    print("|---|---|---|---|---|---|---|---|---|---|")
    for r in rows:
        i, a, b = r["improved"], r["attractor"], r["rrt"]
        if not b["success"]:
            print(f"| {r['goals']} | {i['plan_s'] * 1e3:.0f} | {i['duration_s']:.2f} | {i['rtf']:.0f} | {a['plan_s'] * 1e3:.0f} | {a['rtf']:.0f} | "
                  f"— | — | — | {i['limit_stage_s'] * 1e3:.0f} |")
            continue
        print(f"| {r['goals']} | {i['plan_s'] * 1e3:.0f} | {i['duration_s']:.2f} | {i['rtf']:.0f} | {a['plan_s'] * 1e3:.0f} | {a['rtf']:.0f} | "
              f"{b['plan_s'] * 1e3:.0f} | {b['duration_s']:.2f} | {b['rtf']:.1f} | {i['limit_stage_s'] * 1e3:.0f} |")
    print(f"\nmedian RTF: improved {med('improved', 'rtf'):.0f}× (with the limit stage {med('improved', 'rtf_with_limit_stage'):.0f}×), "
          f"attractor {med('attractor', 'rtf'):.0f}×, RRT {med('rrt', 'rtf'):.1f}×; "
          f"improved {med('improved', 'us_per_step'):.0f} µs per step, of which kinematic_state {kin_us:.1f} µs")
    failed = [f"{r['goals']}: {r['rrt']['reason']}" for r in rows if not r["rrt"]["success"]]
    if failed:
        print("\nRRT not run / failed: " + "; ".join(failed))
    print("\nsmoothness, paper grasp (streamed at 250 Hz, after the limit stage):\n")
    print("| model | duration [s] | converge [s] | peak q̇ [rad/s] | RMS jerk [rad/s³] | SPARC | joint path [rad] | plan [ms] |")
    print("|---|---|---|---|---|---|---|---|")
    for name, m in smooth.items():
        print(f"| {name} | {m['duration']:.2f} | {m['time_to_converge']:.2f} | {m['peak_joint_speed']:.3f} | {m['rms_jerk']:.2f} | "
              f"{m['sparc']:.3f} | {m['joint_path_length']:.3f} | {m['planning_time'] * 1e3:.0f} |")
    print("\ncost of the pieces of one planner step (µs):\n")
    for name, us in parts.items():
        print(f"- {name}: {us:.1f}")
    print("\nprofile of one improved plan (tottime):\n")
    print("\n".join(line for line in buf.getvalue().splitlines() if line.strip())[:3000])
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
