"""Every reply schema the agents can send compiles into a llama.cpp grammar, and a schema that
does not is a ProviderError before anything is sampled (llama-cpp-python 0.3.38 crashed the
process in sampling when its grammar parser refused a schema)."""

from __future__ import annotations

import pytest

from drma_hw.description import load_description
from drma_sim.scenes import SCENE_NAMES, build_scene

from drma_agents.dialogue import masks
from drma_agents.errors import ProviderError
from drma_agents.parse import plan_schema, turn_schema
from drma_agents.providers.embedded import EmbeddedClient
from drma_agents.search import fewest_steps
from drma_agents.skills import apply_step
from drma_agents.world import initial_state


@pytest.fixture(scope="module")
def client() -> EmbeddedClient:
    return EmbeddedClient(n_ctx=512, n_threads=1)


def reply_schemas(scene: str) -> list[dict]:
    """The schemas of every turn on the optimal rollout of ``scene``: both modes, masked and
    unmasked, every round up to the scene's step limit."""
    layout = build_scene(scene, load_description(), 0).layout
    state = initial_state(layout)
    states = [state]
    for step in fewest_steps(layout).plan or ():
        state = apply_step(layout, state, step)
        states.append(state)
    out = []
    for round_no, state in enumerate(states, start=1):
        for sides in (("left",), ("right",)):  # DRMA: each agent masks its own arm
            m = masks(layout, state, sides)
            out += [turn_schema(round_no, final, m["left"], m["right"]) for final in (False, True)]
        both = masks(layout, state, ("left", "right"))  # the single agent plans both arms
        out.append(plan_schema(round_no, both["left"], both["right"]))
    out += [turn_schema(layout.max_steps, final) for final in (False, True)] + [plan_schema(layout.max_steps)]
    return out


@pytest.mark.parametrize("scene", SCENE_NAMES)
def test_every_reply_schema_compiles_in_llama_cpp(client: EmbeddedClient, scene: str) -> None:
    schemas = reply_schemas(scene)
    assert len(schemas) > 10
    for schema in schemas:
        grammar = client.grammar(schema)
        assert grammar is client.grammar(schema)  # compiled once, then reused


def test_a_schema_llama_cpp_cannot_compile_is_a_provider_error_not_a_crash(client: EmbeddedClient) -> None:
    # "At most 5000 characters" becomes 5000 nested optional rules: 0.3.36's grammar parser
    # refuses it (its repetition threshold), 0.3.38's too (nesting deeper than 256).
    deep = {"type": "object", "properties": {"message": {"type": "string", "maxLength": 5000}}, "required": ["message"]}
    with pytest.raises(ProviderError, match="grammar"):
        client.grammar(deep)
    with pytest.raises(ProviderError, match="grammar"):
        client.complete([{"role": "user", "content": "hi"}], deep, max_tokens=4)
