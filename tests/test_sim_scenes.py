"""Scenes: layouts from seeds, IK-checked reachability, MJCF that compiles and matches the layout."""

from __future__ import annotations

import numpy as np
import pytest

from drma_hw.description import load_description
from drma_hw.kinematics import build_model, solve_ik
from drma_sim.errors import SceneError
from drma_sim.scenes import SCENE_NAMES, build_scene


@pytest.fixture(scope="module")
def desc():
    return load_description()


@pytest.mark.parametrize("name", SCENE_NAMES)
def test_same_seed_same_scene_other_seed_other_placement(desc, name):
    a, b, c = build_scene(name, desc, 3), build_scene(name, desc, 3), build_scene(name, desc, 4)
    assert a.mjcf_xml == b.mjcf_xml and a.layout == b.layout
    pa = np.array([o.position for o in a.layout.objects])
    pc = np.array([o.position for o in c.layout.objects])
    assert not np.allclose(pa, pc)


@pytest.mark.parametrize("name", SCENE_NAMES)
@pytest.mark.parametrize("seed", [0, 1, 2, 7])
def test_layout_is_consistent_and_objects_start_in_their_locations(desc, name, seed):
    scene = build_scene(name, desc, seed)
    lay = scene.layout
    assert lay.name == name and lay.seed == seed
    for o in lay.objects:
        loc = lay.location(o.location)
        assert loc.contains(o.position[0], o.position[1]), f"{o.name} not inside {loc.name}"
        assert o.position[2] == pytest.approx(loc.center[2] + o.height / 2)
    assert set(lay.goal) <= set(lay.object_names)
    assert set(lay.goal.values()) <= set(lay.location_names)
    # objects do not start interpenetrating
    ps = [np.array(o.position[:2]) for o in lay.objects]
    for i in range(len(ps)):
        for k in range(i + 1, len(ps)):
            assert np.linalg.norm(ps[i] - ps[k]) > 0.05
    model = scene.compile()
    import mujoco

    for o in lay.objects:
        assert mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_BODY, o.name) >= 0


@pytest.mark.parametrize("seed", [0, 1, 2, 3, 4])
def test_reachability_follows_the_paper_tasks(desc, seed):
    b1 = build_scene("bottles-1", desc, seed).layout
    r = b1.extra["object_reachable_by"]
    assert r == {"bottle_1": ("left",), "bottle_2": ("right",)}
    assert b1.location("left_tray").reachable_by == ("left",)
    assert b1.location("right_tray").reachable_by == ("right",)
    b2 = build_scene("bottles-2", desc, seed).layout
    assert b2.location("central_area").reachable_by == ("left", "right")
    rope = build_scene("rope", desc, seed).layout
    assert rope.extra["object_reachable_by"] == {"rope_end_left": ("left",), "rope_end_right": ("right",)}
    assert rope.location("groove").reachable_by == ("left", "right")
    assert rope.coupled == (("rope_end_left", "rope_end_right"),)
    blocks = build_scene("blocks", desc, seed).layout
    # Paper §3.3: block 2 (right side) and block 3 (left side) must be handed over.
    assert blocks.extra["object_reachable_by"] == {"block_1": ("left",), "block_2": ("right",), "block_3": ("left",)}
    regions = [blocks.location(n) for n in blocks.extra["regions_left_to_right"]]
    assert [loc.center[1] for loc in regions] == sorted((loc.center[1] for loc in regions), reverse=True)  # left to right
    assert [loc.reachable_by for loc in regions] == [("left",)] * 3 + [("left", "right")] + [("right",)] * 3
    assert blocks.goal == {"block_1": "platform_1", "block_2": "platform_1", "block_3": "platform_2"}


def test_reachable_by_agrees_with_ik(desc):
    """A location marked reachable has a suction-down IK solution whose FK lands on it."""
    robot = build_model(desc)
    data = robot.create_data()
    lay = build_scene("blocks", desc, 0).layout
    for loc in lay.locations:
        for side in ("left", "right"):
            T = np.eye(4)
            T[:3, :3] = np.diag([1.0, -1.0, -1.0])
            T[:3, 3] = np.array(loc.center) + [0, 0, 0.06]
            ok = solve_ik(
                robot,
                data,
                side,
                T,
                desc.home,
                orientation="axis",
                lock_torso=True,
                seeds=4,
                rng=np.random.default_rng(0),
                position_tolerance=1e-3,
                rotation_tolerance=1e-2,
            ).success
            assert ok == (side in loc.reachable_by), (loc.name, side)


def test_bad_scene_name_and_seed_are_refused(desc):
    with pytest.raises(SceneError, match="unknown scene 'kitchen'.*bottles-1"):
        build_scene("kitchen", desc, 0)
    with pytest.raises(SceneError, match="non-negative"):
        build_scene("rope", desc, -1)
