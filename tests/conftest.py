"""Shared fixtures: the robot description and its pinocchio model, built once per session;
the bottles-1 twin behind a PhysicalEnvironment (``twin_env``)."""

from __future__ import annotations

import os

import pytest

os.environ.setdefault("MUJOCO_GL", "egl")
# BLAS threads fight over the two cores of the test machines (4-9x slower small solves);
# must be set before numpy is imported.
for _var in ("OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ.setdefault(_var, "1")

from hypothesis import settings

# Hypothesis explores for real but from a seed derived from each test's name, so every run of
# the suite draws the same examples ("ci", the default); HYPOTHESIS_PROFILE=explore draws new
# ones each run and keeps failures in the example database (to hunt counterexamples by hand).
settings.register_profile("ci", derandomize=True, database=None, deadline=None, print_blob=True)
settings.register_profile("explore", derandomize=False, deadline=None, print_blob=True)
settings.load_profile(os.environ.get("HYPOTHESIS_PROFILE", "ci"))

from drma_hw.description import DEFAULT_DESCRIPTION, RobotDescription, load_description
from drma_hw.kinematics import RobotModel, build_model


@pytest.fixture(scope="session")
def desc() -> RobotDescription:
    return load_description(DEFAULT_DESCRIPTION)


@pytest.fixture(scope="session")
def robot(desc: RobotDescription) -> RobotModel:
    return build_model(desc)


@pytest.fixture
def twin_env(desc: RobotDescription):
    """``(env, backend, events)``: a PhysicalEnvironment on the bottles-1 twin (4 ms, not real
    time), its safety layer checking the executable stream; ``events`` collects progress."""
    from drma_agents.execution import ExecutionSettings, PhysicalEnvironment
    from drma_agents.validation import SceneKinematics, Validator, attractor_motion_check
    from drma_agents.world import Observation
    from drma_hw.loop import ControlLoop
    from drma_sim.backend import MujocoBackend
    from drma_sim.observe import observe
    from drma_sim.scenes import build_scene
    from drma_sim.success import check_success

    period = 0.004
    scene = build_scene("bottles-1", desc, 0)
    layout = scene.layout
    events: list[tuple[str, dict]] = []
    with MujocoBackend(desc, scene, period=period) as be:
        be.enable()
        loop = ControlLoop.for_robot(be, desc, period, realtime=False, handle_signals=False)
        safety = Validator(layout, SceneKinematics(desc, layout, motion_check=attractor_motion_check))

        def observe_scene() -> Observation:
            o = observe(be.twin)
            return Observation(objects=o.positions, holding=o.held)

        # Motions timed to the limits last about a second: progress every 0.1 s of motion, so the
        # tests can act (inject a fault, drop a part) in the middle of one.
        env = PhysicalEnvironment(
            layout,
            desc,
            be,
            loop,
            safety,
            observe_scene,
            lambda: check_success(be.twin).success,
            settings=ExecutionSettings(progress_every_s=0.1),
            progress=lambda kind, f: events.append((kind, f)),
        )
        yield env, be, events
