"""``drma-hw replay TRANSCRIPT``: re-run a run's transcript deterministically and check that
every prompt, verdict and step comes out the same (a twin or robot run replays against its
recorded observations and step outcomes: :mod:`drma_agents.replay`)."""

from __future__ import annotations

import argparse
from pathlib import Path

from ._common import emit, robot_description


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("replay", help="re-run a run's transcript and check it is reproduced exactly (a twin or robot run against its recorded observations)")
    p.add_argument("transcript", type=Path, help="transcript.jsonl of a `drma-hw run` (any backend)")
    p.add_argument("-o", "--out", type=Path, default=None, metavar="FILE", help="write the replay's own transcript here")
    p.set_defaults(func=cmd_replay)


def cmd_replay(args: argparse.Namespace) -> int:
    from drma_agents.replay import replay

    rep = replay(args.transcript, robot_description(args), args.out)
    r = rep.result
    text = (
        f"replayed {args.transcript} against the {rep.against}: identical ({rep.compared} prompts, verdicts and steps compared)\n"
        f"{r.scene} ({r.mode}): {'SUCCESS' if r.success else 'not done'} after {r.steps} steps, {r.plans} plans"
        + (f"\nreplay transcript: {rep.output}" if rep.output else "")
    )
    emit(args, {"identical": True, "compared": rep.compared, "result": r.as_dict(), "recorded": rep.recorded, "against": rep.against}, text)
    return 0
