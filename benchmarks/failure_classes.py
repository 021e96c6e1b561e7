"""What the planner did wrong, counted from the transcripts of a finished `drma-hw bench` folder.

Every accepted step of every trial is compared with the scene's goal (the ``run_start``
record's layout) and the observation before the step (what each arm holds, where it is):

- *carry to a wrong location*: a Move To, holding an object, to a location that is neither the
  object's goal nor a hand-over area (one both arms reach that is no object's goal);
- *place in a wrong location*: a Place there;
- *re-grasp own hand-over*: an arm grasps the object it itself put in a hand-over area;
- *grasp from its goal*: an object already at its goal is picked up again.

Counts are given per group (llm, mode, feedback) and separately for solved and failed trials:
events, and how many trials show the event at least once. Families whose goals are not
location names (blocks stacks) are skipped with a note.

    python benchmarks/failure_classes.py runs/bench-heldout
"""

from __future__ import annotations

import argparse
import csv
import json
from collections import Counter, defaultdict
from pathlib import Path
from typing import Any

CARRY, PLACE, REGRASP, FROM_GOAL = "carry to a wrong location", "place in a wrong location", "re-grasp own hand-over", "grasp from its goal"


def trial_events(records: list[dict[str, Any]]) -> Counter[str] | None:
    """The events of one trial's transcript records; None if its goals are not locations."""
    layout = records[0]["layout"]
    names = {loc["name"] for loc in layout["locations"]}
    goal: dict[str, str] = layout["goal"]
    if not all(isinstance(g, str) and g in names for g in goal.values()):
        return None
    # Hand-over areas: reached by both arms and no object's goal (a tray both arms reach is
    # still the wrong place for another tray's object).
    shared = {loc["name"] for loc in layout["locations"] if set(loc["reachable_by"]) >= {"left", "right"}} - set(goal.values())
    where = {o["name"]: o["location"] for o in layout["objects"]}
    put_by: dict[str, str] = {}
    events: Counter[str] = Counter()
    obs: dict[str, Any] = {}
    for rec in records:
        if rec["type"] == "observation":
            obs = rec
        elif rec["type"] == "step" and rec["ok"]:
            for arm in ("left", "right"):
                action: str = rec["plan"][f"{arm}_arm"]
                held, at = obs["holding"][arm], obs["arms_at"][arm]
                if action == "Place" and held:
                    where[held] = at
                    if at in shared:
                        put_by[held] = arm
                    elif at != goal[held]:
                        events[PLACE] += 1
                elif action.startswith("Move To ") and held:
                    if action.removeprefix("Move To ") not in shared | {goal[held]}:
                        events[CARRY] += 1
                elif action.startswith("Grasp "):
                    obj = action.removeprefix("Grasp ")
                    if where.get(obj) == goal.get(obj):
                        events[FROM_GOAL] += 1
                    elif where.get(obj) in shared and put_by.get(obj) == arm:
                        events[REGRASP] += 1
    return events


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("bench", type=Path, nargs="+", help="folders `drma-hw bench -o` wrote (each holds trials.csv)")
    args = ap.parse_args()
    # (group, solved) -> (events, trials showing the event, trials)
    events: dict[tuple[tuple[str, str, str], bool], Counter[str]] = defaultdict(Counter)
    showing: dict[tuple[tuple[str, str, str], bool], Counter[str]] = defaultdict(Counter)
    trials: Counter[tuple[tuple[str, str, str], bool]] = Counter()
    skipped = 0
    for bench in args.bench:
        with open(bench / "trials.csv", newline="", encoding="utf-8") as f:
            for row in csv.DictReader(f):
                path = Path(row["out"]) / "transcript.jsonl"
                if not path.is_file():
                    continue
                records = [json.loads(line) for line in path.read_text(encoding="utf-8").splitlines()]
                got = trial_events(records)
                if got is None:
                    skipped += 1
                    continue
                key = ((row["llm"], row["mode"], row["feedback"]), row["success"] == "True")
                trials[key] += 1
                events[key].update(got)
                showing[key].update(set(got))
    for (group, solved), n in sorted(trials.items()):
        counts = ", ".join(f"{name}: {events[(group, solved)][name]} in {showing[(group, solved)][name]}" for name in (CARRY, PLACE, REGRASP, FROM_GOAL))
        print(f"{' '.join(group):28s} {'solved' if solved else 'failed'} {n:3d} trials | {counts}")
    if skipped:
        print(f"{skipped} trials skipped: their goals are not location names")


if __name__ == "__main__":
    main()
