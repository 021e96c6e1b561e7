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

from .skills import Action, Skill, StepPlan, apply_step, candidate_actions, check_arm, joint_failures, place_slots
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
    bottleneck: str | None = None  # the one place of every hand-over, if the arms cannot both be above it

    @classmethod
    def of(cls, layout: SceneLayout, apart: bool = True) -> "_Reach":
        shared = [loc.name for loc in layout.locations if {"left", "right"} <= set(loc.reachable_by)]
        one = shared[0] if apart and len(shared) == 1 and not _roomy(layout, shared[0]) else None
        return cls({loc.name: frozenset(loc.reachable_by) for loc in layout.locations},
                   {o.name: frozenset(o.handled_by) for o in layout.objects}, one)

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
    3. the longest chain of one object's actions, which follow each other, then a Reset;
    4. when every hand-over must pass one location that only one arm can be above at a time
       (the blocks' central area): each hand-over still to come keeps one arm above it for
       three steps (the giver's Move To and Place, the receiver's Grasp; fewer once under
       way), no two at once, and the last of them (a Grasp) is followed by Move To, Place
       and Reset.

    A state whose goal cannot be reached (an object no allowed arm can pick up or set down
    in its goal) gets :data:`DEAD`.
    """
    total = chain = 0
    forced = {"left": 0, "right": 0}
    hub = reach.bottleneck
    occupancy, lead = 0, 1  # steps an arm must spend above the hub; whether the first of them needs a Grasp before it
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
            if hub is not None and o.location == hub:
                occupancy, lead = occupancy + 1, 0
            elif hub is not None and n == 6:
                occupancy += 3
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
                if hub is not None:
                    occupancy, lead = occupancy + (2 if state.arm(holder).at == hub else 3), 0
                if len(finish) == 1:
                    forced[next(iter(finish))] += 3
        total += n
        chain = max(chain, n)
    through_hub = lead + occupancy + 2 + int(require_home) if occupancy else 0
    if not require_home:
        return max(-(-total // 2), max(forced.values()), chain, through_hub)
    resets = {s: int(forced[s] > 0 or state.arm(s).at != HOME or state.arm(s).holding is not None) for s in forced}
    n_resets = max(sum(resets.values()), int(total > 0))
    return max(-(-(total + n_resets) // 2), max(forced[s] + resets[s] for s in forced), chain + int(chain > 0), through_hub)


HEURISTICS = ("tight", "simple", "none")


def _twin_classes(layout: SceneLayout) -> dict[str, int]:
    """Object name -> class of interchangeable objects: same kind, shape, size, handling rule
    and goal, not coupled to another. Swapping two objects of a class gives a state with the
    same fewest steps to go, so the search keeps one of them (:func:`_canonical_key`)."""
    coupled = {n for g in layout.coupled for n in g}
    sig: dict[tuple, int] = {}
    out = {}
    for o in layout.objects:
        key = ("coupled", o.name) if o.name in coupled else (o.kind, o.shape, tuple(o.size), tuple(o.handled_by), layout.goal.get(o.name))
        out[o.name] = sig.setdefault(key, len(sig))
    return out


def _canonical_key(state: WorldState, classes: dict[str, int]) -> tuple:
    """The state's identity up to renaming interchangeable objects: per class, the sorted
    object states (location, position to a millimetre, holder); arms hold a class."""
    by_class: dict[int, list[tuple]] = {}
    for o in state.objects:
        by_class.setdefault(classes[o.name], []).append((o.location, tuple(round(c, 3) for c in o.position), o.held_by or ""))
    arms = tuple((a.at, -1 if a.holding is None else classes[a.holding]) for a in state.arms)
    return (tuple(tuple(sorted(v)) for _, v in sorted(by_class.items())), arms)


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
    reach = _Reach.of(layout, apart)
    classes = _twin_classes(layout)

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
    best_g: dict[tuple, tuple[int, int]] = {_canonical_key(start, classes): (0, 0)}
    counter = 0  # FIFO tie-break keeps the search deterministic
    h0 = h_of(start)
    if h0 > limit:
        return SearchResult(None, 0)
    heap: list[tuple[int, int, int, int, WorldState, tuple[StepPlan, ...]]] = [(h0, 0, 0, counter, start, ())]
    expanded = 0
    while heap:
        f, neg_g, moves, _, state, path = heapq.heappop(heap)
        g = -neg_g
        if (g, moves) > best_g.get(_canonical_key(state, classes), (g, moves)):
            continue
        if goal_reached(layout, state, require_home):
            return SearchResult(path, expanded)
        if g >= limit:
            continue
        expanded += 1
        own = {side: [a for a in actions if _useful(state, side, a) and not check_arm(layout, state, side, a)] for side in ("left", "right")}
        slots_by_placers: dict[tuple[bool, bool], dict] = {}  # where the placing arms set down, per which arms place
        for la, ra in product(own["left"], own["right"]):
            if la.skill is Skill.WAIT and ra.skill is Skill.WAIT:
                continue
            step = StepPlan(la, ra)
            if (not path and step in exclude_first) or (apart and not _apart(layout, state, step)):
                continue
            placers = (la.skill is Skill.PLACE, ra.skill is Skill.PLACE)
            if placers not in slots_by_placers:
                slots_by_placers[placers] = place_slots(layout, state, step)
            slots = slots_by_placers[placers]
            if joint_failures(layout, state, step, slots):
                continue
            nxt = apply_step(layout, state, step, slots)
            k = _canonical_key(nxt, classes)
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
