"""The validator poses the objects where they are during each phase (the checked stream
itself is tested in test_step_trajectory.py)."""

from __future__ import annotations

import numpy as np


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
