"""Fewest-steps plan over the skill model: the floor ANS is measured against.

Breadth-first search over joint steps (one action per arm, both in parallel) using exactly
the rules of :func:`drma_agents.skills.check_step`; the first goal state found is at the
minimum depth. Written by hand because the state graph is tiny (a few objects, a few
locations) and must use our own rules verbatim; a general planner (PDDL) would restate them.

Moves that can never shorten a plan are pruned: both arms waiting, ``Reset`` (the goal says
nothing about the arms), an empty-handed ``Move To`` (``Grasp`` approaches on its own) and a
``Move To`` the arm's current location. Pruning them keeps the optimum and cuts the
branching factor several-fold (blocks: seconds instead of tens of seconds).
"""

from __future__ import annotations

from collections import deque
from dataclasses import dataclass
from itertools import product

from drma_hw.scene import SceneLayout

from .skills import Action, Skill, StepPlan, apply_step, candidate_actions, check_arm, check_step
from .world import WorldState, goal_reached, initial_state


@dataclass(frozen=True)
class SearchResult:
    """The optimum: its steps (empty if the start already meets the goal) and search effort."""

    plan: tuple[StepPlan, ...] | None  # None: goal unreachable within max_steps
    expanded: int

    @property
    def steps(self) -> int | None:
        return None if self.plan is None else len(self.plan)


def _useful(state: WorldState, side: str, action: Action) -> bool:
    arm = state.arm(side)
    if action.skill is Skill.RESET:
        return False
    if action.skill is Skill.MOVE_TO:
        return arm.holding is not None and action.target != arm.at
    return True


def fewest_steps(layout: SceneLayout, start: WorldState | None = None, max_steps: int | None = None) -> SearchResult:
    """Breadth-first search for the shortest sequence of joint steps that reaches the goal."""
    start = start if start is not None else initial_state(layout)
    limit = layout.max_steps if max_steps is None else max_steps
    if goal_reached(layout, start):
        return SearchResult((), 0)
    actions = candidate_actions(layout)
    seen = {start.key()}
    frontier: deque[tuple[WorldState, tuple[StepPlan, ...]]] = deque([(start, ())])
    expanded = 0
    while frontier:
        state, path = frontier.popleft()
        if len(path) >= limit:
            continue
        expanded += 1
        own = {side: [a for a in actions if _useful(state, side, a) and not check_arm(layout, state, side, a)] for side in ("left", "right")}
        for la, ra in product(own["left"], own["right"]):
            if la.skill is Skill.WAIT and ra.skill is Skill.WAIT:
                continue
            step = StepPlan(la, ra)
            if check_step(layout, state, step):
                continue
            nxt = apply_step(layout, state, step)
            k = nxt.key()
            if k in seen:
                continue
            seen.add(k)
            if goal_reached(layout, nxt):
                return SearchResult(path + (step,), expanded)
            frontier.append((nxt, path + (step,)))
    return SearchResult(None, expanded)
