"""Only what pyproject.toml cannot say: the robot's calibration files ship inside the wheel.

``calibration/`` stays at the top of the repository (the one source of truth, SPEC §2); a
non-editable install has no repository, so the build copies the folder's TOML files into
``drma_hw/calibration/``, where :func:`drma_hw.description.shipped_calibration` finds them.
"""

from pathlib import Path
import shutil

from setuptools import setup
from setuptools.command.build_py import build_py


class BuildWithCalibration(build_py):
    def run(self) -> None:
        super().run()
        target = Path(self.build_lib) / "drma_hw" / "calibration"
        target.mkdir(parents=True, exist_ok=True)
        for src in sorted(Path(__file__).parent.joinpath("calibration").glob("*.toml")):
            shutil.copy2(src, target / src.name)


setup(cmdclass={"build_py": BuildWithCalibration})
