"""Fewest-steps plan over the skill model: the floor ANS is measured against.

A* search over joint steps (one action per arm, both in parallel) using exactly the rules
of :func:`drma_agents.skills.check_step`, with an admissible step-count heuristic, so the
first goal state taken from the queue is at the minimum depth. Written by hand because the state graph is tiny (a few objects, a few
locations) and must use our own rules verbatim; a general planner (PDDL) would restate them.

Moves that can never shorten a plan are pruned: both arms waiting, ``Reset`` at home, an
empty-handed ``Move To`` (``Grasp`` approaches on its own) and a ``Move To`` the arm's current
location. Pruning them keeps the optimum and cuts the
branching factor several-fold (blocks: seconds instead of tens of seconds).
"""

from __future__ import annotations

import heapq
from dataclasses import dataclass
from itertools import product

from drma_hw.scene import SceneLayout

from .skills import Action, Skill, StepPlan, apply_step, candidate_actions, check_arm, check_step
from .world import HOME, WorldState, goal_reached, initial_state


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
        return arm.at != HOME
    if action.skill is Skill.MOVE_TO:
        return arm.holding is not None and action.target != arm.at
    return True


def _work_location(state: WorldState, side: str, action: Action) -> str:
    arm = state.arm(side)
    if action.skill is Skill.GRASP:
        return state.obj(action.target).location
    if action.skill is Skill.MOVE_TO:
        return action.target
    if action.skill is Skill.RESET:
        return HOME
    return arm.at


SIDE_BY_SIDE = 0.20  # m of a location's y extent that lets both arms work in it at once


def _roomy(layout: SceneLayout, name: str) -> bool:
    """Both arms fit over the location: it marks separate slots, or it is long enough from
    left to right (the groove) for the arms to work side by side."""
    loc = layout.location(name)
    if loc.size[1] >= SIDE_BY_SIDE:
        return True
    return any(o.name != name and o.size[0] * o.size[1] < loc.size[0] * loc.size[1] and loc.contains(o.center[0], o.center[1])
               for o in layout.locations)


def _apart(layout: SceneLayout, state: WorldState, step: StepPlan) -> bool:
    """Conservative rule of the search: the two arms never end a step above the same location
    unless it has room for both (:func:`_roomy`). Two arms over one small area collide (the
    safety validation shows it, e.g. the blocks' central area); with this rule the optimum is
    also a plan that passes validation."""
    a, b = _work_location(state, "left", step.left), _work_location(state, "right", step.right)
    return a != b or a == HOME or _roomy(layout, a)


def _remaining(layout: SceneLayout, state: WorldState, require_home: bool) -> int:
    """Admissible lower bound on the steps left (A* heuristic).

    An object not held needs Grasp, Move To, Place (3); a held one Move To and Place (2), or
    just Place (1) above its goal. One step lowers the total by at most 2 (one action per
    arm), and the arm that places last still needs a Reset afterwards.
    """
    total = 0
    for name, goal in layout.goal.items():
        o = state.obj(name)
        if o.held_by is None:
            total += 0 if (o.location == goal or layout.location(goal).contains(o.position[0], o.position[1])) else 3
        else:
            total += 1 if state.arm(o.held_by).at == goal else 2
    if total == 0:
        return int(require_home and any(a.at != HOME or a.holding is not None for a in state.arms))
    return -(-total // 2) + int(require_home)


def fewest_steps(layout: SceneLayout, start: WorldState | None = None, max_steps: int | None = None, require_home: bool = True, apart: bool = True) -> SearchResult:
    """A* search for the shortest sequence of joint steps that reaches the goal
    (``require_home``: with both arms back home at the end, as the twin's success check;
    ``apart``: the arms never share a location without slots, see :func:`_apart`).
    The heuristic is admissible and re-opened nodes are re-expanded, so the result is optimal."""
    start = start if start is not None else initial_state(layout)
    limit = layout.max_steps if max_steps is None else max_steps
    if goal_reached(layout, start, require_home):
        return SearchResult((), 0)
    actions = candidate_actions(layout)
    # Cost is (steps, arm actions other than Wait), compared lexicographically: among the
    # fewest-steps plans, the one that moves the arms least (no idle arm grasping and
    # re-placing an object just because it has nothing else to do).
    best_g: dict[tuple, tuple[int, int]] = {start.key(): (0, 0)}
    counter = 0  # FIFO tie-break keeps the search deterministic
    heap: list[tuple[int, int, int, int, WorldState, tuple[StepPlan, ...]]] = [(_remaining(layout, start, require_home), 0, 0, counter, start, ())]
    expanded = 0
    while heap:
        f, g, moves, _, state, path = heapq.heappop(heap)
        if (g, moves) > best_g.get(state.key(), (g, moves)):
            continue
        if goal_reached(layout, state, require_home):
            return SearchResult(path, expanded)
        if g >= limit:
            continue
        expanded += 1
        own = {side: [a for a in actions if _useful(state, side, a) and not check_arm(layout, state, side, a)] for side in ("left", "right")}
        for la, ra in product(own["left"], own["right"]):
            if la.skill is Skill.WAIT and ra.skill is Skill.WAIT:
                continue
            step = StepPlan(la, ra)
            if (apart and not _apart(layout, state, step)) or check_step(layout, state, step):
                continue
            nxt = apply_step(layout, state, step)
            k = nxt.key()
            cost = (g + 1, moves + (la.skill is not Skill.WAIT) + (ra.skill is not Skill.WAIT))
            if best_g.get(k, (limit + 1, 0)) <= cost:
                continue
            h = _remaining(layout, nxt, require_home)
            if g + 1 + h > limit:
                continue
            best_g[k] = cost
            counter += 1
            heapq.heappush(heap, (g + 1 + h, cost[0], cost[1], counter, nxt, path + (step,)))
    return SearchResult(None, expanded)
