"""Time of the fewest-steps search (the optimum) on generated scenes: the large ones of
each family (6 bottles of 3 kinds, 5 blocks), over many seeds.

    PYTHONPATH=$PWD python benchmarks/bench_search.py --seeds 1000-1059 [--heuristic tight] [--json out.json]
    git show main:drma_agents/search.py > /tmp/search_main.py
    PYTHONPATH=$PWD python benchmarks/bench_search.py --seeds 1000-1059 --baseline /tmp/search_main.py --cache /tmp/scenes.pkl

Scenes are generated without their own solvability search (``solver=None``) so that only the
search being measured runs; the search limit is the generators' (40 steps). Reports per
family the median and the maximum wall time, how many scenes took over ``--budget`` seconds,
N, the optimum lengths and states expanded, and the load average before and after.
``--baseline FILE``: another version of ``drma_agents/search.py`` run on the same scenes right
after this one (side by side, so the ratio holds on a shared machine); the report says per
scene whether both found the same number of steps and the same plan. ``--cache FILE``: keep
the generated scenes in a pickle and reuse them (a 6-bottle seed can take the generator a
minute of draws on a loaded machine; the search is what is measured).
"""

from __future__ import annotations

import argparse
import importlib.util
import json
import os
import pickle
import platform
import sys
import time
from statistics import median
from types import ModuleType

from drma_agents.search import HEURISTICS, fewest_steps
from drma_hw.description import load_description
from drma_sim.errors import SceneError
from drma_sim.families import SEARCH_LIMIT, generate_scene
from drma_sim.scene_spec import Reach

CASES = {"bottles-6": ("bottles", {"bottles": 6, "kinds": 3}), "blocks-5": ("blocks", {"blocks": 5})}


def _load_baseline(path: str) -> ModuleType:
    """Import another version of the search module as ``drma_agents._search_baseline`` (its
    relative imports resolve to this tree's skills and world)."""
    spec = importlib.util.spec_from_file_location("drma_agents._search_baseline", path)
    if spec is None or spec.loader is None:
        raise SystemExit(f"--baseline {path}: not a Python file")
    module = importlib.util.module_from_spec(spec)
    sys.modules[spec.name] = module
    spec.loader.exec_module(module)
    return module


def _timed(search, layout, heuristic: str) -> tuple[float, object]:
    t0 = time.perf_counter()
    res = search(layout, max_steps=SEARCH_LIMIT, heuristic=heuristic)
    return time.perf_counter() - t0, res


def _summary(times: list[float], budget: float) -> dict:
    return {"n": len(times), "median_s": median(times), "max_s": max(times), "over_budget": sum(t > budget for t in times)}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seeds", default="1000-1059", help="A-B, inclusive")
    ap.add_argument("--heuristic", choices=HEURISTICS, default="tight")
    ap.add_argument("--cases", default=",".join(CASES))
    ap.add_argument("--budget", type=float, default=5.0, help="s; scenes slower than this are counted")
    ap.add_argument("--baseline", default=None, help="another drma_agents/search.py to time on the same scenes")
    ap.add_argument("--cache", default=None, help="pickle of generated scenes, read if present and extended")
    ap.add_argument("--json", default=None)
    args = ap.parse_args()
    lo, hi = (int(x) for x in args.seeds.split("-"))
    desc = load_description()
    reach = Reach.of(desc)
    baseline = _load_baseline(args.baseline) if args.baseline else None
    cache: dict[tuple[str, int], object] = {}
    if args.cache and os.path.exists(args.cache):
        with open(args.cache, "rb") as f:
            cache = pickle.load(f)
    out = {
        "machine": f"{platform.processor() or platform.machine()}, {os.cpu_count()} CPUs, Python {platform.python_version()}",
        "heuristic": args.heuristic,
        "seeds": args.seeds,
        "baseline": args.baseline,
        "load_before": os.getloadavg(),
        "cases": {},
    }
    for case in args.cases.split(","):
        family, options = CASES[case]
        rows, skipped = [], []
        for seed in range(lo, hi + 1):
            if (case, seed) not in cache:
                try:
                    cache[case, seed] = generate_scene(family, seed, desc, solver=None, reach=reach, **options).layout
                except SceneError as exc:  # the generator found no draw for this seed: not a search case
                    cache[case, seed] = str(exc)
                if args.cache:
                    with open(args.cache, "wb") as f:
                        pickle.dump(cache, f)
            layout = cache[case, seed]
            if isinstance(layout, str):
                skipped.append(seed)
                print(f"{case} seed {seed}: not generated ({layout})", flush=True)
                continue
            dt, res = _timed(fewest_steps, layout, args.heuristic)
            row = {"seed": seed, "s": dt, "steps": res.steps, "expanded": res.expanded}
            line = f"{case} seed {seed}: optimum {res.steps} steps, {res.expanded} states expanded, {dt:.2f} s"
            if baseline is not None:
                bdt, bres = _timed(baseline.fewest_steps, layout, args.heuristic)
                row.update(baseline_s=bdt, baseline_steps=bres.steps, baseline_expanded=bres.expanded, same_plan=bres.plan == res.plan)
                line += (
                    f"; baseline {bres.steps} steps, {bres.expanded} expanded, {bdt:.2f} s"
                    f" ({'same plan' if row['same_plan'] else 'same steps, another plan' if bres.steps == res.steps else 'OTHER STEPS'})"
                )
            rows.append(row)
            print(line, flush=True)
        summary = _summary([r["s"] for r in rows], args.budget)
        summary.update(optimum_steps=[r["steps"] for r in rows], expanded=[r["expanded"] for r in rows], not_generated=skipped, scenes=rows)
        text = (
            f"== {case}: N {summary['n']}, median {summary['median_s']:.3f} s, max {summary['max_s']:.2f} s, "
            f"{summary['over_budget']} over {args.budget:g} s, optimum {min(s or 0 for s in summary['optimum_steps'])}-"
            f"{max(s or 0 for s in summary['optimum_steps'])} steps"
        )
        if baseline is not None:
            base = _summary([r["baseline_s"] for r in rows], args.budget)
            summary["baseline"] = base
            text += (
                f"\n   baseline: median {base['median_s']:.3f} s, max {base['max_s']:.2f} s, {base['over_budget']} over {args.budget:g} s; "
                f"same steps {sum(r['baseline_steps'] == r['steps'] for r in rows)}/{len(rows)}, "
                f"same plan {sum(r['same_plan'] for r in rows)}/{len(rows)}"
            )
        out["cases"][case] = summary
        print(text, flush=True)
    out["load_after"] = os.getloadavg()
    print(out["machine"], f"load average before {out['load_before'][0]:.1f}, after {out['load_after'][0]:.1f}")
    if args.json:
        with open(args.json, "w", encoding="utf-8") as f:
            json.dump(out, f, indent=2)


if __name__ == "__main__":
    main()
