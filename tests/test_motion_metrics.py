"""Smoothness metrics: known values on textbook profiles."""

from __future__ import annotations

import math

import numpy as np
import pytest

from drma_hw.motion.metrics import sparc, time_to_converge, trajectory_metrics
from drma_hw.trajectory import JointTrajectory


def _min_jerk(T: float, fs: float) -> tuple[np.ndarray, np.ndarray]:
    t = np.arange(0, T + 1 / fs, 1 / fs)
    s = t / T
    return t, (10 * s**3 - 15 * s**4 + 6 * s**5)


def test_sparc_of_minimum_jerk_is_the_published_value() -> None:
    # Balasubramanian et al. 2015: a minimum-jerk speed profile scores about −1.41.
    t, pos = _min_jerk(1.0, 400.0)
    speed = np.gradient(pos, t)
    assert sparc(speed, 400.0) == pytest.approx(-1.41, abs=0.03)


def test_sparc_ranks_a_jerky_motion_below_a_smooth_one() -> None:
    t, pos = _min_jerk(1.0, 400.0)
    speed = np.gradient(pos, t)
    jerky = speed * (1 + 0.3 * np.sin(2 * math.pi * 6 * t))
    assert sparc(jerky, 400.0) < sparc(speed, 400.0) - 0.3
    assert sparc(np.zeros(50), 100.0) == 0.0


def test_trajectory_metrics_on_a_known_motion(desc) -> None:
    dt = 0.004
    t, pos = _min_jerk(2.0, 1 / dt)
    q = desc.home + np.outer(pos, np.full(desc.n_joints, 0.1))
    traj = JointTrajectory(dt, q, np.gradient(q, dt, axis=0))
    m = trajectory_metrics(traj, planning_time=0.5)
    assert m.duration == pytest.approx(2.0, abs=dt)
    assert m.peak_joint_speed == pytest.approx(0.1 * 1.875 / 2.0, rel=1e-3)  # 15/8 · Δ/T
    assert m.joint_path_length == pytest.approx(0.1 * math.sqrt(desc.n_joints), rel=1e-6)
    assert m.rms_jerk > 0 and m.sparc < 0 and m.planning_time == 0.5


def test_time_to_converge_is_the_last_entry_into_tolerance() -> None:
    t = np.arange(6) * 0.5
    err = np.array([[3.0], [0.5], [2.0], [0.5], [0.2], [0.1]])
    assert time_to_converge(t, err, np.array([1.0])) == 1.5
    assert time_to_converge(t, err, np.array([0.05])) == math.inf
