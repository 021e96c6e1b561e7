"""Evaluation metrics of the paper (Tables 4 and 5) over a group of trials.

- ASR: task success rate (fraction of trials that reached the goal);
- ANS: average number of executed steps;
- ANP: average number of planning iterations (replans included);
- AET: average wall-clock time of a trial (dialogue + validation + execution; with the
  symbolic environment the execution itself takes no time, so AET is planning time).

Averages are over all trials of the group, failed ones included (a failed trial counts the
steps and plans it spent), as the paper's 10-step cap implies.
"""

from __future__ import annotations

from dataclasses import dataclass
from statistics import mean
from typing import Sequence

from .runner import TrialResult


@dataclass(frozen=True)
class GroupMetrics:
    scene: str
    mode: str
    feedback: bool
    masked: bool
    trials: int
    asr: float
    ans: float
    anp: float
    aet_s: float
    tokens_per_s: float  # completion tokens per second of LLM time

    def row(self) -> list[str]:
        return [self.scene, self.mode, "yes" if self.feedback else "no", "on" if self.masked else "off", str(self.trials),
                f"{100 * self.asr:.0f}%", f"{self.ans:.1f}", f"{self.anp:.1f}", f"{self.aet_s:.1f} s", f"{self.tokens_per_s:.0f}"]

    HEADER = ["task", "mode", "feedback", "masking", "N", "ASR", "ANS", "ANP", "AET", "tok/s"]


def group_metrics(trials: Sequence[TrialResult]) -> GroupMetrics:
    """ASR/ANS/ANP/AET of trials that share scene, mode, feedback and masking."""
    if not trials:
        raise ValueError("no trials to summarise")
    first = trials[0]
    llm_s = sum(t.llm_s for t in trials)
    return GroupMetrics(
        first.scene, first.mode, first.feedback, first.masked, len(trials),
        asr=mean(1.0 if t.success else 0.0 for t in trials), ans=mean(t.steps for t in trials), anp=mean(t.plans for t in trials),
        aet_s=mean(t.elapsed_s for t in trials), tokens_per_s=(sum(t.completion_tokens for t in trials) / llm_s) if llm_s > 0 else 0.0,
    )
