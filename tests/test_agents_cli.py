"""``drma-hw run --backend symbolic``, ``drma-hw agents`` and ``drma-hw replay`` from the command line."""

from __future__ import annotations

import json

import pytest

from drma_hw.cli import main


def _script(path) -> None:
    def talk(a):
        return {"agent": a, "content": json.dumps({"message": "Please summarize.", "next": "summarize"})}

    def plan(a, r, left, right):
        return {"agent": a, "content": json.dumps({"plan": {"round": r, "left_arm": left, "right_arm": right}, "message": "ok"})}

    lines = [
        talk("left_arm"),
        plan("right_arm", 1, "Grasp bottle_1", "Grasp bottle_9"),  # refused: unknown object
        talk("left_arm"),
        plan("right_arm", 1, "Grasp bottle_1", "Grasp bottle_2"),
        talk("right_arm"),
        plan("left_arm", 2, "Move To left_tray", "Move To right_tray"),
        talk("left_arm"),
        plan("right_arm", 3, "Place", "Place"),
        talk("right_arm"),
        plan("left_arm", 4, "Reset", "Reset"),
    ]
    path.write_text("\n".join(json.dumps(x) for x in lines) + "\n")


def _symbolic(script, out) -> list[str]:
    return ["run", "bottles-1", "--backend", "symbolic", "--llm", f"script:{script}", "--out", str(out), "--quiet"]


def test_run_then_replay_reproduces_the_transcript(tmp_path, capsys) -> None:
    script, tr = tmp_path / "s.jsonl", tmp_path / "run" / "transcript.jsonl"
    _script(script)
    assert main(["--json", *_symbolic(script, tmp_path / "run")]) == 0
    out = json.loads(capsys.readouterr().out)
    assert out["success"] and out["steps"] == 4 and out["planning_iterations"] == 5 and out["failures"] == {"capability": 1}
    assert out["execution_time_s"] == out["planning_time_s"] and out["motion_time_s"] == 0.0  # nothing moves: AET is planning time
    kinds = [json.loads(line)["type"] for line in tr.read_text().splitlines()]
    assert kinds[0] == "run_start" and kinds[-1] == "run_end" and {"llm_call", "proposal", "verdict", "step"} <= set(kinds)
    assert main(["--json", "replay", str(tr)]) == 0
    rep = json.loads(capsys.readouterr().out)
    assert rep["identical"] and rep["result"]["steps"] == 4 and rep["compared"] >= 19


def test_replay_reports_where_a_tampered_transcript_diverges(tmp_path, capsys) -> None:
    script, tr = tmp_path / "s.jsonl", tmp_path / "run" / "transcript.jsonl"
    _script(script)
    main(_symbolic(script, tmp_path / "run"))
    records = [json.loads(line) for line in tr.read_text().splitlines()]
    verdict = next(r for r in records if r["type"] == "verdict")
    verdict["reason"] = "edited by hand"
    tr.write_text("\n".join(json.dumps(r) for r in records) + "\n")
    capsys.readouterr()
    assert main(["replay", str(tr)]) == 2
    assert "replay diverged at verdict #1 (round 1): reason" in capsys.readouterr().err


def test_optimum_command_lists_each_scene(capsys) -> None:
    assert main(["--json", "agents", "optimum", "--scene", "rope"]) == 0
    (row,) = json.loads(capsys.readouterr().out)
    assert row["steps"] == 4 and row["plan"][0] == "left_arm: Grasp rope_end_left; right_arm: Grasp rope_end_right"


def test_replay_in_another_process_is_identical(tmp_path) -> None:
    """Nothing in a run depends on per-process state (hash seeds, dict order, clocks)."""
    import os
    import subprocess
    import sys

    script, tr = tmp_path / "s.jsonl", tmp_path / "run" / "transcript.jsonl"
    _script(script)
    run = [sys.executable, "-m", "drma_hw.cli"]
    env = dict(os.environ, PYTHONHASHSEED="1")
    subprocess.run(run + _symbolic(script, tmp_path / "run"), check=True, env=env, capture_output=True)
    env["PYTHONHASHSEED"] = "2"
    out = subprocess.run(run + ["replay", str(tr)], env=env, capture_output=True, text=True)
    assert out.returncode == 0, out.stderr
    assert "identical" in out.stdout


def test_the_old_agents_commands_name_their_new_spelling(capsys) -> None:
    assert main(["agents", "run", "bottles-1", "--provider", "search"]) == 2
    assert "`drma-hw agents run` is now `drma-hw run TASK --backend symbolic`" in capsys.readouterr().err
    assert main(["agents", "bench", "--trials", "1"]) == 2
    assert "`drma-hw agents bench` is now `drma-hw bench`" in capsys.readouterr().err
    for old, new in (
        (["--no-feedback"], "--feedback off"),
        (["--provider", "search"], "--llm PROVIDER[:MODEL]"),
        (["--gguf", "m.gguf"], "--llm embedded:FILE"),
    ):
        with pytest.raises(SystemExit):
            main(["run", "bottles-1", *old])
        assert f"{old[0]} is now spelled {new}" in capsys.readouterr().err


def test_every_command_that_writes_files_spells_it_out(capsys) -> None:
    """One spelling per idea: where a command writes is --out (-o), never --output."""
    from drma_hw.cli import _subparsers, build_parser

    for p in _subparsers(build_parser()):
        flags = {s for a in p._actions if a.help != "==SUPPRESS==" for s in a.option_strings}
        assert "--output" not in flags and "--no-feedback" not in flags and "--provider" not in flags, p.prog


def test_every_command_help_uses_the_one_vocabulary() -> None:
    """One spelling per idea in every command's --help: --llm PROVIDER[:MODEL], --feedback
    on|off, --scene NAME|FILE and --scenes GLOB, -o/--out, --seed N (a non-negative integer)
    and --seeds A-B, --overwrite, --json and -v everywhere."""
    import argparse

    from drma_hw.cli import _subparsers, build_parser
    from drma_hw.cli._common import seed_arg, seed_list

    top = build_parser()
    for p in [top, *_subparsers(top)]:
        opts = {s: a for a in p._actions if a.help != argparse.SUPPRESS for s in a.option_strings}
        where = p.prog
        assert {"--json", "-v", "--verbose", "--robot"} <= set(opts), where
        if "--out" in opts or "-o" in opts:
            assert opts["--out"] is opts["-o"], f"{where}: -o and --out are one option"
        if "--seed" in opts:
            assert opts["--seed"].type is seed_arg, f"{where}: --seed is a non-negative integer"
        if "--seeds" in opts:
            assert opts["--seeds"].type is seed_list and opts["--seeds"].metavar.startswith("A-B"), where
        if "--llm" in opts:
            assert opts["--llm"].metavar.startswith("PROVIDER[:MODEL]"), where
        if "--feedback" in opts:
            a = opts["--feedback"]
            assert tuple(a.choices or ()) == ("on", "off") or a.metavar == "on,off", where
        if "--scene" in opts:
            assert opts["--scene"].metavar == "NAME|FILE", where
        if "--scenes" in opts:
            assert opts["--scenes"].metavar == "GLOB", where
        if "--overwrite" in opts:
            assert isinstance(opts["--overwrite"], argparse._StoreTrueAction), where
