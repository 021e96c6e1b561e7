"""An installed package (not the checkout) finds the robot's calibration files."""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent


def test_the_build_ships_the_calibration_files_where_the_loader_looks(tmp_path) -> None:
    build = tmp_path / "lib"
    subprocess.run(
        [sys.executable, "setup.py", "-q", "egg_info", "--egg-base", str(tmp_path), "build_py", "--build-lib", str(build)],
        cwd=ROOT,
        check=True,
        capture_output=True,
        env={**os.environ, "SETUPTOOLS_USE_DISTUTILS": "local"},
    )
    shipped = sorted(p.name for p in (build / "drma_hw" / "calibration").glob("*.toml"))
    assert shipped == sorted(p.name for p in (ROOT / "calibration").glob("*.toml"))
    # Imported from the build, away from the checkout, the default description is the shipped one.
    code = "import drma_hw.description as d; print(d.DEFAULT_DESCRIPTION); print(d.load_description().n_joints)"
    out = subprocess.run(
        [sys.executable, "-c", code], cwd=tmp_path, check=True, capture_output=True, text=True, env={**os.environ, "PYTHONPATH": str(build)}
    ).stdout.split()
    assert out == [str(build / "drma_hw" / "calibration" / "nursing_robot.toml"), "15"]
