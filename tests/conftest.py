"""Shared fixtures: the robot description and its pinocchio model, built once per session."""

from __future__ import annotations

import os

import pytest

os.environ.setdefault("MUJOCO_GL", "egl")
# BLAS threads fight over the two cores of the test machines (4-9x slower small solves);
# must be set before numpy is imported.
for _var in ("OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ.setdefault(_var, "1")

from drma_hw.description import DEFAULT_DESCRIPTION, RobotDescription, load_description  # noqa: E402
from drma_hw.kinematics import RobotModel, build_model  # noqa: E402


@pytest.fixture(scope="session")
def desc() -> RobotDescription:
    return load_description(DEFAULT_DESCRIPTION)


@pytest.fixture(scope="session")
def robot(desc: RobotDescription) -> RobotModel:
    return build_model(desc)
