"""What the planner did wrong, counted from the transcripts of a finished `drma-hw bench` folder.

Every accepted step of every trial is compared with the scene's goal (the ``run_start``
record's layout) and the observation before the step (what each arm holds, where it is):

- *carry to a wrong location*: a Move To, holding an object, to a location that is neither the
  object's goal nor a hand-over area (one both arms reach that is no object's goal);
- *place in a wrong location*: a Place there;
- *re-grasp own hand-over*: an arm grasps the object it itself put in a hand-over area;
- *grasp from its goal*: an object already at its goal is picked up again.

Counts are given per group (llm, mode, feedback) and separately for solved and failed trials:
events, and how many trials show the event at least once. The state before each step is the
one the runner saw (``world.state_from_observation`` on the transcript's observation) and the
step is parsed as the runner parsed it, so the counts hold for every backend. Scored decoding
never offers a grasp from the goal; other providers can make one.

    python benchmarks/failure_classes.py runs/bench-heldout
"""

from __future__ import annotations

import argparse
import csv
from collections import Counter, defaultdict
from pathlib import Path
from typing import Any

from drma_agents.parse import parse_plan
from drma_agents.skills import Skill
from drma_agents.transcript import layout_from_dict, read_transcript
from drma_agents.world import SIDES, Observation, WorldState, state_from_observation

CARRY, PLACE, REGRASP, FROM_GOAL = "carry to a wrong location", "place in a wrong location", "re-grasp own hand-over", "grasp from its goal"


def trial_events(records: list[dict[str, Any]]) -> Counter[str]:
    """The events of one trial's transcript records (:func:`read_transcript`)."""
    layout = layout_from_dict(records[0]["layout"])
    goal = layout.goal
    # Hand-over areas: reached by both arms and no object's goal (a tray both arms reach is
    # still the wrong place for another tray's object).
    handover = {loc.name for loc in layout.locations if set(loc.reachable_by) >= set(SIDES)} - set(goal.values())
    put_by: dict[str, str] = {}  # object -> the arm that put it in a hand-over area
    events: Counter[str] = Counter()
    state: WorldState | None = None
    for rec in records:
        if rec["type"] == "observation":
            obs = Observation({k: tuple(v) for k, v in rec["objects"].items()}, rec["holding"], arms_at=rec.get("arms_at") or {})
            state = state_from_observation(layout, obs, state)
        elif rec["type"] == "step" and rec["ok"] and state is not None:
            plan = parse_plan({**rec["plan"], "round": rec["round"]}, rec["round"])
            for side in SIDES:
                action, arm = plan.action(side), state.arm(side)
                if action.skill is Skill.PLACE and arm.holding:
                    if arm.at in handover:
                        put_by[arm.holding] = side
                    elif arm.at != goal[arm.holding]:
                        events[PLACE] += 1
                elif action.skill is Skill.MOVE_TO and arm.holding:
                    if action.target not in handover | {goal[arm.holding]}:
                        events[CARRY] += 1
                elif action.skill is Skill.GRASP and action.target in goal:
                    where = state.obj(action.target).location
                    if where == goal[action.target]:
                        events[FROM_GOAL] += 1
                    elif where in handover and put_by.get(action.target) == side:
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
    for bench in args.bench:
        with open(bench / "trials.csv", newline="", encoding="utf-8") as f:
            for row in csv.DictReader(f):
                path = Path(row["out"]) / "transcript.jsonl"
                if not path.is_file():
                    continue
                got = trial_events(read_transcript(path))
                key = ((row["llm"], row["mode"], row["feedback"]), row["success"] == "True")
                trials[key] += 1
                events[key].update(got)
                showing[key].update(set(got))
    for (group, solved), n in sorted(trials.items()):
        counts = ", ".join(f"{name}: {events[(group, solved)][name]} in {showing[(group, solved)][name]}" for name in (CARRY, PLACE, REGRASP, FROM_GOAL))
        print(f"{' '.join(group):28s} {'solved' if solved else 'failed'} {n:3d} trials | {counts}")


if __name__ == "__main__":
    main()
