"""Fewest-steps plan over the skill model: the floor ANS is measured against.

A* search over joint steps (one action per arm, both in parallel) using exactly the rules
of :func:`drma_agents.skills.check_step`, with an admissible step-count heuristic, so the
first goal state taken from the queue is at the minimum depth. Written by hand because the
state graph is small (a few objects, a few locations) and must use our own rules verbatim;
a general planner (PDDL) would restate them.

What makes it scale to six bottles or five blocks (``benchmarks/bench_search.py``,
``docs/agents.md``): the heuristic (:func:`_remaining`) counts the arm actions each object
still needs, hand-overs included, and bounds the steps by the busier arm and by the longest
chain of one object's actions, not only by all actions over two arms; and among equal
estimates the deepest node is expanded first, so the search runs down a plateau instead of
across it. Moves that can never shorten a plan are pruned: both arms waiting, ``Reset`` at
home, an empty-handed ``Move To`` (``Grasp`` approaches on its own) and a ``Move To`` the
arm's current location. ``heuristic="none"`` keeps the exhaustive uniform-cost search as the
reference the tests compare against.
"""

from __future__ import annotations

import heapq
from dataclasses import dataclass
from itertools import product

from drma_hw.scene import SceneLayout

from .skills import Action, Skill, StepPlan, apply_step, candidate_actions, check_arm, joint_failures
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


def _simple_remaining(layout: SceneLayout, state: WorldState, require_home: bool) -> int:
    """The first, loose admissible bound (kept for comparison, ``heuristic="simple"``).

    An object not held needs Grasp, Move To, Place (3); a held one Move To and Place (2), or
    just Place (1) above its goal. One step lowers the total by at most 2 (one action per
    arm), and the arm that places last still needs a Reset afterwards.
    """
    total = 0
    for name, goal in layout.goal.items():
        o = state.obj(name)
        if o.held_by is None:
            total += 0 if _at_goal(layout, o.location, o.position, goal) else 3
        else:
            total += 1 if state.arm(o.held_by).at == goal else 2
    if total == 0:
        return int(require_home and any(a.at != HOME or a.holding is not None for a in state.arms))
    return -(-total // 2) + int(require_home)


def _at_goal(layout: SceneLayout, location: str, position: tuple[float, float, float], goal: str) -> bool:
    return location == goal or layout.location(goal).contains(position[0], position[1])


@dataclass(frozen=True)
class _Reach:
    """Who may do what, precomputed once per search: arms reaching each location and arms
    allowed to handle each object."""

    locations: dict[str, frozenset[str]]
    handlers: dict[str, frozenset[str]]

    @classmethod
    def of(cls, layout: SceneLayout) -> "_Reach":
        return cls({loc.name: frozenset(loc.reachable_by) for loc in layout.locations},
                   {o.name: frozenset(o.handled_by) for o in layout.objects})

    def at(self, location: str) -> frozenset[str]:
        return self.locations.get(location, frozenset())  # "table": outside every location, no arm reaches it


DEAD = 10**6  # heuristic of a state from which the goal cannot be reached


def _remaining(layout: SceneLayout, reach: _Reach, state: WorldState, require_home: bool) -> int:
    """Admissible lower bound on the steps left (A* heuristic), the largest of three bounds.

    Per object still away from its goal, the arm actions any plan must still spend on it:
    resting where an allowed arm reaching its goal can pick it up, Grasp + Move To + Place (3);
    else a hand-over, twice that (6). Held by an arm that reaches the goal, Move To + Place (2,
    or 1 above the goal); held by one that does not, a Place and the other arm's three (4).
    When only one arm can pick an object up (or only one can set it down in its goal), those
    three actions are that arm's. With Resets for the arms that end away from home:

    1. all actions, two per step (one per arm);
    2. the actions one arm must do itself, one per step;
    3. the longest chain of one object's actions, which follow each other, then a Reset.

    A state whose goal cannot be reached (an object no allowed arm can pick up or set down
    in its goal) gets :data:`DEAD`.
    """
    total = chain = 0
    forced = {"left": 0, "right": 0}
    for name, goal in layout.goal.items():
        o = state.obj(name)
        handlers = reach.handlers[name]
        finish = handlers & reach.at(goal)
        if not finish:
            return DEAD
        if o.held_by is None:
            if _at_goal(layout, o.location, o.position, goal):
                continue
            start = handlers & reach.at(o.location)
            if not start:
                return DEAD
            n = 3 if start & finish else 6
            for side in forced:
                if (start == {side}) or (finish == {side}):
                    forced[side] += 3
        else:
            holder = o.held_by
            if holder in finish:
                n = 1 if state.arm(holder).at == goal else 2
                forced[holder] += n
            else:
                n = 4
                forced[holder] += 1
                if len(finish) == 1:
                    forced[next(iter(finish))] += 3
        total += n
        chain = max(chain, n)
    if not require_home:
        return max(-(-total // 2), max(forced.values()), chain)
    resets = {s: int(forced[s] > 0 or state.arm(s).at != HOME or state.arm(s).holding is not None) for s in forced}
    n_resets = max(sum(resets.values()), int(total > 0))
    return max(-(-(total + n_resets) // 2), max(forced[s] + resets[s] for s in forced), chain + int(chain > 0))


HEURISTICS = ("tight", "simple", "none")


def fewest_steps(layout: SceneLayout, start: WorldState | None = None, max_steps: int | None = None, require_home: bool = True,
                 apart: bool = True, heuristic: str = "tight", exclude_first: frozenset[StepPlan] | set[StepPlan] = frozenset()) -> SearchResult:
    """A* search for the shortest sequence of joint steps that reaches the goal
    (``require_home``: with both arms back home at the end, as the twin's success check;
    ``apart``: the arms never share a location without slots, see :func:`_apart`).

    ``heuristic``: ``"tight"`` (:func:`_remaining`, the default), ``"simple"`` (the first,
    looser bound) or ``"none"`` (uniform cost: the exhaustive breadth-first reference). All are
    admissible and re-opened nodes are re-expanded, so every choice returns the same number
    of steps. ``exclude_first``: first steps not to take (the oracle's refused proposals).
    """
    if heuristic not in HEURISTICS:
        raise ValueError(f"unknown heuristic {heuristic!r}; choose one of {', '.join(HEURISTICS)}")
    reach = _Reach.of(layout)

    def h_of(state: WorldState) -> int:
        if heuristic == "tight":
            return _remaining(layout, reach, state, require_home)
        if heuristic == "simple":
            return _simple_remaining(layout, state, require_home)
        return 0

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
    h0 = h_of(start)
    if h0 > limit:
        return SearchResult(None, 0)
    heap: list[tuple[int, int, int, int, WorldState, tuple[StepPlan, ...]]] = [(h0, 0, 0, counter, start, ())]
    expanded = 0
    while heap:
        f, neg_g, moves, _, state, path = heapq.heappop(heap)
        g = -neg_g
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
            if (not path and step in exclude_first) or (apart and not _apart(layout, state, step)) or joint_failures(layout, state, step):
                continue
            nxt = apply_step(layout, state, step)
            k = nxt.key()
            cost = (g + 1, moves + (la.skill is not Skill.WAIT) + (ra.skill is not Skill.WAIT))
            if best_g.get(k, (limit + 1, 0)) <= cost:
                continue
            h = h_of(nxt)
            if g + 1 + h > limit:
                continue
            best_g[k] = cost
            counter += 1
            heapq.heappush(heap, (g + 1 + h, -cost[0], cost[1], counter, nxt, path + (step,)))
    return SearchResult(None, expanded)
