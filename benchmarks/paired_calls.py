"""Per-call LLM latency of two `drma-hw bench` folders of the same seeds, call by call.

Calls are matched by trial, round, attempt and turn; only calls in which the model had a
choice (a generated reply, or a scored one with more than one option) count. Prints the
number matched, how many got the same reply, each side's median and the median of the
per-call ratios (second / first). Run both benches alternately on one machine: a shared host
drifts by ~10 % within minutes, and matched ratios cancel what the two runs share.

    python benchmarks/paired_calls.py runs/before runs/after
"""

from __future__ import annotations

import argparse
import csv
import json
import statistics
from pathlib import Path


def calls(bench: Path) -> dict[tuple[str, int, int, int], tuple[float, str]]:
    """(trial, round, attempt, turn) -> (latency s, reply) of every call with a choice."""
    out = {}
    with open(bench / "trials.csv", newline="", encoding="utf-8") as f:
        for row in csv.DictReader(f):
            path = Path(row["out"]) / "transcript.jsonl"
            if not path.is_file():
                continue
            for line in path.read_text(encoding="utf-8").splitlines():
                rec = json.loads(line)
                if rec.get("type") == "llm_call" and (rec.get("options") is None or len(rec["options"]) > 1):
                    out[(Path(row["out"]).name, rec["round"], rec["attempt"], rec["turn"])] = (rec["latency_s"], rec["reply"])
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("first", type=Path)
    ap.add_argument("second", type=Path)
    args = ap.parse_args()
    a, b = calls(args.first), calls(args.second)
    keys = sorted(set(a) & set(b))
    if len(keys) < 2:
        raise SystemExit(f"only {len(keys)} calls in both folders: are they benches of the same seeds?")
    ratios = [b[k][0] / a[k][0] for k in keys]
    q = statistics.quantiles(ratios, n=10)
    print(
        f"{len(keys)} calls matched ({len(a)}, {len(b)}); same reply {sum(a[k][1] == b[k][1] for k in keys)}; "
        f"median {statistics.median(a[k][0] for k in keys):.3f} s vs {statistics.median(b[k][0] for k in keys):.3f} s; "
        f"median ratio {statistics.median(ratios):.3f} (p10 {q[0]:.2f}, p90 {q[-1]:.2f})"
    )


if __name__ == "__main__":
    main()
