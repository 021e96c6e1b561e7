"""What a task has been through, so that scored decoding keeps out of circles.

The small tuned model, left to itself, goes round in circles: it carries an object from tray
to tray, or sets it down and takes it back, until the round limit (the main failure class of
the held-out benchmarks, ``docs/benchmark.md``). Two rules keep the options it scores out of
them:

- a step already executed from a situation is not offered again when the task is back in
  that situation (it led round in a circle last time);
- a step the skill rules predict to lead back to a situation the task has already been in is
  not offered, unless every option would: the steps since then were wasted, and a
  fewest-steps plan never visits a situation twice.

A situation is :meth:`WorldState.situation` (who holds what, where each arm and object is;
no positions). Decodings that generate freely are not constrained by it; the validator still
checks whatever is chosen.
"""

from __future__ import annotations

from dataclasses import dataclass, field

from drma_hw.scene import SceneLayout

from .dialogue import scored_steps
from .skills import StepPlan, apply_step
from .world import WorldState


@dataclass
class History:
    """The situations one task has been in and the steps executed from each."""

    visited: set[tuple] = field(default_factory=set)
    taken: dict[tuple, list[StepPlan]] = field(default_factory=dict)

    def arrive(self, state: WorldState) -> None:
        """Record that the task is in ``state``'s situation (once per observation)."""
        self.visited.add(state.situation())

    def took(self, state: WorldState, step: StepPlan) -> None:
        """Record that ``step`` was executed from ``state``."""
        self.taken.setdefault(state.situation(), []).append(step)

    def excluded(self, layout: SceneLayout, state: WorldState, refused: tuple[StepPlan, ...] = ()) -> tuple[StepPlan, ...]:
        """The steps scored decoding does not offer in ``state``: ``refused`` (the validator's
        refusals in this state), the steps already taken from this situation, and those that
        lead back to a visited situation unless that would leave nothing to offer."""
        out = (*refused, *self.taken.get(state.situation(), ()))
        offered = scored_steps(layout, state, out)
        back = tuple(s for s in offered if apply_step(layout, state, s).situation() in self.visited)
        return (*out, *back) if len(back) < len(offered) else out
