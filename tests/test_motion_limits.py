"""The ruckig limit stage: whatever goes in, what comes out respects every joint limit."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings, strategies as st

from drma_hw.errors import PlanningError
from drma_hw.motion import DEFAULT_PERIOD, limit_trajectory, plan_joint_move

REL = 1e-6  # float noise allowed on a limit


def assert_within_limits(desc, traj) -> None:
    q, dt = traj.q, traj.dt
    assert np.all(np.isfinite(q)) and np.all(np.isfinite(traj.dq))
    assert np.all(q >= desc.lower - 1e-9) and np.all(q <= desc.upper + 1e-9)
    vmax, amax, jmax = desc.velocity_limit, desc.acceleration_limit, desc.jerk_limit
    assert np.all(np.abs(traj.dq) <= vmax * (1 + REL))
    v = np.diff(q, axis=0) / dt
    assert np.all(np.abs(v) <= vmax * (1 + REL) + 1e-9)
    if len(q) >= 3:
        a = np.diff(v, axis=0) / dt
        assert np.all(np.abs(a) <= amax * (1 + REL) + 1e-6)
    if len(q) >= 4:
        j = np.diff(q, n=3, axis=0) / dt**3
        assert np.all(np.abs(j) <= jmax * (1 + REL) + 1e-3)


@st.composite
def joint_paths(draw, desc):
    """A few waypoints anywhere inside the limits, sampled at a random rate: anything from a
    gentle path to one jumping across the whole joint range in one sample."""
    n_points = draw(st.integers(1, 5))
    unit = draw(st.lists(st.lists(st.floats(0.0, 1.0), min_size=desc.n_joints, max_size=desc.n_joints), min_size=n_points, max_size=n_points))
    spread = draw(st.sampled_from([0.02, 0.2, 1.0]))  # fraction of the range the path may use
    centre = (desc.lower + desc.upper) / 2 + draw(st.floats(-0.4, 0.4)) * (desc.upper - desc.lower)
    q = centre + (np.array(unit) - 0.5) * spread * (desc.upper - desc.lower)
    q = np.clip(q, desc.lower, desc.upper)
    dt_in = draw(st.sampled_from([0.004, 0.01, 0.05, 0.3]))
    return q, dt_in


@settings(max_examples=40, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture, HealthCheck.too_slow])
@given(data=st.data())
def test_limit_stage_never_exceeds_a_limit(desc, data) -> None:
    q, dt_in = data.draw(joint_paths(desc))
    traj = limit_trajectory(desc, q, dt_in, DEFAULT_PERIOD)
    assert traj.dt == DEFAULT_PERIOD
    assert_within_limits(desc, traj)
    # Starts and ends at rest, exactly on the path's ends.
    np.testing.assert_allclose(traj.q[0], q[0], atol=1e-12)
    np.testing.assert_allclose(traj.q[-1], q[-1], atol=1e-12)
    assert np.all(traj.dq[0] == 0) and np.all(traj.dq[-1] == 0)


@settings(max_examples=15, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(data=st.data())
def test_joint_move_is_within_limits_and_exact(desc, data) -> None:
    u = np.array(data.draw(st.lists(st.floats(0.0, 1.0), min_size=2 * desc.n_joints, max_size=2 * desc.n_joints)))
    a = desc.lower + u[: desc.n_joints] * (desc.upper - desc.lower)
    b = desc.lower + u[desc.n_joints :] * (desc.upper - desc.lower)
    traj = plan_joint_move(desc, a, b)
    assert_within_limits(desc, traj)
    np.testing.assert_array_equal(traj.q[0], a)
    np.testing.assert_array_equal(traj.q[-1], b)
    # Phase-synchronised: every sample lies on the straight segment a → b.
    d = b - a
    if np.linalg.norm(d) > 1e-9:
        s = (traj.q - a) @ d / (d @ d)
        np.testing.assert_allclose(traj.q, a + s[:, None] * d, atol=1e-7)


def test_feasible_smooth_path_is_followed_closely(desc) -> None:
    t = np.arange(0, 4.0, 0.01)
    shape = 0.5 * (1 - np.cos(np.pi * t / t[-1]))  # rest to rest, gentle
    q = desc.home + shape[:, None] * 0.3 * np.sign(desc.upper - desc.home - 0.3)[None, :] * 0 + shape[:, None] * 0.2
    q = np.clip(q, desc.lower, desc.upper)
    traj = limit_trajectory(desc, q, 0.01)
    assert traj.meta["time_scale"] == 1.0
    assert traj.duration == pytest.approx(t[-1], abs=0.3)  # not slowed down, only the smoothing delay
    ref = np.array([np.interp(traj.times, t, q[:, j]) for j in range(desc.n_joints)]).T
    assert np.abs(traj.q - ref).max() < 0.01  # rad


def test_home_move_from_anywhere(desc) -> None:
    start = np.clip(desc.home + 0.4, desc.lower, desc.upper)
    traj = plan_joint_move(desc, start, desc.home)
    np.testing.assert_array_equal(traj.q[-1], desc.home)
    assert traj.dt == DEFAULT_PERIOD


def test_bad_paths_are_refused_with_the_joint_named(desc) -> None:
    q = np.repeat(desc.home[None, :], 3, axis=0)
    q[1, 4] = desc.upper[4] + 0.1
    with pytest.raises(PlanningError, match=desc.joint_names[4]):
        limit_trajectory(desc, q, 0.01)
    q[1, 4] = np.nan
    with pytest.raises(PlanningError, match="non-finite"):
        limit_trajectory(desc, q, 0.01)
    with pytest.raises(PlanningError, match="N×15"):
        limit_trajectory(desc, np.zeros((3, 4)), 0.01)
    with pytest.raises(PlanningError, match="period"):
        limit_trajectory(desc, desc.home, 0.01, period=0.0)
    with pytest.raises(PlanningError, match="goal configuration"):
        plan_joint_move(desc, desc.home, desc.upper + 1.0)


def test_joint_move_on_a_ruckig_profile_boundary(desc) -> None:
    """A 0.1 rad move of left_3 from home + 0.15 made ruckig's step 1 raise; it must plan."""
    q0 = np.clip(desc.home + 0.15, desc.lower + 1e-3, desc.upper - 1e-3)
    q1 = q0.copy()
    q1[3] += 0.1
    traj = plan_joint_move(desc, q0, q1, 0.005)
    np.testing.assert_array_equal(traj.q[-1], q1)
    assert np.all(np.abs(np.diff(traj.q, axis=0)) / 0.005 <= desc.velocity_limit * (1 + 1e-9))


def test_a_come_to_rest_ruckig_refuses_at_the_exact_limits_is_retried_just_below_them() -> None:
    # right_4 coming to rest after the time-scaled grasp of generated rope scene 3: ruckig's
    # step 1 raises on this input at exactly 1.5 rad/s, 5 rad/s², 50 rad/s³.
    from ruckig import InputParameter, Result, Ruckig, RuckigError, Trajectory

    from drma_hw.motion.limits import _calculate

    inp = InputParameter(1)
    inp.current_position, inp.current_velocity, inp.current_acceleration = [2.3302247802263616], [0.03240905802489901], [-1.8002359249205304]
    inp.target_position, inp.target_velocity, inp.target_acceleration = [2.330613753438572], [0.0], [0.0]
    inp.max_velocity, inp.max_acceleration, inp.max_jerk = [1.5], [5.0], [50.0]
    with pytest.raises(RuckigError):
        Ruckig(1).calculate(inp, Trajectory(1))
    traj = Trajectory(1)
    assert _calculate(Ruckig(1), inp, traj) in (Result.Working, Result.Finished)
    assert inp.max_velocity == [1.5] and inp.max_acceleration == [5.0] and inp.max_jerk == [50.0]  # limits given back
    assert traj.at_time(traj.duration)[0][0] == pytest.approx(2.330613753438572, abs=1e-9)
