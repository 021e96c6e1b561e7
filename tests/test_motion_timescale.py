"""Time scaling of planned paths: same path, the tightest joint at the chosen fraction of its
limits, never above; the paper's timing still available; the calibration's [motion] checked."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings, strategies as st

from drma_hw.description import DescriptionError, parse_description
from drma_hw.errors import PlanningError
from drma_hw.kinematics import tool_poses
from drma_hw.motion import plan_cartesian
from drma_hw.motion.compare import grasp_goals
from drma_hw.motion.limits import limit_trajectory
from drma_hw.motion.timescale import TimeScaling, _peak_ratios, time_scale_path, time_scale_path_adapted, timed_trajectory

from test_motion_limits import assert_within_limits

PERIOD = 0.004


@pytest.fixture(scope="module")
def grasp(robot, desc):
    return plan_cartesian(robot, desc.home, grasp_goals(robot, desc.home))


def _distance_to_path(q_path: np.ndarray, q: np.ndarray) -> float:
    """Largest distance (rad, joint space) of a sample of ``q`` from the planned polyline."""
    a, b = q_path[:-1], q_path[1:]
    d = b - a
    t = np.clip(np.einsum("mij,ij->mi", q[:, None, :] - a[None], d) / np.maximum(np.einsum("ij,ij->i", d, d), 1e-300), 0.0, 1.0)
    return float(np.linalg.norm(a[None] + t[..., None] * d[None] - q[:, None, :], axis=2).min(axis=1).max())


def test_grasp_is_timed_to_the_chosen_fraction_on_the_same_path(robot, desc, grasp) -> None:
    scaled = time_scale_path(desc, grasp.q, grasp.dt, 0.6, PERIOD, jerk=0.3)
    ratios = _peak_ratios(desc, scaled.q, PERIOD)
    # The tightest joint reaches the fraction of one limit (here velocity, acceleration or
    # jerk), no joint any more of any limit.
    assert np.all(ratios <= np.array([0.6, 0.6, 0.3]) * (1 + 1e-9))
    assert np.max(ratios / [0.6, 0.6, 0.3]) > 0.99
    np.testing.assert_array_equal(scaled.q[0], grasp.q[0])
    np.testing.assert_array_equal(scaled.q[-1], grasp.q[-1])
    # On the planned path: within 0.1 mrad of the polyline through the planned samples.
    assert _distance_to_path(grasp.q, scaled.q) < 1e-4


def test_faster_fraction_means_a_shorter_motion_and_paper_timing_is_the_planners(desc, grasp) -> None:
    slow = timed_trajectory(desc, grasp.q, grasp.dt, TimeScaling("limits", 0.3), PERIOD)
    fast = timed_trajectory(desc, grasp.q, grasp.dt, TimeScaling("limits", 0.85), PERIOD)
    paper = timed_trajectory(desc, grasp.q, grasp.dt, TimeScaling("paper"), PERIOD)
    assert fast.duration < slow.duration < paper.duration
    assert paper.duration == pytest.approx(grasp.duration, rel=0.02)  # the paper's clock, ≈ 21.9 s
    assert fast.duration < 2.5  # ≈ 1.5 s: robot time, not the attractor's creep
    for traj in (slow, fast, paper):
        assert_within_limits(desc, traj)
        np.testing.assert_allclose(traj.q[-1], grasp.q_final)
    assert fast.meta["timing"] == "limits" and paper.meta["timing"] == "paper"


def test_plan_trajectory_follows_the_calibration_files_motion_table(robot, desc, grasp) -> None:
    paper_desc = dataclasses.replace(desc, motion=dataclasses.replace(desc.motion, timing="paper"))
    plan_paper = dataclasses.replace(grasp, description=paper_desc)
    assert grasp.trajectory(PERIOD).duration < 0.2 * plan_paper.trajectory(PERIOD).duration
    # The timed stream still ends where the planner's path ends: on the goals.
    final = tool_poses(robot, robot.create_data(), grasp.trajectory(PERIOD).q[-1])
    for side, G in grasp.goals.items():
        assert np.linalg.norm(final[side][:3, 3] - G[:3, 3]) <= 1e-3


def _short_move(robot, desc):
    """A 10 cm downward move of both cups from home, as the bottles tasks make them (a path whose
    time is mostly jerk ramps)."""
    from drma_hw.kinematics import tool_poses

    goals = {side: T.copy() for side, T in tool_poses(robot, robot.create_data(), desc.home).items()}
    for T in goals.values():
        T[2, 3] -= 0.10
    return plan_cartesian(robot, desc.home, goals, orientation="axis")


def test_a_short_move_gets_more_jerk_than_the_long_grasp_and_each_stays_within_the_slack(robot, desc, grasp) -> None:
    speed, floor, slack = 0.85, 0.85 * 0.3, 0.05
    short = _short_move(robot, desc)
    used = {}
    for name, plan in (("grasp", grasp), ("short", short)):
        fastest = time_scale_path(desc, plan.q, plan.dt, speed, PERIOD, jerk=speed)
        least = time_scale_path(desc, plan.q, plan.dt, speed, PERIOD, jerk=floor)
        adapted = time_scale_path_adapted(desc, plan.q, plan.dt, speed, PERIOD, jerk=floor, slack=slack)
        assert floor <= adapted.jerk <= speed
        assert fastest.duration <= adapted.duration <= (1 + slack) * fastest.duration + 1e-9
        assert adapted.duration <= least.duration
        # The fractions hold at the jerk it chose; slack 0 is the fixed least jerk.
        assert np.all(_peak_ratios(desc, adapted.q, PERIOD) <= np.array([speed, speed, adapted.jerk]) * (1 + 1e-9))
        fixed = time_scale_path_adapted(desc, plan.q, plan.dt, speed, PERIOD, jerk=floor, slack=0.0)
        np.testing.assert_array_equal(fixed.q, least.q)
        used[name] = adapted.jerk
    # The short move's time is mostly the jerk ramps, the grasp's is not: the short one needs more.
    assert used["short"] > used["grasp"]


def test_the_limit_stage_keeps_a_time_scaled_path_at_the_full_jerk_fraction(robot, desc) -> None:
    # The stream follows the timed reference tick by tick (no chase off the path): the ruckig
    # targets are consistent with one constant-jerk piece per tick.
    short = _short_move(robot, desc)
    scaled = time_scale_path(desc, short.q, short.dt, 0.99 * 0.85, PERIOD, jerk=0.99 * 0.85)
    traj = limit_trajectory(desc, scaled.q, PERIOD, PERIOD)
    assert abs(len(traj.q) - len(scaled.q)) <= 1
    n = min(len(traj.q), len(scaled.q))
    assert float(np.abs(traj.q[:n] - scaled.q[:n]).max()) < 1e-5
    assert_within_limits(desc, traj)


@settings(max_examples=25, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(seed=st.integers(0, 10_000), speed=st.floats(0.05, 0.85), jerk_ratio=st.floats(0.05, 1.0), slack=st.sampled_from([0.0, 0.05, 0.3]))
def test_random_paths_stay_inside_the_fraction_and_the_limits(desc, seed, speed, jerk_ratio, slack) -> None:
    rng = np.random.default_rng(seed)
    # A smooth random path: a few waypoints in the joint ranges, cubic between them.
    centre = (desc.lower + desc.upper) / 2
    half = (desc.upper - desc.lower) / 2
    pts = centre + rng.uniform(-0.5, 0.5, (4, desc.n_joints)) * half
    u = np.linspace(0.0, 3.0, 301)
    from scipy.interpolate import CubicSpline

    q = np.clip(CubicSpline(np.arange(4), pts, axis=0)(u), desc.lower, desc.upper)
    timing = TimeScaling("limits", speed, jerk_ratio, slack)
    scaled = time_scale_path_adapted(desc, q, 0.01, speed, PERIOD, jerk=timing.jerk, slack=slack)
    assert timing.jerk <= scaled.jerk <= speed
    assert np.all(_peak_ratios(desc, scaled.q, PERIOD) <= np.array([speed, speed, scaled.jerk]) * (1 + 1e-9))
    assert np.all(scaled.q >= desc.lower) and np.all(scaled.q <= desc.upper)
    assert_within_limits(desc, timed_trajectory(desc, q, 0.01, timing, PERIOD))


def test_time_optimal_bound_of_a_one_joint_move_is_the_trapezoid(desc) -> None:
    pytest.importorskip("toppra")  # optional (extras "test" and "bench")
    from drma_hw.motion.timescale import time_optimal_duration

    j = desc.index("left_5")
    q = np.repeat(desc.home[None, :], 101, axis=0)
    q[:, j] += np.linspace(0.0, 1.0, 101)
    v, a = desc.velocity_limit[j], desc.acceleration_limit[j]
    trapezoid = 1.0 / v + v / a  # accelerate, cruise, brake at the limits (1 rad ≥ v²/a)
    assert time_optimal_duration(desc, q) == pytest.approx(trapezoid, rel=0.02)
    # The jerk-limited timing of the same path is slower, but not by much.
    traj = timed_trajectory(desc, q, 0.01, TimeScaling("limits", 0.85, 1.0), PERIOD)
    assert trapezoid < traj.duration < 1.5 * trapezoid


def test_a_path_that_does_not_move_is_one_sample(desc) -> None:
    q = np.repeat(desc.home[None, :], 5, axis=0)
    assert len(time_scale_path(desc, q, 0.01, 0.5, PERIOD).q) == 1


@pytest.mark.parametrize(
    ("timing", "match"),
    [
        (TimeScaling("fast"), "timing must be"),
        (TimeScaling("limits", 0.0), "speed"),  # type: ignore[arg-type]  # "fast": not a mode, on purpose
        (TimeScaling("limits", 0.9), "speed"),
        (TimeScaling("limits", 0.5, 1.5), "jerk_ratio"),
        (TimeScaling("limits", 0.5, 0.3, -0.1), "jerk_slack"),
    ],
)
def test_bad_timing_is_refused(desc, grasp, timing, match) -> None:
    with pytest.raises(PlanningError, match=match):
        timed_trajectory(desc, grasp.q, grasp.dt, timing, PERIOD)


def _raw_with_motion(desc, **motion):
    import tomllib

    raw = tomllib.loads(desc.path.read_text(encoding="utf-8"))
    raw["motion"].update(motion)
    return raw


@pytest.mark.parametrize(
    ("motion", "match"),
    [
        ({"timing": "quick"}, "motion.timing"),
        ({"speed": 0.95}, "motion.speed"),
        ({"speed": -1.0}, "motion.speed"),
        ({"jerk_ratio": 2.0}, "motion.jerk_ratio"),
        ({"jerk_slack": -0.1}, "motion.jerk_slack"),
        ({"jerk_slack": 1.5}, "motion.jerk_slack"),
    ],
)
def test_calibration_motion_table_is_validated(desc, motion, match) -> None:
    with pytest.raises(DescriptionError, match=match):
        parse_description(_raw_with_motion(desc, **motion), desc.path)


def test_calibration_motion_table_is_read(desc) -> None:
    assert desc.motion.timing == "limits" and 0 < desc.motion.speed <= 0.85
    other = parse_description(_raw_with_motion(desc, timing="paper", speed=0.5), desc.path)
    assert TimeScaling.of(other) == TimeScaling("paper", 0.5, desc.motion.jerk_ratio, desc.motion.jerk_slack)
