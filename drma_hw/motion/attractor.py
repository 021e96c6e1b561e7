"""The 1-D attractor models of paper §2.5 (Figure 5), as pure functions over whole time series.

    plain    ÿ = α(β(g − y) − ẏ)                          DMP transformation system
    tanh     ÿ = α(β(g − y) − ẏ) − μ·tanh(c·ẏ)             the paper's improved attractor
    arctan   ÿ = α(β(g − y) − ẏ) − μ·(2/π)·arctan(c·ẏ)     the normalised arctan alternative

"Normalised" arctan: scaled by 2/π so that, like tanh, it saturates at ±1 (±μ for the term).
Integrated with semi-implicit Euler, the same scheme the Cartesian planner uses.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Literal

import numpy as np

from ..errors import PlanningError

Model1D = Literal["plain", "tanh", "arctan"]
MODELS_1D: tuple[Model1D, ...] = ("plain", "tanh", "arctan")

# The paper's 1-D check (§2.5, Figure 5): from 0 to 5, stay under 2.5 m/s.
PAPER_1D = {"y0": 0.0, "g": 5.0, "alpha": 3.0, "beta": 0.75, "mu": 5.0, "c": 0.4}
PAPER_1D_SPEED_BOUND = 2.5  # m/s


@dataclass(frozen=True)
class Series1D:
    """A 1-D attractor run: time t (s), position y, velocity ẏ, acceleration ÿ (SI units)."""

    model: str
    t: np.ndarray
    y: np.ndarray
    dy: np.ndarray
    ddy: np.ndarray
    goal: float
    tolerance: float

    @property
    def peak_velocity(self) -> float:
        """Largest |ẏ| over the run."""
        return float(np.max(np.abs(self.dy)))

    @property
    def converged(self) -> bool:
        """Whether the run ends within the tolerance of the goal."""
        return abs(float(self.y[-1]) - self.goal) <= self.tolerance

    @property
    def time_to_converge(self) -> float:
        """First time after which |y − g| stays within the tolerance (inf if it never does)."""
        outside = np.flatnonzero(np.abs(self.y - self.goal) > self.tolerance)
        if outside.size == 0:
            return 0.0
        last = int(outside[-1])
        return math.inf if last == len(self.y) - 1 else float(self.t[last + 1])


def attractor_1d(
    model: Model1D,
    y0: float = PAPER_1D["y0"],
    g: float = PAPER_1D["g"],
    *,
    alpha: float = PAPER_1D["alpha"],
    beta: float = PAPER_1D["beta"],
    mu: float = PAPER_1D["mu"],
    c: float = PAPER_1D["c"],
    dt: float = 1e-3,
    duration: float = 20.0,
    tolerance: float = 1e-3,
) -> Series1D:
    """Integrate one 1-D attractor model from rest at ``y0`` towards ``g`` for ``duration`` s.

    Defaults are the paper's Figure 5 numbers. ``mu`` and ``c`` are ignored by ``"plain"``.
    """
    if model not in MODELS_1D:
        raise PlanningError(f"unknown attractor model {model!r}; models are {', '.join(MODELS_1D)}")
    for name, value in (("dt", dt), ("duration", duration), ("alpha", alpha), ("beta", beta), ("tolerance", tolerance)):
        if not (math.isfinite(value) and value > 0):
            raise PlanningError(f"{name} must be a positive number, got {value}")
    # Scalar math in the loop: numpy calls per sample would cost more than the model itself.
    if model == "tanh":  # f: the model's constraint function of the velocity

        def f(v: float) -> float:
            return mu * math.tanh(c * v)
    elif model == "arctan":

        def f(v: float) -> float:
            return mu * (2.0 / math.pi) * math.atan(c * v)
    else:

        def f(v: float) -> float:
            return 0.0

    n = int(round(duration / dt)) + 1
    y, dy, ddy = np.empty(n), np.empty(n), np.empty(n)
    yk, vk = float(y0), 0.0
    for i in range(n):
        a = alpha * (beta * (g - yk) - vk) - f(vk)
        y[i], dy[i], ddy[i] = yk, vk, a
        vk += a * dt
        yk += vk * dt
    return Series1D(model, np.arange(n) * dt, y, dy, ddy, float(g), tolerance)


def compare_1d(**kwargs: float) -> dict[str, Series1D]:
    """All three models on the same problem (keyword arguments as :func:`attractor_1d`)."""
    return {m: attractor_1d(m, **kwargs) for m in MODELS_1D}  # type: ignore[arg-type]  # a checker fears kwargs holding "model": they are the float options
