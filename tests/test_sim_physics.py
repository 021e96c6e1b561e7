"""Twin physics: scenes hold still for a minute, suction holds and drops, success is read
from physics (placed, resting, released; early release fails)."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from drma_hw.description import load_description
from drma_hw.kinematics import build_model, solve_ik
from drma_sim.scene_model import table_top
from drma_sim.scenes import SCENE_NAMES, build_scene
from drma_sim.success import check_success, placement
from drma_sim.twin import Twin

DOWN = np.diag([1.0, -1.0, -1.0])


@pytest.fixture(scope="module")
def desc():
    return load_description()


@pytest.fixture(scope="module")
def robot(desc):
    return build_model(desc)


@pytest.mark.parametrize("name", SCENE_NAMES)
def test_scene_holds_home_for_60_s(desc, name):
    scene = build_scene(name, desc, 1)
    tw = Twin(scene)
    assert tw.timestep == desc.twin.timestep
    start = {o: tw.body_position(o) for o in scene.graspable}
    lowest = {o: np.inf for o in scene.graspable}
    ke_max = 0.0
    for _ in range(60):  # one-second chunks: 60 s of simulated time
        tw.advance(desc.home, 1.0)
        assert tw.stable()
        ke_max = max(ke_max, tw.kinetic_energy())
        for o in scene.graspable:
            lowest[o] = min(lowest[o], tw.body_position(o)[2])
    assert tw.time == pytest.approx(60.0)
    assert np.max(np.abs(tw.q - desc.home)) < 1e-3  # the servos hold home
    assert ke_max < 1e-4  # J: nothing explodes or keeps moving
    top = table_top(desc)
    for o in scene.graspable:
        assert lowest[o] > top, f"{o} fell through the table"
        assert np.linalg.norm(tw.body_position(o) - start[o]) < 2e-3, f"{o} drifted"
    assert not any(tw.suction.vacuum_ok().values())


class Script:
    """Hard-coded suction-down moves on the bare twin (no loop), min-jerk in joint space."""

    def __init__(self, robot, tw: Twin, side: str) -> None:
        self.robot, self.data, self.tw, self.side = robot, robot.create_data(), tw, side
        self.q = tw.description.home.copy()

    def ik(self, p) -> np.ndarray:
        T = np.eye(4)
        T[:3, :3] = DOWN
        T[:3, 3] = p
        r = solve_ik(self.robot, self.data, self.side, T, self.q, orientation="axis", lock_torso=True)
        assert r.success
        return r.q

    def move(self, q1, duration: float, on_tick=None) -> None:
        q0, n = self.q, int(round(duration / 0.004))
        for k in range(1, n + 1):
            s = k / n
            s = 10 * s**3 - 15 * s**4 + 6 * s**5
            self.tw.advance(q0 + (q1 - q0) * s, 0.004)
            if on_tick is not None:
                on_tick()
        self.q = q1

    def to(self, p, duration: float = 1.0) -> None:
        self.move(self.ik(p), duration)

    def pick(self, obj) -> np.ndarray:
        top = np.array(obj.position) + [0, 0, obj.height / 2]
        self.to(top + [0, 0, 0.10], 1.5)
        self.tw.set_suction({self.side: True})
        self.to(top - [0, 0, 0.001])
        self.tw.advance(self.q, 0.2)
        self.to(top + [0, 0, 0.10])
        return top


def _bottles(desc, robot, seed=0):
    scene = build_scene("bottles-1", desc, seed)
    tw = Twin(scene)
    return scene, tw, Script(robot, tw, "left"), scene.layout.object("bottle_1"), scene.layout.location("left_tray")


def test_suction_needs_contact_to_seal(desc, robot):
    scene, tw, sc, bottle, _ = _bottles(desc, robot)
    tw.set_suction({"left": True})
    sc.to(np.array(bottle.position) + [0, 0, bottle.height / 2 + 0.03])  # 3 cm above the cap
    tw.advance(sc.q, 0.3)
    assert tw.suction.vacuum_ok() == {"left": False, "right": False}
    sc.to(np.array(bottle.position) + [0, 0, bottle.height / 2 - 0.001])
    tw.advance(sc.q, 0.1)
    assert tw.suction.vacuum_ok()["left"] and tw.suction.held()["left"] == "bottle_1"


def test_suction_holds_through_a_1_m_per_s_carry_and_drops_when_off(desc, robot):
    scene, tw, sc, bottle, _ = _bottles(desc, robot)
    top = sc.pick(bottle)
    p0 = top + [0, 0, 0.10]
    p1 = p0 + [0.0, -0.30, 0.0]
    path = [sc.q]
    for k in range(1, 61):  # IK along the straight carry line
        sc.q = path[-1]
        path.append(sc.ik(p0 + (p1 - p0) * k / 60))
    path = np.array(path)
    cup = tw.model.body("left_link_7").id

    def rel():
        R = tw.data.xmat[cup].reshape(3, 3)
        return R.T @ (tw.body_position("bottle_1") - tw.data.xpos[cup])

    r0, speeds, slip = rel(), [], []
    n = int(0.56 / 0.004)  # min-jerk over 0.3 m in 0.56 s: peak 1 m/s
    for k in range(1, n + 1):
        s = k / n
        x = (10 * s**3 - 15 * s**4 + 6 * s**5) * 60
        i = min(int(x), 59)
        tw.advance(path[i] + (path[i + 1] - path[i]) * (x - i), 0.004)
        speeds.append(np.linalg.norm(tw.body_velocity("bottle_1")))
        slip.append(np.linalg.norm(rel() - r0))
    tw.advance(path[-1], 0.3)
    assert max(speeds) >= 1.0
    assert max(slip) < 0.002  # m: the bottle stays on the cup
    assert tw.suction.vacuum_ok()["left"]
    z_held = tw.body_position("bottle_1")[2]
    tw.set_suction({"left": False})
    assert not tw.suction.vacuum_ok()["left"]
    tw.advance(path[-1], 1.0)
    z = tw.body_position("bottle_1")[2]
    assert table_top(desc) < z < z_held - 0.09  # dropped, and lying or standing on the table


def test_grasp_carry_place_turns_success_true_and_only_when_released(desc, robot):
    scene, tw, sc, bottle, tray = _bottles(desc, robot)
    sc.pick(bottle)
    assert not placement(tw, "bottle_1", "left_tray").ok
    place = np.array(tray.center) + [0, 0, bottle.height + 0.003]
    sc.to(place + [0, 0, 0.10])
    sc.to(place)
    tw.advance(sc.q, 0.3)
    held = placement(tw, "bottle_1", "left_tray")
    assert held.inside and not held.released and not held.ok
    tw.set_suction({"left": False})
    tw.advance(sc.q, 0.3)
    sc.to(place + [0, 0, 0.10])
    tw.advance(sc.q, 0.5)
    done = placement(tw, "bottle_1", "left_tray")
    assert done.ok, done.reason()
    report = check_success(tw, require_home=False)
    assert not report.success  # bottle_2 is still in its start area
    assert any("bottle_2" in r for r in report.reasons())
    assert check_success(tw, require_home=True).arms_home is False
    sc.move(desc.home, 1.5)
    tw.advance(desc.home, 0.5)
    assert check_success(tw).arms_home


def test_releasing_early_leaves_the_bottle_outside_its_tray(desc, robot):
    scene, tw, sc, bottle, tray = _bottles(desc, robot)
    top = sc.pick(bottle)
    midway = (top + np.array(tray.center)) / 2 + [0, 0, 0.12]
    midway[1] = top[1] - 0.09  # between the start area and the tray, outside both
    sc.to(midway)
    tw.set_suction({"left": False})  # released in transit
    tw.advance(sc.q, 1.5)
    verdict = placement(tw, "bottle_1", "left_tray")
    assert verdict.released and not verdict.ok
    assert "not inside left_tray" in verdict.reason()


@pytest.mark.parametrize("name, obj", [("bottles-1", "bottle_1"), ("blocks", "block_1"), ("rope", "rope_end_left")])
def test_sealing_keeps_the_part_where_it_is(desc, robot, name, obj):
    """The weld takes the relative pose of the moment of sealing: the part does not jump."""
    scene = build_scene(name, desc, 0)
    tw = Twin(scene)
    sc = Script(robot, tw, "left")
    o = scene.layout.object(obj)
    top = np.array(o.position) + [0, 0, o.height / 2]
    sc.to(top + [0, 0, 0.1], 1.5)
    sc.to(top - [0, 0, 0.001])
    tw.advance(sc.q, 0.2)
    p0, q0 = tw.body_position(obj), tw.data.body(obj).xquat.copy()
    tw.set_suction({"left": True})
    tw.advance(sc.q, 0.2)
    assert tw.suction.held()["left"] == obj
    assert np.linalg.norm(tw.body_position(obj) - p0) < 2e-4
    assert abs(np.dot(q0, tw.data.body(obj).xquat)) > 1 - 1e-5


_DESC = load_description()


@settings(max_examples=8, deadline=None, derandomize=True, suppress_health_check=[HealthCheck.too_slow])
@given(
    targets=st.lists(st.lists(st.floats(0.0, 1.0), min_size=15, max_size=15), min_size=1, max_size=4), suction=st.lists(st.booleans(), min_size=2, max_size=2)
)
def test_any_setpoints_inside_the_limits_keep_the_physics_finite(targets, suction):
    """Even violent, unfiltered setpoint jumps (the supervisor would never send them) and
    crashes into the table leave the simulation finite and stable."""
    tw = Twin(build_scene("bottles-1", _DESC, 0))
    tw.set_suction({"left": suction[0], "right": suction[1]})
    for u in targets:
        q = _DESC.lower + np.array(u) * (_DESC.upper - _DESC.lower)
        tw.advance(q, 0.25)
        assert tw.stable()
        assert np.all(np.isfinite(tw.q)) and np.all(np.isfinite(tw.dq))


def test_a_part_at_rest_sleeps_and_a_cup_still_seals_on_it(desc, robot):
    # The twin lets resting parts sleep (MuJoCo's sleep flag, the rope scene's main cost):
    # a sleeping bottle must wake for the cup and be carried like an awake one.
    scene, tw, sc, bottle, _ = _bottles(desc, robot)
    tw.advance(sc.q, 1.0)
    tree = tw.model.body_treeid[tw.model.body("bottle_1").id]
    assert tw.data.tree_asleep[tree] >= 0  # asleep
    tw.set_suction({"left": True})
    sc.to(np.array(bottle.position) + [0, 0, bottle.height / 2 + 0.03])
    tw.advance(sc.q, 0.3)
    sc.to(np.array(bottle.position) + [0, 0, bottle.height / 2 - 0.001])
    tw.advance(sc.q, 0.1)
    assert tw.suction.held()["left"] == "bottle_1"
    z0 = tw.body_position("bottle_1")[2]
    sc.to(np.array(bottle.position) + [0, 0, bottle.height / 2 + 0.10])
    tw.advance(sc.q, 0.5)
    assert tw.data.tree_asleep[tree] < 0  # awake while carried
    assert tw.body_position("bottle_1")[2] > z0 + 0.08
