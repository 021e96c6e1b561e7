"""`drma-hw model show|export` and the CLI conventions every command keeps."""

from __future__ import annotations

import json
import subprocess
import sys

import mujoco
import pinocchio as pin

from drma_hw.cli import main


def test_model_show_json(capsys, desc):
    assert main(["--json", "model", "show"]) == 0
    out = json.loads(capsys.readouterr().out)
    assert [j["name"] for j in out["joints"]] == list(desc.joint_names)
    assert set(out["home_fk"]) == {"left", "right"}
    assert out["home_fk"]["left"]["xyz"][1] > 0 > out["home_fk"]["right"]["xyz"][1]


def test_model_show_text(capsys):
    assert main(["model", "show"]) == 0
    text = capsys.readouterr().out
    assert "left_tool" in text and "right_7" in text and "home pose FK" in text


def test_export_urdf_and_mjcf_load_in_their_tools(tmp_path, desc):
    urdf, mjcf = tmp_path / "robot.urdf", tmp_path / "robot.xml"
    assert main(["model", "export", "--format", "urdf", "-o", str(urdf)]) == 0
    assert main(["model", "export", "--format", "mjcf", "-o", str(mjcf)]) == 0
    model = pin.buildModelFromUrdf(str(urdf))
    assert tuple(model.names[1:]) == desc.joint_names
    m = mujoco.MjModel.from_xml_path(str(mjcf))
    assert m.nu == 15 and m.nsite == 2
    assert {m.body(i).name for i in range(m.nbody)} >= {"base_link", "torso_link", "left_link_7", "right_link_7"}


def test_bad_robot_file_is_one_line_on_stderr(tmp_path, capsys):
    bad = tmp_path / "robot.toml"
    bad.write_text("schema = 1\nname = 'x'\n")
    assert main(["--robot", str(bad), "model", "show"]) == 2
    err = capsys.readouterr().err
    assert err.startswith("drma-hw: error: ") and "base" in err and "missing key" in err
    assert "Traceback" not in err


def test_console_script_exit_code_and_no_traceback(tmp_path):
    proc = subprocess.run(
        [sys.executable, "-m", "drma_hw.cli", "model", "export", "--format", "urdf", "-o", str(tmp_path / "no" / "dir.urdf")],
        capture_output=True,
        text=True,
    )
    assert proc.returncode == 2
    assert "does not exist" in proc.stderr and "Traceback" not in proc.stderr


def test_unknown_format_is_refused_by_argparse(capsys):
    try:
        main(["model", "export", "--format", "sdf", "-o", "x"])
    except SystemExit as exc:
        assert exc.code == 2
    assert "invalid choice" in capsys.readouterr().err


def test_global_flags_work_after_the_command_as_before(capsys):
    assert main(["motion", "attractor-1d", "--json"]) == 0
    after = capsys.readouterr().out
    assert main(["--json", "motion", "attractor-1d"]) == 0
    before = capsys.readouterr().out
    assert json.loads(after) == json.loads(before)


def test_robot_flag_after_the_command_selects_the_file(tmp_path, capsys):
    bad = tmp_path / "robot.toml"
    bad.write_text("schema = 1\nname = 'x'\n")
    assert main(["model", "show", "--robot", str(bad)]) == 2
    after = capsys.readouterr().err
    assert main(["--robot", str(bad), "model", "show"]) == 2
    assert capsys.readouterr().err == after and str(bad) in after


def test_debug_after_the_command_shows_the_traceback(tmp_path):
    bad = tmp_path / "robot.toml"
    bad.write_text("schema = 1\nname = 'x'\n")
    proc = subprocess.run([sys.executable, "-m", "drma_hw.cli", "model", "show", "--robot", str(bad), "--debug"], capture_output=True, text=True)
    assert proc.returncode != 0 and "Traceback" in proc.stderr


def test_a_flag_left_out_after_the_command_keeps_the_one_given_before():
    from drma_hw.cli import build_parser

    args = build_parser().parse_args(["--json", "--robot", "r.toml", "run", "bottles-1", "--backend", "mujoco"])
    assert args.json is True and args.robot == "r.toml" and args.debug is False
    args = build_parser().parse_args(["run", "bottles-1", "--backend", "mujoco", "--json"])
    assert args.json is True and args.robot is None
