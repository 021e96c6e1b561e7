"""1-D attractor models: the paper's Figure 5 check (§2.5)."""

from __future__ import annotations

import pytest

from drma_hw.errors import PlanningError
from drma_hw.motion.attractor import PAPER_1D, PAPER_1D_SPEED_BOUND, attractor_1d, compare_1d


def test_paper_figure_5_peaks_and_convergence() -> None:
    runs = compare_1d()  # y0 = 0, g = 5, α = 3, β = 0.75, μ = 5, c = 0.4
    plain, tanh, arctan = runs["plain"].peak_velocity, runs["tanh"].peak_velocity, runs["arctan"].peak_velocity
    assert plain > PAPER_1D_SPEED_BOUND  # the plain attractor overshoots 2.5 m/s ...
    assert tanh < PAPER_1D_SPEED_BOUND  # ... the improved (tanh) one stays under it
    assert tanh < arctan < plain  # the normalised arctan limits less than tanh
    for s in runs.values():
        assert s.converged, s.model
        assert abs(s.y[-1] - PAPER_1D["g"]) < 1e-3
        assert s.y.max() <= PAPER_1D["g"] + 1e-9  # overdamped: no overshoot of the goal


def test_series_are_complete_time_series() -> None:
    s = attractor_1d("tanh", duration=2.0, dt=0.01)
    assert len(s.t) == len(s.y) == len(s.dy) == len(s.ddy) == 201
    assert s.t[0] == 0.0 and s.y[0] == 0.0 and s.dy[0] == 0.0
    # The acceleration series is the model's right-hand side at each sample.
    a = PAPER_1D["alpha"] * (PAPER_1D["beta"] * (5.0 - s.y[50]) - s.dy[50])
    import math

    assert s.ddy[50] == pytest.approx(a - PAPER_1D["mu"] * math.tanh(PAPER_1D["c"] * s.dy[50]))


def test_plain_matches_critically_damped_closed_form() -> None:
    # α = 3, β = 0.75: ω = 1.5 rad/s, ζ = 1; peak speed g·ω/e at t = 1/ω.
    import math

    s = attractor_1d("plain", dt=1e-4, duration=3.0)
    assert s.peak_velocity == pytest.approx(5.0 * 1.5 / math.e, rel=1e-3)


def test_bad_model_and_parameters_are_refused() -> None:
    with pytest.raises(PlanningError, match="unknown attractor model"):
        attractor_1d("linear")  # type: ignore[arg-type]  # a model that does not exist, on purpose
    with pytest.raises(PlanningError, match="dt"):
        attractor_1d("plain", dt=0.0)
