"""Calibration files: the writer keeps comments, never overwrites without --write and a backup,
refuses results that do not validate; the measurement CSV reader names what is wrong; the
``drma-hw calibrate`` commands do all of it end to end."""

from __future__ import annotations

import json
import shutil
from datetime import datetime, timezone
from pathlib import Path

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from drma_hw.calibrate.errors import CalibrationError, MeasurementFileError
from drma_hw.calibrate.measurements import read_csv, write_csv, columns
from drma_hw.calibrate.synthetic import KinematicErrors, synthesize
from drma_hw.calibrate.writer import CalibrationUpdate, render_update, save_calibration
from drma_hw.cli import main
from drma_hw.description import DEFAULT_DESCRIPTION, load_description

NOW = datetime(2026, 12, 13, 15, 30, 0, tzinfo=timezone.utc)


@pytest.fixture
def robot(tmp_path: Path) -> Path:
    path = tmp_path / "robot.toml"
    shutil.copy(DEFAULT_DESCRIPTION, path)
    return path


UPDATE = CalibrationUpdate(zero_offsets={"left_3": 777}, signs={"right_2": 1}, dh={"left_4": {"a": 0.0301234, "d": -0.0004}}, note="test calibration")


def test_render_keeps_every_comment_and_changes_only_the_values(robot):
    rendered = render_update(robot, UPDATE)
    old, new = rendered.old_text.splitlines(), rendered.text.splitlines()
    assert [line for line in old if line.lstrip().startswith("#")] == [line for line in new if line.lstrip().startswith("#")][:-1]
    assert new[-1] == "# test calibration"
    changed = [line for line in rendered.diff.splitlines() if line.startswith(("+", "-")) and not line.startswith(("+++", "---"))]
    assert len(changed) == 2 * 3 + 2  # three lines replaced; a blank line and the note added
    desc = rendered.description
    assert desc.joint("left_3").can.zero_offset == 777 and desc.joint("right_2").can.sign == 1
    row = next(r for r in desc.arms["left"].dh if r.joint == "left_4")
    assert (row.a, row.d) == (0.0301234, -0.0004)


def test_default_save_writes_a_new_file_and_leaves_the_current_one(robot):
    before = robot.read_bytes()
    saved = save_calibration(render_update(robot, UPDATE), now=NOW)
    assert saved.path == robot.with_name("robot.calibrated-20261213T153000Z.toml") and saved.backup is None
    assert robot.read_bytes() == before
    assert load_description(saved.path).joint("left_3").can.zero_offset == 777
    with pytest.raises(CalibrationError, match="already exists"):
        save_calibration(render_update(robot, UPDATE), now=NOW)
    with pytest.raises(CalibrationError, match="pass --write"):
        save_calibration(render_update(robot, UPDATE), output=robot)
    assert robot.read_bytes() == before


def test_write_replaces_the_current_file_after_a_timestamped_backup(robot):
    before = robot.read_text()
    saved = save_calibration(render_update(robot, UPDATE), write=True, now=NOW)
    assert saved.path == robot and saved.backup == robot.with_name("robot.backup-20261213T153000Z.toml")
    assert saved.backup.read_text() == before
    assert load_description(robot).joint("left_3").can.zero_offset == 777
    assert sorted(p.name for p in robot.parent.iterdir()) == ["robot.backup-20261213T153000Z.toml", "robot.toml"]


def test_a_result_that_does_not_validate_is_refused_and_nothing_written(robot):
    before = robot.read_bytes()
    with pytest.raises(CalibrationError, match="would not validate.*int32"):
        render_update(robot, CalibrationUpdate(zero_offsets={"left_1": 2**31 - 10}))
    with pytest.raises(CalibrationError, match="no \\[joints.elbow\\]"):
        render_update(robot, CalibrationUpdate(zero_offsets={"elbow": 1}))
    assert robot.read_bytes() == before and len(list(robot.parent.iterdir())) == 1


def test_file_changed_since_render_is_not_overwritten(robot):
    rendered = render_update(robot, UPDATE)
    robot.write_text(robot.read_text() + "\n# edited by a colleague\n")
    with pytest.raises(CalibrationError, match="changed on disk"):
        save_calibration(rendered, write=True, now=NOW)
    assert robot.read_text().endswith("# edited by a colleague\n")


# --------------------------------------------------------------------------- measurement CSV
def test_csv_round_trip(tmp_path):
    desc = load_description()
    data = synthesize(desc, KinematicErrors(), np.random.default_rng(0), n_per_side=3)
    write_csv(tmp_path / "m.csv", desc, data, comment="two\nlines")
    back = read_csv(tmp_path / "m.csv", desc)
    assert back.sides == data.sides
    np.testing.assert_array_equal(back.q, data.q)
    np.testing.assert_array_equal(back.p, data.p)


@pytest.mark.parametrize(
    ("body", "match"),
    [
        ("side,x,y,z\nleft,1,2,3\n", r"m.csv:1: header: missing column\(s\) torso"),
        ("{h},extra\n", r"unknown column\(s\) extra"),
        ("{h}\nmiddle,{q},0,0,0\n", r"m.csv:2: column side: 'middle'"),
        ("{h}\nleft,{q},0,nan,0\n", r"m.csv:2: column y: 'nan' is not a finite number"),
        ("{h}\nleft,{q},0,0\n", r"m.csv:2: 18 fields, header has 19"),
        ("# only a comment\n{h}\n", r"header but no measurements"),
    ],
)
def test_csv_errors_name_file_line_and_column(tmp_path, body, match):
    desc = load_description()
    q = ",".join(["0.1"] * desc.n_joints)
    path = tmp_path / "m.csv"
    path.write_text(body.format(h=",".join(columns(desc)), q=q))
    with pytest.raises(MeasurementFileError, match=match):
        read_csv(path, desc)


@settings(max_examples=60, deadline=None)
@given(st.text(alphabet=st.sampled_from(list("left,right0123456789.-e#xyz\n torso_")), max_size=300))
def test_csv_reader_never_fails_with_anything_but_a_clear_error(tmp_path_factory, text):
    desc = load_description()
    path = tmp_path_factory.mktemp("csv") / "m.csv"
    path.write_text(",".join(columns(desc)) + "\n" + text)
    try:
        data = read_csv(path, desc)
    except MeasurementFileError:
        return
    assert np.all(np.isfinite(data.q)) and np.all(np.isfinite(data.p))


# --------------------------------------------------------------------------- the commands
def test_calibrate_kinematics_command_end_to_end(robot, capsys):
    csv = robot.with_name("m.csv")
    assert (
        main(["--robot", str(robot), "calibrate", "synthesize", str(csv), "--samples", "40", "--seed", "3", "--truth", str(robot.with_name("truth.json"))]) == 0
    )
    before = robot.read_bytes()
    capsys.readouterr()
    assert main(["--robot", str(robot), "--json", "calibrate", "kinematics", str(csv), "--dh"]) == 0
    out = json.loads(capsys.readouterr().out)
    assert out["rms_after_m"] < 0.6e-3 < out["rms_before_m"]
    assert out["changed"] and out["backup"] is None and robot.read_bytes() == before
    assert "zero_offset" in out["diff"]
    new = load_description(out["written"])
    assert new.joint("torso").can.zero_offset != load_description(robot).joint("torso").can.zero_offset
    assert "offset.left_7" in out["held"]


def test_calibrate_kinematics_command_refuses_one_pose(robot, capsys):
    desc = load_description(robot)
    data = synthesize(desc, KinematicErrors(), np.random.default_rng(0), n_per_side=1, sides=("left",))
    csv = robot.with_name("one.csv")
    rows = [",".join(columns(desc))] + [",".join(["left", *(str(float(v)) for v in (*data.q[0], *data.p[0]))])] * 12
    csv.write_text("\n".join(rows) + "\n")
    assert main(["--robot", str(robot), "calibrate", "kinematics", str(csv)]) == 2
    err = capsys.readouterr().err
    assert "all 12 samples" in err and "one pose" in err and "Traceback" not in err
    assert sorted(p.name for p in robot.parent.iterdir()) == ["one.csv", "robot.toml"]


def test_lengths_are_written_in_fixed_point_to_a_tenth_of_a_micron(robot):
    rendered = render_update(robot, CalibrationUpdate(dh={"left_3": {"a": 1.23456789e-5, "d": 0.28000004}}))
    assert "a = 0.0000123, d = 0.28," in rendered.text
    row = next(r for r in rendered.description.arms["left"].dh if r.joint == "left_3")
    assert (row.a, row.d) == (0.0000123, 0.28)


def test_an_outlier_is_named_by_its_csv_line(tmp_path):
    desc = load_description()
    data = synthesize(desc, KinematicErrors(), np.random.default_rng(5), n_per_side=30)
    p = data.p.copy()
    p[17] += (0.02, 0.0, 0.0)  # one bumped measurement
    write_csv(tmp_path / "m.csv", desc, type(data)(data.sides, data.q, p), comment="one comment line")
    from drma_hw.calibrate.kinematic import calibrate_kinematics

    result = calibrate_kinematics(desc, read_csv(tmp_path / "m.csv", desc))
    outliers = [w for w in result.warnings if "check that measurement" in w]
    assert len(outliers) == 1 and outliers[0].startswith(f"{tmp_path / 'm.csv'}:20 ")  # comment, header, then rows
