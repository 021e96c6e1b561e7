"""The mujoco backend behind the shared control loop, and the twin as the drive emulator's plant."""

from __future__ import annotations

import numpy as np
import pytest

from drma_hw.backend import Lifecycle
from drma_hw.can.plant import Plant
from drma_hw.description import load_description
from drma_hw.loop import COMPLETED, FAULTED, ControlLoop
from drma_hw.motion import plan_joint_move
from drma_sim.backend import MujocoBackend
from drma_sim.demo import run_demo
from drma_sim.errors import TwinError
from drma_sim.plant import TwinPlant
from drma_sim.scenes import build_scene

PERIOD = 0.004


@pytest.fixture(scope="module")
def desc():
    return load_description()


@pytest.fixture(scope="module")
def scene(desc):
    return build_scene("bottles-1", desc, 0)


def _loop(be, desc):
    return ControlLoop.for_robot(be, desc, PERIOD, realtime=False, handle_signals=False)


def test_lifecycle_rejects_commands_until_enabled_and_enabling_never_moves(desc, scene):
    be = MujocoBackend(desc, scene, period=PERIOD)
    assert be.lifecycle == Lifecycle.UNCONFIGURED
    with pytest.raises(TwinError, match="not connected"):
        be.read()
    with be:
        assert be.lifecycle == Lifecycle.INACTIVE
        with pytest.raises(TwinError, match="needs an active backend"):
            be.write(desc.home)
        q0 = be.read().q
        be.enable()
        for _ in range(50):
            be.sync()
        st = be.read()
        assert st.lifecycle == Lifecycle.ACTIVE
        assert np.max(np.abs(st.q - q0)) < 1e-4
        assert st.extra["sim_time"] == pytest.approx(50 * PERIOD)
        with pytest.raises(TwinError, match="15 finite numbers"):
            be.write(np.full(15, np.nan))
        with pytest.raises(TwinError, match="unknown suction cup"):
            be.write(desc.home, {"middle": True})
    be.close()  # second close is harmless
    assert be.lifecycle == Lifecycle.UNCONFIGURED


def test_period_must_be_whole_timesteps(desc, scene):
    with pytest.raises(TwinError, match="whole multiple"):
        MujocoBackend(desc, scene, period=0.003)


def test_loop_plays_a_planned_move_on_the_twin(desc, scene):
    q_goal = desc.home.copy()
    q_goal[desc.index("left_2")] -= 0.3
    q_goal[desc.index("torso")] += 0.2
    with MujocoBackend(desc, scene, period=PERIOD) as be:
        be.enable()
        traj = plan_joint_move(desc, be.read().q, q_goal, PERIOD)
        result = _loop(be, desc).execute(traj)
        assert result.status == COMPLETED
        assert result.final_error < 0.01
        assert be.read().extra["sim_time"] == pytest.approx(result.stats.ticks * PERIOD)


def test_estop_latches_and_brakes_where_it_stopped(desc, scene):
    with MujocoBackend(desc, scene, period=PERIOD) as be:
        be.enable()
        q = desc.home.copy()
        q[desc.index("right_1")] += 0.2
        traj = plan_joint_move(desc, desc.home, q, PERIOD)
        for i in range(len(traj) // 2):
            be.write(traj.q[i])
            be.sync()
        be.estop()
        stopped = be.read().q
        with pytest.raises(TwinError):
            be.write(q)
        for _ in range(100):
            be.sync()
        st = be.read()
        assert st.lifecycle == Lifecycle.ERROR
        assert np.max(np.abs(st.q - stopped)) < 0.02  # brakes hold: the arm does not finish the move
        be.reset()
        assert be.lifecycle == Lifecycle.INACTIVE


def test_injected_drive_fault_ends_the_loop_with_that_fault(desc, scene):
    with MujocoBackend(desc, scene, period=PERIOD) as be:
        be.enable()
        q = desc.home.copy()
        q[desc.index("left_4")] -= 0.4
        traj = plan_joint_move(desc, desc.home, q, PERIOD)

        def on_tick(tick, state, verdict):
            if tick == 20:
                be.inject_fault("left_4", "emcy_overcurrent", "left_4 drive overcurrent")

        result = _loop(be, desc).execute(traj, on_tick=on_tick)
        assert result.status == FAULTED and result.fault.code == "emcy_overcurrent"
        assert be.lifecycle == Lifecycle.ERROR


@pytest.mark.parametrize(
    "name, objects, whole_task",
    [
        ("bottles-1", {"bottle_1", "bottle_2"}, True),
        ("bottles-2", {"bottle_1", "bottle_2"}, True),
        ("rope", {"rope_end_left", "rope_end_right"}, True),  # both ends carried together
        ("blocks", {"block_1"}, False),  # the others need hand-overs: left to the agents
    ],
)
def test_scripted_pick_and_place_through_planner_and_loop(desc, name, objects, whole_task):
    r = run_demo(build_scene(name, desc, 2))
    assert r.execution.status == COMPLETED
    assert {p.object for p in r.picks} == objects
    placed = {p.object for p in r.success.placements if p.ok}
    assert objects <= placed, r.success.reasons()
    assert r.success.arms_home
    assert r.success.success == whole_task, r.success.reasons()


def test_scripted_demo_lays_a_generated_rope_lying_the_other_way_round(desc):
    """A family's rope (seed 2: the end named first lies on the robot's right): each arm takes
    the end on its own side, and the rope lands in the groove by physics."""
    from drma_agents.solvable import ValidatedSearch
    from drma_sim.families import generate_scene

    scene = generate_scene("rope", 2, desc, solver=ValidatedSearch(desc))
    ends = sorted(scene.layout.objects, key=lambda o: -o.position[1])
    assert ends[0].name > ends[1].name  # the alphabetical order would cross the arms
    r = run_demo(scene)
    assert r.execution.status == COMPLETED
    assert {(p.side, p.object) for p in r.picks} == {("left", ends[0].name), ("right", ends[1].name)}
    assert r.success.success, r.success.reasons()


def test_twin_plant_follows_targets_and_reports_vacuum(desc, scene):
    plant = TwinPlant(scene)
    assert isinstance(plant, Plant)
    plant.reset(desc.home)
    q = desc.home.copy()
    q[desc.index("left_7")] += 0.1
    t0 = plant.twin.time
    for _ in range(4):  # 1 ms SYNCs on a 2 ms twin timestep: time is carried, not doubled
        plant.step(desc.home, {"left": False, "right": False}, 0.001)
    assert plant.twin.time - t0 == pytest.approx(0.004)
    for _ in range(250):
        qm, dq, vac = plant.step(q, {"left": True}, 0.004)
    assert abs(qm[desc.index("left_7")] - q[desc.index("left_7")]) < 5e-3
    assert vac == {"left": False, "right": False}  # sucking air: no part, no vacuum


def test_observation_follows_the_physics(desc):
    from drma_sim.observe import observe, observed_layout

    scene = build_scene("bottles-2", desc, 1)
    with MujocoBackend(desc, scene, period=PERIOD) as be:
        before = observe(be.twin)
        assert before.locations == {"bottle_1": "left_area", "bottle_2": "right_area"}
        assert before.held == {"left": None, "right": None}
    # the demo's trajectory played straight into a twin, observed on the way
    from drma_sim.demo import choose_picks, plan_demo
    from drma_sim.twin import Twin

    tw = Twin(scene)
    traj = plan_demo(scene, choose_picks(scene), PERIOD)
    held_midway = None
    for i in range(len(traj)):
        tw.set_suction(traj.suction_at(i))
        tw.advance(traj.q[i], PERIOD)
        if i == len(traj) // 2:
            held_midway = observe(tw)
    assert held_midway.locations == {"bottle_1": "held:left", "bottle_2": "held:right"}
    tw.advance(desc.home, 0.5)
    after = observed_layout(tw)
    assert {o.name: o.location for o in after.objects} == {"bottle_1": "central_slot_left", "bottle_2": "central_slot_right"}
    assert after.object("bottle_1").position != scene.layout.object("bottle_1").position


def test_suction_commands_of_a_trajectory_are_per_sample_and_independent():
    import numpy as np

    from drma_hw.trajectory import JointTrajectory

    s = np.array([[False, False], [True, False], [True, True], [False, True]])
    traj = JointTrajectory(PERIOD, np.zeros((4, 15)), suction=s)
    assert [traj.suction_at(i) for i in range(4)] == [{"left": a, "right": b} for a, b in s.tolist()]
    got = traj.suction_at(1)
    got["left"] = False  # a caller changing its copy changes no later sample
    assert traj.suction_at(1) == {"left": True, "right": False}
    assert JointTrajectory(PERIOD, np.zeros((2, 15))).suction_at(0) is None
