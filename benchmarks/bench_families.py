"""Sweep the task families: every seed generates, is solvable in its step limit, and its
optimum passes full validation. Figures for docs/scenes.md.

    python benchmarks/bench_families.py --seeds 0-199 --motion-check straight -o bench-families.json
    python benchmarks/bench_families.py --seeds 0-49 --motion-check attractor

Per family (default options) and seed: generation time and draws, the optimum and the step
limit, hand-overs, and whether every step of the optimal plan passes the validator (IK and
collisions at the key poses; the motions checked along the straight joint line, or along the
attractor path ``drma-hw run`` executes) and reaches the goal. Prints a Markdown table.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import statistics
import time
from collections import Counter
from pathlib import Path


def _range(text: str) -> range:
    a, _, b = text.partition("-")
    return range(int(a), int(b or a) + 1)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seeds", type=_range, default=_range("0-199"), help="A-B, inclusive (default 0-199)")
    ap.add_argument("--families", default="bottles,blocks,rope")
    ap.add_argument("--motion-check", choices=("straight", "attractor"), default="straight")
    ap.add_argument("-o", "--out", type=Path, default=None, help="per-seed results as JSON")
    args = ap.parse_args()

    from drma_agents.search import fewest_steps
    from drma_agents.session import symbolic_world
    from drma_agents.solvable import ValidatedSearch
    from drma_agents.validation import attractor_motion_check
    from drma_hw.description import load_description
    from drma_sim.families import generate_scene, hand_overs
    from drma_sim.scene_spec import Reach

    desc = load_description()
    reach = Reach.of(desc)
    rows, per_seed = [], []
    for family in args.families.split(","):
        gen_s, val_s, draws, optima, limits, handover, failed = [], [], Counter(), Counter(), Counter(), Counter(), []
        for seed in args.seeds:
            t0 = time.perf_counter()
            try:
                scene = generate_scene(family, seed, desc, solver=ValidatedSearch(desc), reach=reach)
            except Exception as exc:  # noqa: BLE001 — a seed that does not generate is a finding, not a crash
                failed.append((seed, f"generation: {exc}"))
                continue
            t1 = time.perf_counter()
            lay = scene.layout
            src = scene.spec.extra["source"]
            plan = fewest_steps(lay).plan
            ok, why = plan is not None and len(plan) <= lay.max_steps, ""
            if ok:
                validator, env = symbolic_world(desc, lay, motion_check=attractor_motion_check if args.motion_check == "attractor" else None)
                for i, step in enumerate(plan, 1):
                    verdict = validator.validate_plan(step, env.state, env.q)
                    if not verdict.ok:
                        ok, why = False, f"step {i} {step}: {verdict.failure}"
                        break
                    env.execute(step, verdict.keyframes)
                ok = ok and env.success()
            t2 = time.perf_counter()
            gen_s.append(t1 - t0)
            val_s.append(t2 - t1)
            draws[src["attempt"] + 1] += 1
            optima[len(plan) if plan else None] += 1
            limits[lay.max_steps] += 1
            handover[len(hand_overs(lay))] += 1
            if not ok:
                failed.append((seed, why or "no plan within the limit"))
            per_seed.append(
                {
                    "family": family,
                    "seed": seed,
                    "source": src,
                    "max_steps": lay.max_steps,
                    "ok": ok,
                    "why": why,
                    "generate_s": round(t1 - t0, 3),
                    "validate_s": round(t2 - t1, 3),
                }
            )
            print(
                f"{family} {seed}: optimum {len(plan) if plan else None}, limit {lay.max_steps}, {'ok' if ok else 'FAILED ' + why}, "
                f"{t1 - t0:.1f} s + {t2 - t1:.1f} s",
                flush=True,
            )
        n = len(args.seeds)
        rows.append(
            [
                family,
                f"{args.seeds.start}-{args.seeds.stop - 1}",
                str(n),
                f"{n - len(failed)}/{n}",
                f"{statistics.median(gen_s):.2f} / {max(gen_s):.1f}" if gen_s else "-",
                f"{statistics.median(val_s):.2f}" if val_s else "-",
                ", ".join(f"{k}: {v}" for k, v in sorted(optima.items(), key=lambda kv: (kv[0] is None, kv[0]))),
                ", ".join(f"{k}: {v}" for k, v in sorted(limits.items())),
                ", ".join(f"{k}: {v}" for k, v in sorted(handover.items())),
                ", ".join(f"{k}: {v}" for k, v in sorted(draws.items())),
            ]
        )
        for seed, why in failed:
            print(f"  FAILED {family} seed {seed}: {why}")
    head = [
        "family",
        "seeds",
        "N",
        f"optimum valid ({args.motion_check})",
        "generate s (median / max)",
        "validate s (median)",
        "optimum steps: scenes",
        "step limit: scenes",
        "hand-overs: scenes",
        "draws: scenes",
    ]
    print()
    print("| " + " | ".join(head) + " |")
    print("|" + "---|" * len(head))
    for r in rows:
        print("| " + " | ".join(r) + " |")
    print(f"\nmachine: {platform.processor() or platform.machine()}, {os.cpu_count()} CPUs, load {os.getloadavg()[0]:.1f}")
    if args.out:
        args.out.write_text(json.dumps(per_seed, indent=1), encoding="utf-8")


if __name__ == "__main__":
    main()
