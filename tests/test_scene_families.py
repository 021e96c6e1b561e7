"""Task families: seeded, varied, every scene solvable within its step limit, its optimum valid.

The default run sweeps a few seeds per family with small scenes (the search over 4-6
bottles takes tens of seconds per scene); ``benchmarks/bench_families.py`` sweeps seeds
0-199 of every family with default options and writes the result to ``docs/scenes.md``.
"""

from __future__ import annotations

import pytest

from drma_agents.prompts import agent_system, agent_turn
from drma_agents.search import fewest_steps
from drma_agents.session import symbolic_world
from drma_agents.solvable import ValidatedSearch, search_optimum
from drma_agents.world import initial_state
from drma_sim.errors import SceneError
from drma_sim.families import FAMILIES, PAPER_STEP_LIMIT, STEP_MARGIN, generate_scene, hand_overs
from drma_sim.scene_file import scene_from_text, scene_text
from drma_sim.scene_spec import Reach

SMALL = {"bottles": {"bottles": 2}, "blocks": {"blocks": 2}, "rope": {}}


@pytest.fixture(scope="module")
def reach(desc):
    return Reach.of(desc)


@pytest.fixture(scope="module")
def solver(desc):
    """What the CLI passes: the optimum, every step of it validated."""
    return ValidatedSearch(desc)


@pytest.mark.parametrize("family", [f for f in FAMILIES if f != "rope"])
def test_prompts_differ_across_generated_seeds(desc, reach, solver, family):
    """The first prompt an agent reads (system prompt and round-1 observation) differs from seed to seed."""
    prompts = []
    for seed in (0, 1, 2):
        lay = generate_scene(family, seed, desc, solver=solver, reach=reach, **SMALL[family]).layout
        prompts.append(agent_system(lay, "left") + agent_turn(lay, initial_state(lay), "left", 1, [], [], False))
    assert len(set(prompts)) == 3


def test_rope_seeds_differ_in_geometry_not_in_the_compact_prompt(desc, reach, solver):
    """Every rope scene is the same symbolic task (both ends, the groove, Place): the compact
    prompt names locations without their geometry, so the seeds differ where it matters for
    them, in the motion layer (rope length, turn, groove distance)."""
    scenes = [generate_scene("rope", seed, desc, solver=solver, reach=reach, **SMALL["rope"]) for seed in (0, 1, 2)]
    assert len({scene_text(s) for s in scenes}) == 3
    assert len({tuple(o.position for o in s.layout.objects) for s in scenes}) == 3


@pytest.mark.parametrize("family", FAMILIES)
def test_same_seed_same_scene_file(desc, reach, solver, family):
    a = scene_text(generate_scene(family, 4, desc, solver=solver, reach=reach, **SMALL[family]))
    b = scene_text(generate_scene(family, 4, desc, solver=solver, reach=reach, **SMALL[family]))
    assert a == b
    back = scene_from_text(a, desc, solver=search_optimum, reach=reach)  # a generated file passes the file checks, solver included
    assert back.layout.max_steps >= PAPER_STEP_LIMIT


@pytest.mark.parametrize("family", FAMILIES)
@pytest.mark.parametrize("seed", range(4))
def test_generated_scene_is_solvable_in_its_limit_and_its_optimum_passes_full_validation(desc, reach, solver, family, seed):
    scene = generate_scene(family, seed, desc, solver=solver, reach=reach, **SMALL[family])
    lay = scene.layout
    plan = fewest_steps(lay).plan
    assert plan is not None and len(plan) == scene.spec.extra["source"]["optimum"]
    assert lay.max_steps == (PAPER_STEP_LIMIT if len(plan) <= PAPER_STEP_LIMIT else len(plan) + STEP_MARGIN)
    validator, env = symbolic_world(desc, lay)  # IK, collisions and the attractor motion path, as drma-hw run validates
    for step in plan:
        verdict = validator.validate_plan(step, env.state, env.q)
        assert verdict.ok, f"{family} seed {seed}: {step}: {verdict.failure}"
        assert env.execute(step, verdict.keyframes).ok
    assert env.success()


def test_bottle_options_set_counts_kinds_and_trays(desc, reach, solver):
    scene = generate_scene("bottles", 11, desc, solver=solver, reach=reach, bottles=3, kinds=3)
    lay = scene.layout
    bottles = [o for o in lay.objects if o.shape == "cylinder"]
    trays = [loc for loc in lay.locations if loc.kind == "tray"]
    assert len(bottles) == 3 and len({o.kind for o in bottles}) == 3 and len(trays) == 3
    assert all(t.capacity is not None and t.capacity >= sum(1 for g in lay.goal.values() if g == t.name) for t in trays)
    assert "holds at most" in agent_system(lay, "right")  # the prompt tells the agents the trays' capacity
    assert any(loc.kind == "shared" and loc.reachable_by == ("left", "right") for loc in lay.locations)


def test_bottles_family_has_pre_placed_bottles_hand_overs_and_spare_slots(desc, reach):
    features = {"pre_placed": 0, "hand_over": 0, "spare_slot": 0, "central_tray": 0}
    for seed in range(12):
        lay = generate_scene("bottles", seed, desc, solver=None, reach=reach, bottles=3).layout
        features["pre_placed"] += any(o.location == lay.goal[o.name] for o in lay.objects)
        features["hand_over"] += bool(hand_overs(lay))
        features["spare_slot"] += any(loc.capacity and loc.capacity > list(lay.goal.values()).count(loc.name) for loc in lay.locations)
        features["central_tray"] += any(loc.kind == "tray" and loc.reachable_by == ("left", "right") for loc in lay.locations)
    assert all(n > 0 for n in features.values()), features


@pytest.mark.parametrize(("family", "options", "message"), [
    ("towels", {}, "unknown task family 'towels'"),
    ("bottles", {"bottles": 7}, "bottles must be an integer from 1 to 6"),
    ("bottles", {"bottles": 2, "kinds": 3}, "3 kinds need at least 3 bottles"),
    ("blocks", {"bottles": 2}, "family 'blocks' has no option 'bottles'"),
    ("rope", {"blocks": 3}, "family 'rope' has no option 'blocks'"),
])
def test_bad_family_or_option_is_refused(desc, reach, solver, family, options, message):
    with pytest.raises(SceneError, match=message):
        generate_scene(family, 0, desc, solver=solver, reach=reach, **options)


def test_negative_seed_is_refused(desc):
    with pytest.raises(SceneError, match="non-negative"):
        generate_scene("rope", -1, desc, solver=None)
