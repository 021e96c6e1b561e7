"""Scripted dialogues through Algorithm 1: a correct one executes; each kind of bad plan is
refused with its own reason, and that reason is in the next prompt the agents get."""

from __future__ import annotations

import dataclasses
import json

import pytest

from drma_hw.description import load_description
from drma_sim.scenes import build_scene

from drma_agents.dialogue import LLMSettings
from drma_agents.errors import ProviderError, ScriptExhaustedError
from drma_agents.planners import DRMAPlanner, SingleAgentPlanner
from drma_agents.providers.script import ScriptReplies
from drma_agents.runner import RunConfig, run_task
from drma_agents.session import symbolic_world
from drma_agents.transcript import Transcript


@pytest.fixture(scope="module")
def desc():
    return load_description()


def talk(agent: str, text: str = "Let us agree; please summarize.", nxt: str = "summarize") -> dict:
    return {"agent": agent, "content": json.dumps({"message": text, "next": nxt})}


def plan(agent: str, rnd: int, left: str, right: str) -> dict:
    return {"agent": agent, "content": json.dumps({"plan": {"round": rnd, "left_arm": left, "right_arm": right}, "message": "done"})}


def exchange(rnd: int, left: str, right: str) -> list[dict]:
    """One two-message dialogue: the opener asks, the other gives the plan (left opens odd rounds)."""
    opener, closer = ("left_arm", "right_arm") if rnd % 2 else ("right_arm", "left_arm")
    return [talk(opener), plan(closer, rnd, left, right)]


def run(desc, layout, lines, *, rounds=None, replans=2, feedback=True, mode="drma"):
    replies = ScriptReplies.of(lines)
    validator, env = symbolic_world(desc, layout)
    if mode == "drma":
        planner = DRMAPlanner(replies.client("left_arm"), replies.client("right_arm"), LLMSettings(), max_turns=4)
    else:
        planner = SingleAgentPlanner(replies.client("central"), LLMSettings())
    tr = Transcript()
    result = run_task(layout, planner, validator, env, RunConfig(max_replans=replans, max_rounds=rounds, feedback=feedback), tr)
    return result, tr, env


def test_correct_dialogue_executes_the_task(desc) -> None:
    layout = build_scene("bottles-1", desc, 0).layout
    lines = (
        exchange(1, "Grasp bottle_1", "Grasp bottle_2")
        + exchange(2, "Move To left_tray", "Move To right_tray")
        + exchange(3, "Place", "Place")
        + exchange(4, "Reset", "Reset")
    )
    result, tr, env = run(desc, layout, lines)
    assert result.success and result.steps == 4 and result.plans == 4
    assert [str(p) for p, _ in env.executed][0] == "left_arm: Grasp bottle_1; right_arm: Grasp bottle_2"
    assert env.state.obj("bottle_1").location == "left_tray"
    for _, keyframes in env.executed:  # what reached the motion layer is inside the joint limits
        assert all(desc.within_limits(q) for q in keyframes.configs)
    calls = tr.of_type("llm_call")
    assert len(calls) == 8 and all(c["seed"] is not None and c["temperature"] == 0.0 for c in calls)


def reason_then_next_prompt(tr: Transcript) -> tuple[str, str, str]:
    """The first refused verdict's stage and reason, and the user prompt of the call right after it."""
    verdict = next(r for r in tr.records if r["type"] == "verdict" and not r["ok"])
    i = tr.records.index(verdict)
    nxt = next(r for r in tr.records[i:] if r["type"] == "llm_call")
    return verdict["stage"], verdict["reason"], nxt["messages"][1]["content"]


CASES = {
    "bad format": (
        "bottles-1",
        [],
        [talk("left_arm"), {"agent": "right_arm", "content": "Sure! Left grabs a bottle and right does too."}],
        "format",
        "holds no JSON object",
    ),
    "unknown object": ("bottles-1", [], exchange(1, "Grasp bottle_9", "Grasp bottle_2"), "capability", "there is no object 'bottle_9'"),
    "out of reach": ("blocks", [], exchange(1, "Wait", "Grasp block_1"), "capability", "right_arm cannot reach block_1"),
    "grasp while holding": (
        "blocks",
        exchange(1, "Grasp block_1", "Grasp block_2"),
        exchange(2, "Grasp block_3", "Wait"),
        "capability",
        "left_arm already holds block_1; it must Place it before it can Grasp block_3",
    ),
    "same object": ("rope", [], exchange(1, "Grasp rope_end_left", "Grasp rope_end_left"), "capability", "both plan to Grasp rope_end_left"),
    "collision": (
        "bottles-2",
        exchange(1, "Grasp bottle_1", "Grasp bottle_2"),
        exchange(2, "Move To central_slot_left", "Move To central_slot_left"),
        "safety",
        "arm-arm",
    ),
}


@pytest.mark.parametrize("case", sorted(CASES))
def test_bad_plan_is_refused_with_its_reason_in_the_next_prompt(desc, case: str) -> None:
    scene, prefix, bad, stage, words = CASES[case]
    layout = build_scene(scene, desc, 0).layout
    rnd = 2 if prefix else 1
    retry = [talk(bad[0]["agent"]), plan(bad[1]["agent"], rnd, "Wait", "Wait")]
    result, tr, env = run(desc, layout, prefix + bad + retry, rounds=rnd)
    got_stage, reason, next_prompt = reason_then_next_prompt(tr)
    assert got_stage == stage
    assert words in reason
    assert reason in next_prompt and "Why the previous plan failed" in next_prompt
    # The refused plan never ran: only the prefix step (if any) and the retry's Wait/Wait did.
    assert [str(p) for p, _ in env.executed][-1] == "left_arm: Wait; right_arm: Wait"
    assert len(env.executed) == (2 if prefix else 1)
    assert result.plans == (2 if not prefix else 3)


def test_same_bottle_by_both_arms_is_refused(desc) -> None:
    layout = build_scene("bottles-2", desc, 0).layout
    # A bottle both arms may handle, standing in the central area both reach.
    objs = tuple(
        dataclasses.replace(o, handled_by=("left", "right"), position=(0.40, 0.055, o.position[2]), location="central_slot_left") if o.name == "bottle_1" else o
        for o in layout.objects
    )
    shared = dataclasses.replace(layout, objects=objs)
    lines = exchange(1, "Grasp bottle_1", "Grasp bottle_1") + exchange(1, "Grasp bottle_1", "Wait")
    result, tr, env = run(desc, shared, lines, rounds=1)
    _, reason, next_prompt = reason_then_next_prompt(tr)
    assert reason == "left_arm and right_arm both plan to Grasp bottle_1; one object can be grasped by one arm only."
    assert reason in next_prompt
    assert [str(p) for p, _ in env.executed] == ["left_arm: Grasp bottle_1; right_arm: Wait"]


def test_pose_without_inverse_kinematics_is_refused(desc) -> None:
    layout = build_scene("bottles-1", desc, 0).layout
    # A tray the scene claims the left arm reaches, but 0.75 m out: no suction-down IK solution there.
    locs = tuple(dataclasses.replace(lc, center=(0.75, 0.21, lc.center[2])) if lc.name == "left_tray" else lc for lc in layout.locations)
    far = dataclasses.replace(layout, locations=locs)
    lines = exchange(1, "Grasp bottle_1", "Grasp bottle_2") + exchange(2, "Move To left_tray", "Move To right_tray") + exchange(2, "Wait", "Wait")
    _, tr, _ = run(desc, far, lines, rounds=2)
    stage, reason, next_prompt = reason_then_next_prompt(tr)
    assert stage == "capability" and "left_arm cannot reach the pose above left_tray" in reason and "inverse-kinematics" in reason
    assert reason in next_prompt


def test_single_agent_baseline_uses_the_same_validation(desc) -> None:
    layout = build_scene("rope", desc, 0).layout
    lines = [plan("central", 1, "Grasp rope_end_left", "Wait")["content"], plan("central", 1, "Grasp rope_end_left", "Grasp rope_end_right")["content"]]
    result, tr, env = run(desc, layout, lines, rounds=1, mode="single")
    _, reason, next_prompt = reason_then_next_prompt(tr)
    assert "must be grasped at the same time" in reason and reason in next_prompt
    assert result.plans == 2 and result.steps == 1


def test_without_feedback_a_refused_step_is_wasted_and_never_explained(desc) -> None:
    layout = build_scene("blocks", desc, 0).layout
    lines = exchange(1, "Wait", "Grasp block_1") + exchange(2, "Grasp block_1", "Wait")
    result, tr, env = run(desc, layout, lines, rounds=2, feedback=False)
    assert result.steps == 2 and result.plans == 2 and not result.success
    assert tr.of_type("verdict") == []  # nothing was validated before execution
    steps = tr.of_type("step")
    assert not steps[0]["ok"] and "refused by the safety layer" in steps[0]["reason"]
    assert steps[1]["ok"]
    for call in tr.of_type("llm_call"):
        assert "failed: nothing failed yet" in call["messages"][1]["content"]  # the agents never learn why
    assert [str(p) for p, _ in env.executed] == ["left_arm: Grasp block_1; right_arm: Wait"]


def test_script_out_of_replies_is_a_clear_error(desc) -> None:
    layout = build_scene("bottles-1", desc, 0).layout
    with pytest.raises(ScriptExhaustedError, match="ran out of replies"):
        run(desc, layout, exchange(1, "Grasp bottle_1", "Grasp bottle_2"), rounds=3)


def test_script_line_for_the_wrong_agent_is_a_clear_error(desc) -> None:
    layout = build_scene("bottles-1", desc, 0).layout
    with pytest.raises(ProviderError, match="is for right_arm, but left_arm is speaking"):
        run(desc, layout, [talk("right_arm")], rounds=1)


def test_motion_check_is_one_injected_dependency_and_its_reason_is_fed_back(desc) -> None:
    from drma_agents.session import symbolic_world as world

    seen = []

    def blocked(robot):
        def check(q_from, q_to, collides):
            seen.append((q_from.copy(), q_to.copy()))
            report = collides(0.5 * (q_from + q_to))  # the validator's collision query is available to the check
            assert report.min_distance > 0
            return "the motion planner's path would sweep through the tray"

        return check

    layout = build_scene("bottles-1", desc, 0).layout
    validator, env = world(desc, layout, motion_check=blocked)
    replies = ScriptReplies.of(exchange(1, "Grasp bottle_1", "Grasp bottle_2") + exchange(1, "Wait", "Wait"))
    planner = DRMAPlanner(replies.client("left_arm"), replies.client("right_arm"), LLMSettings())
    tr = Transcript()
    run_task(layout, planner, validator, env, RunConfig(max_replans=2, max_rounds=1), tr)
    stage, reason, next_prompt = reason_then_next_prompt(tr)
    assert stage == "safety" and reason.startswith("unsafe plan: on the way to left_arm above bottle_1 while right_arm above bottle_2")
    assert "sweep through the tray" in next_prompt and seen
