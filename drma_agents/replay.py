"""Deterministic replay of a transcript.

The recorded replies become a ``script`` provider (in call order, each tagged with the agent
that said it); the run is rebuilt from the transcript's own record of the scene layout,
mode, feedback switch, masking, K, T, turns and sampling settings, and re-run. Every prompt,
verdict and executed step must come out identical; the first difference is reported.

What the steps are executed on depends on where the run was recorded:

- on the symbolic world (``run --backend symbolic``): the symbolic world again, so the
  replay checks the skill model's outcomes too;
- on the twin or the robot: :class:`RecordedEnvironment`, which hands the runner each
  round's recorded observation (object centres and held objects as physics reported them,
  the measured joints) and each step's recorded outcome. A step that failed physically
  fails again, and the validator sees the configuration the robot really had, so the replay
  follows the recorded run instead of diverging where physics and the skill model differ.
  The validator is rebuilt with the recorded control period and motion timing.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from drma_hw.description import RobotDescription

from .dialogue import LLMSettings
from .environment import StepOutcome
from .errors import ProviderError, TranscriptError
from .planners import DRMAPlanner, SingleAgentPlanner
from .providers.script import ScriptReplies
from .runner import RunConfig, TrialResult, run_task
from .session import symbolic_world
from .skills import StepPlan
from .transcript import Transcript, layout_from_dict, read_transcript
from .validation import Keyframes, MotionCheckFactory, SceneKinematics, Validator, attractor_motion_check, with_timing
from .world import Observation

log = logging.getLogger(__name__)

COMPARED = {
    "llm_call": ("agent", "messages", "schema", "seed", "round", "attempt", "turn"),
    "verdict": ("round", "attempt", "ok", "stage", "reason"),
    "step": ("round", "plan", "ok", "reason"),
}


@dataclass
class ReplayReport:
    result: TrialResult
    recorded: dict[str, Any]  # the original run_end result
    compared: int  # records compared
    output: Path | None
    against: str = "symbolic world"  # or "recorded observations" (a twin or robot run)


@dataclass
class RecordedEnvironment:
    """The environment a transcript was recorded on, played back: the runner's
    ``observe()``, ``execute()`` and ``success()`` get the recorded answers in order. Asking
    for a step other than the one recorded is a divergence (:class:`TranscriptError`)."""

    observations: list[dict[str, Any]]
    steps: list[dict[str, Any]]  # executed step records (those with a plan), in order
    successes: list[bool]  # the success verdict at the end of each round
    source: str = "the transcript"
    _counts: dict[str, int] = field(default_factory=lambda: {"observe": 0, "execute": 0, "success": 0})

    def _next(self, kind: str, items: list[Any]) -> Any:
        i = self._counts[kind]
        if i >= len(items):
            raise TranscriptError(f"replay diverged: the run asked to {kind} a {i + 1}th time, {self.source} recorded {len(items)}")
        self._counts[kind] = i + 1
        return items[i]

    def observe(self) -> Observation:
        rec = self._next("observe", self.observations)
        q = rec.get("q")
        return Observation(
            objects={k: tuple(float(c) for c in v) for k, v in (rec.get("objects") or {}).items()},
            holding=dict(rec.get("holding") or {}),
            q=None if q is None else np.asarray(q, dtype=float),
            arms_at=dict(rec.get("arms_at") or {}),
        )

    def execute(self, plan: StepPlan, keyframes: Keyframes | None) -> StepOutcome:
        rec = self._next("execute", self.steps)
        if rec.get("plan") != plan.as_dict():
            raise TranscriptError(
                f"replay diverged at step {self._counts['execute']} (round {rec.get('round')}): recorded {rec.get('plan')}, now {plan.as_dict()}"
            )
        return StepOutcome(bool(rec.get("ok")), str(rec.get("reason") or ""), float(rec.get("duration_s") or 0.0))

    def success(self) -> bool:
        return bool(self._next("success", self.successes))


def _field(rec: dict[str, Any], key: str, what: str, path: str | Path) -> Any:
    try:
        return rec[key]
    except KeyError:
        raise TranscriptError(f"{path}: the {what} record has no {key!r} field; the transcript is incomplete or was edited") from None


def _motion_check(meta: dict[str, Any]) -> MotionCheckFactory:
    """The validator's motion check as the recorded run timed it (control period, dwell and
    the [motion] timing); the default attractor check when the transcript does not say."""
    timing = meta.get("motion_timing") or {}
    if meta.get("period_s") is None or not timing:
        return attractor_motion_check
    from drma_hw.motion.step import MotionTiming
    from drma_hw.motion.timescale import TimeScaling

    # A transcript from before jerk_slack existed was timed with the fixed jerk fraction (slack 0).
    scaling = TimeScaling(timing["timing"], float(timing["speed"]), float(timing["jerk_ratio"]), float(timing.get("jerk_slack", 0.0))).validate()
    return with_timing(MotionTiming(period=float(meta["period_s"]), dwell_s=float(meta.get("dwell_s", 0.3)), scaling=scaling))


def replay(path: str | Path, desc: RobotDescription, output: str | Path | None = None) -> ReplayReport:
    """Re-run a transcript; raises :class:`TranscriptError` at the first divergence."""
    records = read_transcript(path)
    start = records[0]
    layout = layout_from_dict(_field(start, "layout", "run_start", path))
    calls = [r for r in records if r["type"] == "llm_call"]
    replies = ScriptReplies(
        [{"content": _field(c, "reply", "llm_call", path), "agent": _field(c, "agent", "llm_call", path)} for c in calls], source=f"{path} (recorded replies)"
    )
    s = start.get("settings") or {}
    try:
        settings = LLMSettings(
            seed=int(s.get("seed", 0)),
            temperature=float(s.get("temperature", 0.0)),
            max_tokens=int(s.get("max_tokens", 160)),
            masked=bool(s.get("masked", False)),
            decoding=str(s.get("decoding", "free")),
        )
        config = RunConfig(
            int(_field(start, "max_replans", "run_start", path)),
            int(_field(start, "max_rounds", "run_start", path)),
            bool(_field(start, "feedback", "run_start", path)),
        )
        max_turns = int(start.get("max_turns") or 4)
    except (TypeError, ValueError) as exc:
        raise TranscriptError(f"{path}: the run_start record holds a malformed setting ({exc})") from None
    mode = _field(start, "mode", "run_start", path)
    if mode == "drma":
        planner = DRMAPlanner(replies.client("left_arm"), replies.client("right_arm"), settings, max_turns)
    elif mode == "single":
        planner = SingleAgentPlanner(replies.client("central"), settings)
    else:
        raise TranscriptError(f"{path}: unknown planning mode {mode!r}")
    meta = start.get("meta") or {}
    observations = [r for r in records if r["type"] == "observation"]
    physical = meta.get("backend") not in (None, "symbolic")
    if physical and observations:
        validator = Validator(layout, SceneKinematics(desc, layout, motion_check=_motion_check(meta)))
        env: Any = RecordedEnvironment(
            observations,
            [r for r in records if r["type"] == "step" and r.get("plan") is not None],
            [bool(r.get("success")) for r in records if r["type"] == "round_end"],
            str(path),
        )
        against = "recorded observations"
    else:
        if physical:
            log.warning("%s was recorded on %s before observations were kept: replaying on the symbolic world", path, meta.get("backend"))
        validator, env = symbolic_world(desc, layout)
        against = "symbolic world"
    tr = Transcript(output)
    try:
        result = run_task(layout, planner, validator, env, config, tr, meta={**meta, "replay_of": str(path)})
    except ProviderError as exc:  # the recorded replies ran out or came in another order: the dialogue went elsewhere
        raise TranscriptError(f"replay diverged: {exc}") from None
    finally:
        tr.close()
    compared = 0
    for kind, keys in COMPARED.items():
        old = [r for r in records if r["type"] == kind]
        new = tr.of_type(kind)
        for i, (a, b) in enumerate(zip(old, new)):
            for k in keys:
                if a.get(k) != b.get(k):
                    raise TranscriptError(
                        f"replay diverged at {kind} #{i + 1} (round {a.get('round')}): {k} was {str(a.get(k))[:200]!r}, now {str(b.get(k))[:200]!r}"
                    )
            compared += 1
        if len(old) != len(new):
            raise TranscriptError(f"replay diverged: the transcript has {len(old)} {kind} records, the replay {len(new)}")
    end = next((r for r in reversed(records) if r["type"] == "run_end"), None)
    return ReplayReport(result, end.get("result", {}) if end else {}, compared, Path(output) if output else None, against)
