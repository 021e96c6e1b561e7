"""``drma-hw replay``: a broken transcript is one clear error, and a run recorded on the twin
or the robot replays against what that backend reported, not against the skill model."""

from __future__ import annotations

import json
from pathlib import Path

import pytest

from drma_agents.dialogue import LLMSettings
from drma_agents.environment import StepOutcome
from drma_agents.errors import TranscriptError
from drma_agents.replay import replay
from drma_agents.runner import RunConfig, run_task
from drma_agents.session import ProviderChoice, make_planner, symbolic_world
from drma_agents.transcript import Transcript, read_transcript
from drma_hw.cli import main
from drma_hw.description import load_description


@pytest.fixture(scope="module")
def desc():
    return load_description()


@pytest.fixture(scope="module")
def layout(desc):
    from drma_sim.scenes import build_scene

    return build_scene("bottles-1", desc, 0).layout


class SlipperyWorld:
    """A stand-in for physics: the first step fails (the bottle slipped off the cup) and
    changes nothing, where the skill model says it succeeds."""

    def __init__(self, env) -> None:
        self.env, self.slipped = env, False

    def observe(self):
        return self.env.observe()

    def execute(self, plan, keyframes):
        if not self.slipped:
            self.slipped = True
            return StepOutcome(False, "the bottle slipped off the cup", 1.5)
        return self.env.execute(plan, keyframes)

    def success(self) -> bool:
        return self.env.success()


def _physical_run(desc, layout, path: Path) -> None:
    planner = make_planner("drma", ProviderChoice("search"), LLMSettings(), 4, layout)
    validator, env = symbolic_world(desc, layout)
    with Transcript(path) as tr:
        result = run_task(layout, planner, validator, SlipperyWorld(env), RunConfig(), tr, meta={"backend": "mujoco"})
    assert result.success and result.failures == {"execution": 1}


def test_a_twin_run_replays_against_its_recorded_observations_and_outcomes(desc, layout, tmp_path) -> None:
    path = tmp_path / "transcript.jsonl"
    _physical_run(desc, layout, path)
    rep = replay(path, desc)
    assert rep.against == "recorded observations" and rep.result.success and rep.result.failures == {"execution": 1}
    # On the symbolic world the slipped step would have succeeded: the old replay diverged there.
    records = read_transcript(path)
    records[0]["meta"]["backend"] = "symbolic"
    path.write_text("\n".join(json.dumps(r) for r in records) + "\n")
    with pytest.raises(TranscriptError, match="replay diverged"):
        replay(path, desc)


@pytest.mark.parametrize(
    ("line", "words"),
    [
        ('{"round": 1, "agent": "left_arm"}', 'has no "type" field'),
        ('["llm_call", 1]', "must be a JSON object, not list"),
        ('"a string"', "must be a JSON object, not str"),
    ],
)
def test_a_bad_transcript_line_is_one_error_naming_the_line(desc, layout, tmp_path, capsys, line: str, words: str) -> None:
    path = tmp_path / "transcript.jsonl"
    _physical_run(desc, layout, path)
    lines = path.read_text().splitlines()
    lines.insert(2, line)
    path.write_text("\n".join(lines) + "\n")
    with pytest.raises(TranscriptError, match=f"{path}:3: "):
        read_transcript(path)
    assert main(["replay", str(path)]) == 2
    err = capsys.readouterr().err
    assert words in err and err.count("\n") == 1 and "Traceback" not in err


@pytest.mark.parametrize("key", ["layout", "mode", "max_replans", "feedback"])
def test_a_run_start_without_a_field_is_one_error_naming_it(desc, layout, tmp_path, capsys, key: str) -> None:
    path = tmp_path / "transcript.jsonl"
    _physical_run(desc, layout, path)
    records = read_transcript(path)
    del records[0][key]
    path.write_text("\n".join(json.dumps(r) for r in records) + "\n")
    assert main(["replay", str(path)]) == 2
    err = capsys.readouterr().err
    assert f"the run_start record has no {key!r} field" in err and err.count("\n") == 1


def test_an_llm_call_without_its_reply_is_one_error(desc, layout, tmp_path, capsys) -> None:
    path = tmp_path / "transcript.jsonl"
    _physical_run(desc, layout, path)
    records = read_transcript(path)
    del next(r for r in records if r["type"] == "llm_call")["reply"]
    path.write_text("\n".join(json.dumps(r) for r in records) + "\n")
    assert main(["replay", str(path)]) == 2
    assert "the llm_call record has no 'reply' field" in capsys.readouterr().err
