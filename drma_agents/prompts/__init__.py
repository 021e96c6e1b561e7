"""Prompts of the agents, rendered from the template files beside this module.

The templates (``agent_system.md``, ``agent_turn.md``, ``single_system.md``,
``single_turn.md``) hold the paper's five elements (§2.3):

1. scene and final goal            (system prompt)
2. own skills and constraints      (system prompt: workspace, what the arm may handle)
3. current observation             (turn prompt)
4. how to answer / response format (system prompt)
5. why the previous plan failed    (turn prompt)

They use :class:`string.Template` ``$name`` fields, so the JSON braces in them need no escaping.
Text written by a model (dialogue messages) is clipped and flattened to one line before it
goes into another agent's prompt.
"""

from __future__ import annotations

from functools import lru_cache
from importlib import resources
from string import Template

from drma_hw.scene import SceneLayout

from ..skills import clip
from ..world import AGENT_OF, HOME, WorldState, workspace

MESSAGE_ECHO = 300  # characters of another agent's message shown in a prompt


@lru_cache(maxsize=None)
def template(name: str) -> Template:
    """A template file of this package, e.g. ``template("agent_system")``."""
    return Template(resources.files(__package__).joinpath(f"{name}.md").read_text(encoding="utf-8"))


def _who(sides: tuple[str, ...]) -> str:
    return "both" if set(sides) == {"left", "right"} else (" and ".join(AGENT_OF[s] for s in sides) or "no arm")


def scene_text(layout: SceneLayout) -> str:
    """Element 1: the locations (with the arms that reach them and room, if limited) and the objects, in words."""

    def room(loc) -> str:
        return "" if loc.capacity is None else f"; holds {loc.capacity}"

    locs = ", ".join(f"{loc.name} ({_who(loc.reachable_by)}{room(loc)})" for loc in layout.locations)
    objs = ", ".join(f"{o.name} ({o.kind.replace('_', ' ')})" for o in layout.objects)
    return f"{locs}. Objects: {objs}."


def goal_text(layout: SceneLayout) -> str:
    """The goal state: where each goal object ends, and both arms home (the success check)."""
    return ", ".join(f"{obj} in {loc}" for obj, loc in layout.goal.items()) + ", both arms home with empty cups."


def handles_text(layout: SceneLayout, side: str | None = None) -> str:
    """Task rules on who may handle what (only the restricted objects; for ``side``, only
    those it may not handle). Empty or starts with a space."""
    lines = []
    for o in layout.objects:
        if set(o.handled_by) != {"left", "right"}:
            who = " and ".join(AGENT_OF[s] for s in o.handled_by) or "no arm"
            if side is None or side not in o.handled_by:
                lines.append(f" Only {who} may handle {o.name}.")
    return "".join(lines)


def constraints_text(layout: SceneLayout) -> str:
    """The scene's rules (hand-overs among them) and the coupled objects; empty or starts with a space."""
    rules = [str(c).rstrip(".") for c in layout.constraints]
    rules += [f"{' and '.join(g)} are one object: both arms Grasp, Move To and Place them in the same round" for g in layout.coupled]
    return " Rules: " + "; ".join(rules) + "." if rules else ""


def observation_text(layout: SceneLayout, state: WorldState) -> str:
    """Element 3: where everything is now and, for a goal object, where it goes and which
    arms reach both places. The goal and the reach are element 1 restated beside each object:
    the plan turns on them, and a small model reads them best where it reads the state."""

    def reach(name: str) -> str:
        return f"{name} ({_who(layout.location(name).reachable_by)})"

    objs = []
    for o in state.objects:
        now = f"{o.name} held by {AGENT_OF[o.held_by]}" if o.held_by else f"{o.name} in {reach(o.location)}"
        goal = layout.goal.get(o.name)
        if goal is None:
            objs.append(now)
        elif o.held_by is None and o.location == goal:
            objs.append(f"{now}: done")
        else:
            objs.append(f"{now}, goes to {reach(goal)}")
    arms = []
    for a in state.arms:
        where = "home" if a.at == HOME else f"above {a.at}"
        arms.append(f"{AGENT_OF[a.side]}: {where}, holds {a.holding or 'nothing'}.")
    return "; ".join(objs) + ". " + " ".join(arms)


def feedback_text(feedback: list[str]) -> str:
    """Element 5: the reasons of this round's refused plans (newest last)."""
    if not feedback:
        return "nothing failed yet."
    return "".join(f"\n- attempt {i}: {reason}" for i, reason in enumerate(feedback, 1)) + "\nAvoid these problems."


def dialogue_text(turns: list[tuple[str, str]]) -> str:
    """The messages of this attempt so far (model text clipped to one line)."""
    if not turns:
        return "none yet."
    return "".join(f"\n{who}: {clip(msg, MESSAGE_ECHO) or '(no message)'}" for who, msg in turns)


def _examples(layout: SceneLayout) -> dict[str, str]:
    return {
        "example_object": layout.objects[0].name if layout.objects else "object_1",
        "example_location": layout.locations[0].name if layout.locations else "location_1",
    }


def agent_system(layout: SceneLayout, side: str) -> str:
    """System prompt of ``left_arm`` or ``right_arm`` (elements 1, 2, 4)."""
    other = "right" if side == "left" else "left"
    return template("agent_system").substitute(
        agent=AGENT_OF[side],
        side=side,
        other=AGENT_OF[other],
        other_side=other,
        scene=scene_text(layout),
        task=layout.task,
        goal=goal_text(layout),
        workspace=", ".join(workspace(layout, side)) or "none",
        handles=handles_text(layout, side),
        constraints=constraints_text(layout),
        **_examples(layout),
    )


def agent_turn(layout: SceneLayout, state: WorldState, side: str, round_no: int, feedback: list[str], turns: list[tuple[str, str]], final: bool) -> str:
    """Turn prompt of an agent (elements 3, 5, the dialogue so far and what to do now)."""
    other = AGENT_OF["right" if side == "left" else "left"]
    if final:
        instruction = f"you speak last: give the plan of round {round_no}."
    else:
        instruction = f"your turn: talk to {other}, or ask it to summarize."
    return template("agent_turn").substitute(
        round=round_no,
        max_rounds=layout.max_steps,
        observation=observation_text(layout, state),
        feedback=feedback_text(feedback),
        dialogue=dialogue_text(turns),
        agent=AGENT_OF[side],
        instruction=instruction,
    )


def single_system(layout: SceneLayout) -> str:
    """System prompt of the single central planner (elements 1, 2, 4)."""
    return template("single_system").substitute(
        scene=scene_text(layout),
        task=layout.task,
        goal=goal_text(layout),
        left_workspace=", ".join(workspace(layout, "left")) or "none",
        right_workspace=", ".join(workspace(layout, "right")) or "none",
        handles=handles_text(layout),
        constraints=constraints_text(layout),
        **_examples(layout),
    )


def single_turn(layout: SceneLayout, state: WorldState, round_no: int, feedback: list[str]) -> str:
    """Turn prompt of the single planner (elements 3, 5)."""
    return template("single_turn").substitute(
        round=round_no, max_rounds=layout.max_steps, observation=observation_text(layout, state), feedback=feedback_text(feedback)
    )
