"""Deterministic replay of a transcript.

The recorded replies become a ``script`` provider (in call order, each tagged with the agent
that said it); the run is rebuilt from the transcript's own record of the scene layout,
mode, feedback switch, masking, K, T, turns and sampling settings, and re-run on the
symbolic world. Every prompt, verdict and executed step must come out identical; the first
difference is reported. (A transcript recorded on the twin or the robot replays its planning
and validation; execution outcomes there came from physics and are compared as recorded.)
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Any

from drma_hw.description import RobotDescription

from .dialogue import LLMSettings
from .errors import TranscriptError
from .planners import DRMAPlanner, SingleAgentPlanner
from .providers.script import ScriptReplies
from .runner import RunConfig, TrialResult, run_task
from .session import symbolic_world
from .transcript import Transcript, layout_from_dict, read_transcript

COMPARED = {"llm_call": ("agent", "messages", "schema", "seed", "round", "attempt", "turn"),
            "verdict": ("round", "attempt", "ok", "stage", "reason"),
            "step": ("round", "plan", "ok", "reason")}


@dataclass
class ReplayReport:
    result: TrialResult
    recorded: dict[str, Any]  # the original run_end result
    compared: int  # records compared
    output: Path | None


def replay(path: str | Path, desc: RobotDescription, output: str | Path | None = None) -> ReplayReport:
    """Re-run a transcript; raises :class:`TranscriptError` at the first divergence."""
    records = read_transcript(path)
    start = records[0]
    layout = layout_from_dict(start["layout"])
    calls = [r for r in records if r["type"] == "llm_call"]
    replies = ScriptReplies([{"content": c["reply"], "agent": c["agent"]} for c in calls], source=f"{path} (recorded replies)")
    s = start.get("settings") or {}
    settings = LLMSettings(seed=int(s.get("seed", 0)), temperature=float(s.get("temperature", 0.0)),
                           max_tokens=int(s.get("max_tokens", 160)), masked=bool(s.get("masked", False)),
                           decoding=str(s.get("decoding", "free")))
    if start["mode"] == "drma":
        planner = DRMAPlanner(replies.client("left_arm"), replies.client("right_arm"), settings, int(start.get("max_turns") or 4))
    elif start["mode"] == "single":
        planner = SingleAgentPlanner(replies.client("central"), settings)
    else:
        raise TranscriptError(f"{path}: unknown planning mode {start['mode']!r}")
    validator, env = symbolic_world(desc, layout)
    tr = Transcript(output)
    try:
        result = run_task(layout, planner, validator, env, RunConfig(int(start["max_replans"]), int(start["max_rounds"]), bool(start["feedback"])), tr,
                          meta={**(start.get("meta") or {}), "replay_of": str(path)})
    finally:
        tr.close()
    compared = 0
    for kind, keys in COMPARED.items():
        old = [r for r in records if r["type"] == kind]
        new = tr.of_type(kind)
        for i, (a, b) in enumerate(zip(old, new)):
            for k in keys:
                if a.get(k) != b.get(k):
                    raise TranscriptError(f"replay diverged at {kind} #{i + 1} (round {a.get('round')}): {k} was {str(a.get(k))[:200]!r}, now {str(b.get(k))[:200]!r}")
            compared += 1
        if len(old) != len(new):
            raise TranscriptError(f"replay diverged: the transcript has {len(old)} {kind} records, the replay {len(new)}")
    end = next((r for r in reversed(records) if r["type"] == "run_end"), None)
    return ReplayReport(result, end["result"] if end else {}, compared, Path(output) if output else None)
