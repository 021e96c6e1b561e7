"""Median LLM time per dialogue round of a finished `drma-hw bench` folder, per group.

A round here is one planning attempt: every LLM call the planner made for it (the DRMA
opener and closer, or the single planner's one call), summed from the ``llm_call`` records
of each trial's transcript. Prints one line per group (llm, mode, feedback) with the number
of rounds and the median, 10th and 90th percentile seconds; then the same for the rounds in
which the model had a choice (a scored call with more than one option, or a generated call):
a scored call with a single option is answered without the model and takes no time.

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
    chosen: dict[tuple[str, str, str], list[float]] = defaultdict(list)
    with open(args.bench / "trials.csv", newline="", encoding="utf-8") as f:
        for row in csv.DictReader(f):
            per: dict[tuple[int, int], float] = defaultdict(float)
            choice: set[tuple[int, int]] = set()
            path = Path(row["out"]) / "transcript.jsonl"
            if not path.is_file():
                continue
            for line in path.read_text(encoding="utf-8").splitlines():
                rec = json.loads(line)
                if rec.get("type") == "llm_call":
                    key = (rec["round"], rec["attempt"])
                    per[key] += rec["latency_s"]
                    if rec.get("options") is None or len(rec["options"]) > 1:
                        choice.add(key)
            group = (row["llm"], row["mode"], row["feedback"])
            rounds[group] += per.values()
            chosen[group] += [t for k, t in per.items() if k in choice]
    for label, table in (("all rounds", rounds), ("rounds with a choice", chosen)):
        for (llm, mode, fb), xs in sorted(table.items()):
            if not xs:
                continue
            q = statistics.quantiles(xs, n=10) if len(xs) > 1 else [xs[0]] * 9
            print(
                f"{llm:10s} {mode:6s} feedback={fb:5s} {label:20s} rounds={len(xs):4d} "
                f"median={statistics.median(xs):.2f} s  p10={q[0]:.2f} s  p90={q[-1]:.2f} s"
            )


if __name__ == "__main__":
    main()
