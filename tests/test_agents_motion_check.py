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
