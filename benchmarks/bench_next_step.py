"""Next-step accuracy of scored decoding: on the states of the optimal rollouts of held-out
scenes, how often the model's choice among the feasible steps is an optimal next step.

    PYTHONPATH=$PWD python benchmarks/bench_next_step.py --family bottles --seeds 1000-1004 --adapter none
    PYTHONPATH=$PWD python benchmarks/bench_next_step.py --family bottles --seeds 1000-1004   # the shipped adapter
    PYTHONPATH=$PWD python benchmarks/bench_next_step.py --family bottles --seeds 1000-1004 --random   # the floor
    PYTHONPATH=$PWD python benchmarks/bench_next_step.py --family bottles --seeds 1000-1004 --weights file   # the Q4_1 file as it is

``--random``: the random-feasible policy's expected accuracy, exactly (the share of the offered
steps that are optimal, per state; no model is loaded).

Single-agent prompts (round r of the scene's limit, no feedback). A choice counts as optimal
when the fewest-steps plan from the state after it is one step shorter than from the state
before (several steps can be optimal). Prints one JSON line per state and a summary.
"""

from __future__ import annotations

import argparse
import json
import time

from drma_hw.description import load_description
from drma_sim.families import generate_scene

from drma_agents.dialogue import scored_options
from drma_agents.parse import parse_plan, parse_turn
from drma_agents.planners import single_agent_step
from drma_agents.providers.embedded import EmbeddedClient
from drma_agents.search import fewest_steps
from drma_agents.solvable import ValidatedSearch
from drma_agents.skills import apply_step
from drma_agents.world import initial_state


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--family", default="bottles")
    ap.add_argument("--seeds", default="1000-1004")
    ap.add_argument("--adapter", default=None, help="GGUF LoRA, none, or the shipped one (default)")
    ap.add_argument("--threads", type=int, default=1)
    ap.add_argument("--part-by-part", action="store_true", help="score the options part by part (left arm, then right) instead of in full")
    ap.add_argument("--weights", choices=("f16", "file"), default=None, help="the default model's F16 copy (default) or its Q4_1 file as it is")
    ap.add_argument("--random", action="store_true", help="the random-feasible policy's expected accuracy instead of a model's")
    args = ap.parse_args()
    a, _, b = args.seeds.partition("-")
    desc = load_description(None)
    client = None if args.random else EmbeddedClient(adapter=args.adapter, n_threads=args.threads, exhaustive=not args.part_by_part, weights=args.weights)
    hits = n = 0
    lat = []
    for seed in range(int(a), int(b or a) + 1):
        layout = generate_scene(args.family, seed, desc, solver=ValidatedSearch(desc)).layout
        state = initial_state(layout)
        plan = fewest_steps(layout, start=state, max_steps=max(layout.max_steps, 16)).plan or ()
        for r, best in enumerate(plan, 1):
            limit = max(layout.max_steps, 16)
            left = len(fewest_steps(layout, start=state, max_steps=limit).plan or ())
            options = scored_options(layout, state, r, True)
            if client is None:  # every option checked: the chance that a uniform pick is optimal
                good = [fewest_steps(layout, start=apply_step(layout, state, parse_plan(parse_turn(o).plan, r)), max_steps=limit).plan for o in options]
                share = sum(g is not None and len(g) == left - 1 for g in good) / len(options)
                hits, n = hits + share, n + 1
                print(json.dumps({"seed": seed, "round": r, "options": len(options), "optimal_share": round(share, 3)}), flush=True)
                state = apply_step(layout, state, best)
                continue
            t0 = time.perf_counter()
            step = single_agent_step(client, layout, state, r)  # the options above, scored on the single-agent prompt
            lat.append(time.perf_counter() - t0)
            after = fewest_steps(layout, start=apply_step(layout, state, step), max_steps=limit).plan
            ok = after is not None and len(after) == left - 1
            hits, n = hits + ok, n + 1
            print(json.dumps({"seed": seed, "round": r, "chosen": str(step), "optimum": str(best), "optimal": ok, "latency_s": round(lat[-1], 2)}), flush=True)
            state = apply_step(layout, state, best)
    lat.sort()
    print(
        json.dumps(
            {
                "adapter": "random" if client is None else str(client.adapter),
                "weights": None if client is None else client.weights,
                "states": n,
                "optimal": round(hits, 2),
                "accuracy": round(hits / max(n, 1), 3),
                "median_latency_s": round(lat[len(lat) // 2], 2) if lat else None,
            }
        )
    )


if __name__ == "__main__":
    main()
