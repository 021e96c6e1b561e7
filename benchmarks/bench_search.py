"""Time of the fewest-steps search (the optimum) on generated scenes: the large ones of
each family (6 bottles of 3 kinds, 5 blocks), over held-out seeds.

    PYTHONPATH=$PWD python benchmarks/bench_search.py --seeds 1000-1019 [--heuristic tight] [--json out.json]

Scenes are generated without their own solvability search (``solve=False``) so that only the
search being measured runs; the search limit is the generators' (40 steps). Reports the
median and the maximum wall time per family, N, the optimum lengths and states expanded.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import time
from statistics import median

from drma_agents.search import HEURISTICS, fewest_steps
from drma_hw.description import load_description
from drma_sim.errors import SceneError
from drma_sim.families import SEARCH_LIMIT, generate_scene
from drma_sim.scene_spec import Reach

CASES = {"bottles-6": ("bottles", {"bottles": 6, "kinds": 3}), "blocks-5": ("blocks", {"blocks": 5})}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seeds", default="1000-1019", help="A-B, inclusive")
    ap.add_argument("--heuristic", choices=HEURISTICS, default="tight")
    ap.add_argument("--cases", default=",".join(CASES))
    ap.add_argument("--json", default=None)
    args = ap.parse_args()
    lo, hi = (int(x) for x in args.seeds.split("-"))
    desc = load_description()
    reach = Reach.of(desc)
    out = {"machine": f"{platform.processor() or platform.machine()}, {os.cpu_count()} CPUs, Python {platform.python_version()}",
           "heuristic": args.heuristic, "seeds": args.seeds, "cases": {}}
    for case in args.cases.split(","):
        family, options = CASES[case]
        times, steps, expanded, skipped = [], [], [], []
        for seed in range(lo, hi + 1):
            try:
                layout = generate_scene(family, seed, desc, solve=False, reach=reach, **options).layout
            except SceneError as exc:  # the generator found no draw for this seed: not a search case
                skipped.append(seed)
                print(f"{case} seed {seed}: not generated ({exc})", flush=True)
                continue
            t0 = time.perf_counter()
            res = fewest_steps(layout, max_steps=SEARCH_LIMIT, heuristic=args.heuristic)
            times.append(time.perf_counter() - t0)
            steps.append(res.steps)
            expanded.append(res.expanded)
            print(f"{case} seed {seed}: optimum {res.steps} steps, {res.expanded} states expanded, {times[-1]:.2f} s", flush=True)
        out["cases"][case] = {"n": len(times), "median_s": median(times), "max_s": max(times), "optimum_steps": steps, "expanded": expanded,
                              "not_generated": skipped}
        print(f"== {case}: N {len(times)}, median {median(times):.2f} s, max {max(times):.2f} s, "
              f"optimum {min(s or 0 for s in steps)}-{max(s or 0 for s in steps)} steps")
    print(out["machine"])
    if args.json:
        with open(args.json, "w", encoding="utf-8") as f:
            json.dump(out, f, indent=2)


if __name__ == "__main__":
    main()
