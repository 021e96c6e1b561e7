"""``drma-hw motion``: the paper comparisons from the command line."""

from __future__ import annotations

import json

import pytest

from drma_hw.cli import main


def _strict_json(text: str) -> dict:
    def refuse(token: str) -> None:
        raise AssertionError(f"not valid JSON: {token}")

    return json.loads(text, parse_constant=refuse)


def test_attractor_1d_json_reports_the_paper_numbers(capsys, tmp_path) -> None:
    png = tmp_path / "fig5.png"
    assert main(["--json", "motion", "attractor-1d", "-o", str(png)]) == 0
    data = _strict_json(capsys.readouterr().out)
    assert set(data) == {"plain", "tanh", "arctan"}
    assert data["plain"]["peak_velocity"] > 2.5 > data["tanh"]["peak_velocity"]
    assert data["tanh"]["peak_velocity"] < data["arctan"]["peak_velocity"] < data["plain"]["peak_velocity"]
    assert all(d["converged"] for d in data.values())
    assert png.stat().st_size > 10_000


def test_attractor_1d_text_table(capsys) -> None:
    assert main(["motion", "attractor-1d"]) == 0
    out = capsys.readouterr().out
    assert "plain" in out and "tanh" in out and "arctan" in out and "2.5 m/s" in out


def test_compare_writes_metrics_and_figures(capsys, tmp_path) -> None:
    assert main(["--json", "motion", "compare", "-o", str(tmp_path)]) == 0
    data = _strict_json(capsys.readouterr().out)
    for name in ("improved", "attractor", "rrt"):
        assert data[name]["success"], data[name]["reason"]
        for key in ("peak_joint_speed", "rms_jerk", "sparc", "time_to_converge", "joint_path_length", "planning_time"):
            assert isinstance(data[name][key], float)
    # The constraint term lowers the peak speed on the models' own clock (the paper's point);
    # timed to the limits the improved grasp takes under 2× RRT's limit-timed straight line,
    # with a far smaller jerk.
    assert data["improved"]["planned_peak_joint_speed"] < data["attractor"]["planned_peak_joint_speed"]
    assert data["improved"]["timing"] == "limits"
    assert data["improved"]["duration"] < 2 * data["rrt"]["duration"]
    # far lower jerk than RRT: 31.5 against 50.5 rad/s³ (jerk_slack 0.05 gives the grasp 0.55 of the jerk limit)
    assert data["improved"]["rms_jerk"] < 0.65 * data["rrt"]["rms_jerk"]
    for fig in ("fig10_joint_velocities.png", "fig11_joint_positions.png", "fig12_tool_pose.png", "fig13_workspace.png"):
        assert (tmp_path / fig).stat().st_size > 10_000


def test_compare_on_the_papers_timing_keeps_the_papers_comparison(capsys) -> None:
    assert main(["--json", "motion", "compare", "--timing", "paper", "--arms", "left"]) == 0
    data = _strict_json(capsys.readouterr().out)
    assert data["improved"]["timing"] == "paper"
    assert data["improved"]["peak_joint_speed"] < data["attractor"]["peak_joint_speed"]
    assert data["improved"]["duration"] > 10 * data["rrt"]["duration"]  # the paper's slow, gentle motion


def test_bad_arguments_get_a_clear_error(capsys, tmp_path) -> None:
    assert main(["motion", "attractor-1d", "--duration", "-1"]) == 2
    assert "--duration" in capsys.readouterr().err
    assert main(["motion", "attractor-1d", "--out", str(tmp_path / "missing" / "x.png")]) == 2
    assert "does not exist" in capsys.readouterr().err
    with pytest.raises(SystemExit):  # the old spelling: refused, naming the new one
        main(["motion", "attractor-1d", "--plot", str(tmp_path / "x.png")])
    assert "--plot is now spelled -o/--out PNG" in capsys.readouterr().err
    assert main(["motion", "compare", "--speed", "0.95"]) == 2
    assert "--speed" in capsys.readouterr().err
