"""``drma-hw bench``: seeded trials on several processes, the paper's table beside ours."""

from __future__ import annotations

import csv
import json
from pathlib import Path

from drma_hw.cli import main

SCRIPT = Path(__file__).parent / "data" / "bottles-1-drma-optimal.jsonl"


def test_bench_grid_on_two_processes_writes_the_papers_table(tmp_path, capsys) -> None:
    out = tmp_path / "bench"
    code = main(["--json", "bench", "--tasks", "bottles-1", "--modes", "drma", "--feedback", "on,off", "--trials", "2",
                 "--llm", f"script:{SCRIPT}", "--jobs", "2", "--out", str(out)])
    assert code == 0
    data = json.loads(capsys.readouterr().out)
    groups = {(g["task"], g["mode"], g["feedback"]): g for g in data["groups"]}
    on, off = groups[("bottles-1", "drma", "yes")], groups[("bottles-1", "drma", "no")]
    # the scripted optimal plan: every trial succeeds in the optimum's 4 steps, one plan each
    assert on["asr"] == off["asr"] == 1.0 and on["ans"] == 4.0 and on["anp"] == 4.0 and on["trials"] == 2
    assert data["optimum"]["bottles-1"] == 4
    assert (on["paper_asr"], on["paper_ans"], on["paper_anp"]) == (1.0, 5.0, 5.7) and off["paper_asr"] is None
    md = (out / "bench.md").read_text()
    assert "| bottles-1 | DRMA | yes | 2 | 100% | 4.0 | 4.0 |" in md and "157.46 s" in md
    assert "drma-hw bench --tasks bottles-1 --modes drma --feedback on,off --trials 2" in md
    rows = list(csv.DictReader((out / "trials.csv").open()))
    assert sorted((r["feedback"], r["seed"]) for r in rows) == [("False", "0"), ("False", "1"), ("True", "0"), ("True", "1")]
    assert all((Path(r["out"]) / "transcript.jsonl").is_file() for r in rows)  # each trial keeps its run folder
    assert (out / "bench.png").stat().st_size > 0 and (out / "bench.csv").is_file()


def test_bench_rejects_an_unknown_task(capsys) -> None:
    try:
        main(["bench", "--tasks", "bottles-3"])
    except SystemExit as exc:
        assert exc.code == 2
    assert "choose from bottles-1, bottles-2, rope, blocks" in capsys.readouterr().err
