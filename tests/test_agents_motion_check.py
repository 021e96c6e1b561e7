"""The validator's motion check follows the path the executor takes: an arm going home moves
along the straight joint-space line (plan_joint_move), so that line is what gets checked."""

from __future__ import annotations

import numpy as np

from drma_agents.validation import attractor_motion_check
from drma_hw.collision import CollisionReport

FREE = CollisionReport((), 1.0, ("", ""), ())


def test_reset_is_checked_along_the_joint_line(desc, robot):
    check = attractor_motion_check(robot)
    li = desc.arm_indices("left")
    q_from = desc.home.copy()
    q_from[li] += 0.3
    seen: list[np.ndarray] = []

    def collides(q: np.ndarray) -> CollisionReport:
        seen.append(q.copy())
        return FREE

    assert check(q_from, desc.home.copy(), collides) is None
    assert len(seen) >= 3
    d = desc.home[li] - q_from[li]
    for q in seen:
        s = float(np.dot(q[li] - q_from[li], d) / np.dot(d, d))
        np.testing.assert_allclose(q[li], q_from[li] + s * d, atol=1e-12)  # on the line
        np.testing.assert_array_equal(q[desc.arm_indices("right")], desc.home[desc.arm_indices("right")])
    np.testing.assert_allclose(seen[-1], desc.home)


def test_a_collision_on_the_way_home_is_reported(desc, robot):
    check = attractor_motion_check(robot)
    q_from = desc.home.copy()
    q_from[desc.arm_indices("right")] += 0.2
    hit = CollisionReport((("left_link_4", "right_link_4"),), -0.01, ("left_link_4", "right_link_4"), ("arm-arm",))
    reason = check(q_from, desc.home.copy(), lambda q: hit)
    assert reason is not None and "left_link_4" in reason


def test_after_a_release_the_object_is_checked_where_it_was_set_down(desc):
    from drma_agents.search import fewest_steps
    from drma_agents.skills import Skill, apply_step
    from drma_agents.validation import SceneKinematics
    from drma_agents.world import initial_state
    from drma_sim.scenes import build_scene

    layout = build_scene("bottles-1", desc, 0).layout
    plan = fewest_steps(layout).plan
    place_at = next(i for i, p in enumerate(plan) if p.left.skill is Skill.PLACE)
    kin = SceneKinematics(desc, layout)
    state, q = initial_state(layout), desc.home.copy()
    for step in plan[:place_at]:
        frames, fail = kin.keyframes(layout, state, step, q)
        assert fail is None, fail
        state, q = apply_step(layout, state, step), frames.q_final
    held = state.arm("left").holding
    posed: list[tuple[float, ...]] = []
    original = kin.checker.set_object_pose

    def spy(name, pose):
        if name == held:
            posed.append(tuple(np.round(pose[:3, 3], 6)))
        original(name, pose)

    kin.checker.set_object_pose = spy
    frames, fail = kin.keyframes(layout, state, plan[place_at], q)
    assert fail is None, fail
    placing = next(w for w in frames.waypoints["left"] if w.contact == held)
    set_down = np.array(placing.xyz) - [0.0, 0.0, layout.object(held).height / 2]
    # The last pose the checker gave the object (the lift phase) is where it was set down,
    # not where the step started (under the cup at the carry height).
    np.testing.assert_allclose(posed[-1], set_down, atol=1e-6)
