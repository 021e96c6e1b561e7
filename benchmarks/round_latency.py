"""Median LLM time per dialogue round of a finished `drma-hw bench` folder, per group.

A round here is one planning attempt: every LLM call the planner made for it (the DRMA
opener and closer, or the single planner's one call), summed from the ``llm_call`` records
of each trial's transcript. Prints one line per group (llm, mode, feedback) with the number
of rounds and the median, 10th and 90th percentile seconds.

    python benchmarks/round_latency.py runs/bench-heldout
"""

from __future__ import annotations

import argparse
import csv
import json
import statistics
from collections import defaultdict
from pathlib import Path


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("bench", type=Path, help="the folder `drma-hw bench -o` wrote (holds trials.csv)")
    args = ap.parse_args()
    rounds: dict[tuple[str, str, str], list[float]] = defaultdict(list)
    with open(args.bench / "trials.csv", newline="", encoding="utf-8") as f:
        for row in csv.DictReader(f):
            per: dict[tuple[int, int], float] = defaultdict(float)
            path = Path(row["out"]) / "transcript.jsonl"
            if not path.is_file():
                continue
            for line in path.read_text(encoding="utf-8").splitlines():
                rec = json.loads(line)
                if rec.get("type") == "llm_call":
                    per[(rec["round"], rec["attempt"])] += rec["latency_s"]
            rounds[(row["llm"], row["mode"], row["feedback"])] += per.values()
    for (llm, mode, fb), xs in sorted(rounds.items()):
        q = statistics.quantiles(xs, n=10) if len(xs) > 1 else [xs[0]] * 9
        print(f"{llm:10s} {mode:6s} feedback={fb:5s} rounds={len(xs):4d} median={statistics.median(xs):.2f} s  p10={q[0]:.2f} s  p90={q[-1]:.2f} s")


if __name__ == "__main__":
    main()
