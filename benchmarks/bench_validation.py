"""Benchmark of the validator's safety stage on the bottles-1 optimum (4 steps, symbolic world).

Per step: wall time of ``Validator.validate_plan`` (IK + motion check) and how many
configurations the collision checker was asked about. Works on any revision that has
``drma_agents.session.symbolic_world`` (run it with PYTHONPATH on an old tree to compare).

Run:  .venv/bin/python benchmarks/bench_validation.py [--repeats 3]
Medians over the repeats are printed; figures go to docs/motion.md by hand.
"""

from __future__ import annotations

import argparse
import os
import platform
import statistics
import time

for _var in ("OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ.setdefault(_var, "1")


def run_once() -> list[tuple[str, float, int]]:
    from drma_agents.search import fewest_steps
    from drma_agents.session import symbolic_world
    from drma_hw.description import DEFAULT_DESCRIPTION, load_description
    from drma_sim.scenes import build_scene

    desc = load_description(DEFAULT_DESCRIPTION)
    layout = build_scene("bottles-1", desc, 0).layout
    validator, env = symbolic_world(desc, layout)
    checker = validator.kinematics.checker
    calls = [0]
    original = checker.check

    def counting(q, ignore=()):
        calls[0] += 1
        return original(q, ignore)

    checker.check = counting
    rows = []
    for step in fewest_steps(layout).plan:
        calls[0] = 0
        t0 = time.perf_counter()
        verdict = validator.validate_plan(step, env.state, env.q)
        rows.append((str(step), time.perf_counter() - t0, calls[0]))
        assert verdict.ok, verdict.failure
        env.execute(step, verdict.keyframes)
    return rows


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--repeats", type=int, default=3)
    args = ap.parse_args()
    runs = [run_once() for _ in range(args.repeats)]
    print(f"machine: {platform.machine()}, {os.cpu_count()} cores; N = {args.repeats}")
    for k, (label, _, checks) in enumerate(runs[0]):
        med = statistics.median(r[k][1] for r in runs)
        print(f"{label:60s} {med:7.2f} s  {checks:6d} checks")
    print(f"{'total':60s} {statistics.median(sum(x[1] for x in r) for r in runs):7.2f} s")


if __name__ == "__main__":
    main()
