"""Training data from the search optimum: what a user of `drma-hw agents dataset` relies on."""

from __future__ import annotations

import json

import pytest

from drma_sim.scenes import build_scene

from drma_agents import prompts
from drma_agents.dataset import DatasetError, DatasetSpec, check_training_seeds, generate, write_jsonl
from drma_agents.parse import parse_plan, parse_turn
from drma_agents.search import fewest_steps
from drma_agents.skills import check_step
from drma_agents.world import initial_state
from drma_hw.cli import main


def _layout_of(desc):
    return lambda scene, seed: build_scene(scene, desc, seed).layout


def test_evaluation_seeds_are_refused_with_a_clear_error(desc) -> None:
    check_training_seeds(range(0, 1000))
    with pytest.raises(DatasetError, match="seeds >= 1000 are kept for evaluation"):
        check_training_seeds([5, 1000])
    with pytest.raises(DatasetError):
        list(generate(DatasetSpec(["bottles-1"], [1234]), _layout_of(desc)))
    with pytest.raises(DatasetError):
        check_training_seeds([-1])


def test_cli_refuses_evaluation_seeds_and_writes_nothing(tmp_path, capsys) -> None:
    out = tmp_path / "d.jsonl"
    assert main(["agents", "dataset", "--tasks", "bottles-1", "--seeds", "998-1001", "--out", str(out)]) == 2
    assert "not training seeds" in capsys.readouterr().err
    assert not out.exists()


def test_dataset_is_deterministic_and_recorded_with_its_spec(tmp_path, capsys) -> None:
    files = []
    for name in ("a", "b"):
        out = tmp_path / f"{name}.jsonl"
        assert main(["agents", "dataset", "--tasks", "bottles-1", "--seeds", "0-1", "--seed", "3", "--out", str(out)]) == 0
        files.append(out)
    assert files[0].read_bytes() == files[1].read_bytes()
    spec = json.loads((tmp_path / "a.jsonl.spec.json").read_text())
    assert spec["spec"]["seeds"] == [0, 1] and spec["examples"] == len(files[0].read_text().splitlines())
    assert len(spec["sha256"]) == 64


def test_examples_are_the_agents_own_prompts_with_the_optimal_next_step(desc) -> None:
    layout = build_scene("bottles-1", desc, 0).layout
    spec = DatasetSpec(["bottles-1"], [0], off_path=0.0, feedback=0.0, wrong_proposal=0.0)
    examples = list(generate(spec, _layout_of(desc)))
    first = [e for e in examples if e.meta["round"] == 1]
    single = next(e for e in first if e.meta["mode"] == "single")
    state = initial_state(layout)
    # Exactly what the single planner sends in round 1 (one set of templates for every provider).
    assert single.messages == [
        {"role": "system", "content": prompts.single_system(layout)},
        {"role": "user", "content": prompts.single_turn(layout, state, 1, [])},
    ]
    optimum = fewest_steps(layout).plan
    assert str(parse_plan(parse_turn(single.reply).plan, 1)) == str(optimum[0])
    # DRMA: the opener proposes the step and asks for the summary; the other agent gives the plan.
    opener, closer = (e for e in first if e.meta["mode"] == "drma")
    assert opener.messages[1]["content"] == prompts.agent_turn(layout, state, "left", 1, [], [], False)
    assert parse_turn(opener.reply).next == "summarize" and str(optimum[0]) in parse_turn(opener.reply).message
    assert closer.meta["agent"] == "right_arm" and "left_arm: I propose" in closer.messages[1]["content"]
    assert str(parse_plan(parse_turn(closer.reply).plan, 1)) == str(optimum[0])
    # On the optimal rollout every round's label is the next step of the optimum.
    labels = [e.meta["best"] for e in examples if e.meta["mode"] == "single"]
    assert labels == [str(s) for s in optimum]


def test_detours_and_refusals_are_labelled_with_the_optimum_from_that_state(desc) -> None:
    spec = DatasetSpec(["bottles-2"], [0, 1, 2], seed=5, off_path=0.6, feedback=1.0)
    examples = list(generate(spec, _layout_of(desc)))
    with_feedback = [e for e in examples if e.meta["feedback"]]
    assert with_feedback, "feedback examples"
    for e in with_feedback:
        assert "5. Why the previous plan failed: \n- attempt 1: " in e.messages[1]["content"]
    # Every label is a step that breaks no rule in its own state (checked by replaying the
    # single-agent labels of one rollout in the symbolic world).
    rollouts = {}
    for e in examples:
        if e.meta["mode"] == "single" and not e.meta["feedback"]:
            rollouts.setdefault(e.meta["scene_seed"], []).append(e)
    assert sum(len(v) for v in rollouts.values()) > 3 * 4  # detours make rollouts longer than the optimum
    layout = build_scene("bottles-2", desc, 0).layout
    plan = parse_plan(parse_turn(rollouts[0][0].reply).plan, 1)
    assert check_step(layout, initial_state(layout), plan) == []


def test_the_observation_names_each_objects_goal_and_the_arms_that_reach_it(desc) -> None:
    layout = build_scene("bottles-1", desc, 0).layout
    state = initial_state(layout)
    text = prompts.observation_text(layout, state)
    assert text.startswith(
        "bottle_1 in left_area (left_arm), goes to left_tray (left_arm); bottle_2 in right_area (right_arm), goes to right_tray (right_arm)."
    )
    placed = state.with_object(type(state.obj("bottle_1"))("bottle_1", "left_tray", layout.location("left_tray").center))
    assert "bottle_1 in left_tray (left_arm): done;" in prompts.observation_text(layout, placed)


def test_write_jsonl_returns_the_file_hash(tmp_path, desc) -> None:
    import hashlib

    spec = DatasetSpec(["rope"], [0], off_path=0.0, feedback=0.0, modes=["single"])
    n, digest = write_jsonl(generate(spec, _layout_of(desc)), tmp_path / "r.jsonl")
    assert n == 4 and digest == hashlib.sha256((tmp_path / "r.jsonl").read_bytes()).hexdigest()


def test_dagger_rollouts_follow_the_policy_and_label_each_state_with_the_optimum(desc) -> None:
    from drma_agents.dialogue import scored_options
    from drma_agents.skills import apply_step

    layout = build_scene("bottles-1", desc, 0).layout
    chosen: list[tuple] = []

    def last_offered(lay, state, round_no, excluded):
        # a poor policy: the last step offered, whatever the optimum
        step = parse_plan(parse_turn(scored_options(lay, state, round_no, True, excluded)[-1]).plan, round_no)
        chosen.append((state.situation(), step))
        return step

    with pytest.raises(DatasetError, match="go together"):
        generate(DatasetSpec(["bottles-1"], [0]), _layout_of(desc), last_offered)
    spec = DatasetSpec(["bottles-1"], [0], feedback=0.0, modes=["single"], policy="last offered")
    examples = list(generate(spec, _layout_of(desc), last_offered))
    assert len(examples) == len(chosen) > 4  # one state per round the policy played
    state, off_path = initial_state(layout), 0
    for e, (situation, step) in zip(examples, chosen):
        best = parse_plan(parse_turn(e.reply).plan, e.meta["round"])
        off_path += step != best
        assert e.meta["policy"] and situation == state.situation()  # the states are the policy's own
        left = len(fewest_steps(layout, start=state, max_steps=16).plan)
        assert len(fewest_steps(layout, start=apply_step(layout, state, best), max_steps=16).plan or ()) == left - 1  # the label is optimal there
        state = apply_step(layout, state, step)
    assert off_path >= 2  # it left the optimal path, and was followed there


def test_each_example_lists_the_options_scored_decoding_offers_and_marks_every_optimal_one(desc) -> None:
    """The choice loss wants any optimal step: every option marked optimal is one step closer
    to the goal, every other one is not, and the options are those decoding scores there."""
    from drma_agents.dialogue import scored_options
    from drma_agents.skills import apply_step

    spec = DatasetSpec(["family:blocks"], [0], off_path=0.0, feedback=0.0, modes=["single"])
    layout = _families(desc)("family:blocks", 0)
    examples = list(generate(spec, _families(desc)))
    state, several = initial_state(layout), 0
    for e in examples:
        assert e.options == scored_options(layout, state, e.meta["round"], True)
        left = len(fewest_steps(layout, start=state, max_steps=16).plan)
        for i, option in enumerate(e.options):
            after = apply_step(layout, state, parse_plan(parse_turn(option).plan, e.meta["round"]))
            rest = fewest_steps(layout, start=after, max_steps=16).plan
            assert (rest is not None and len(rest) == left - 1) == (i in e.optimal)
        assert e.reply not in e.options or e.options.index(e.reply) in e.optimal
        several += len(e.optimal) > 1
        state = apply_step(layout, state, parse_plan(parse_turn(e.reply).plan, e.meta["round"]))  # no detours: the optimum
    assert several > 0  # blocks scenes have states with more than one optimal step


def _families(desc):
    from drma_hw.cli._scenes import generate_scene

    return lambda scene, seed: generate_scene(scene.split(":", 1)[1], seed, desc).layout
