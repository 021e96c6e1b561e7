"""A joint trajectory sampled at the control period: what the control loop streams.

The motion planner produces these (after the ruckig limit stage), the control loop plays
them one sample per tick. Suction commands ride along per sample so that "switch the vacuum
on when the cup touches" happens on the exact tick the motion says.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from .description import SIDES


# The suction command of every valve-state code (bit k: cup SIDES[k] sucks).
_SUCTION_DICTS = tuple({side: bool(code >> k & 1) for k, side in enumerate(SIDES)} for code in range(1 << len(SIDES)))


@dataclass(frozen=True)
class JointTrajectory:
    """Joint positions (N×nq, rad) every ``dt`` seconds, with optional velocities and
    per-sample suction commands (N×2 bool, columns in :data:`SIDES` order)."""

    dt: float
    q: np.ndarray
    dq: np.ndarray | None = None
    suction: np.ndarray | None = None
    label: str = ""
    meta: dict = field(default_factory=dict, compare=False)

    def __post_init__(self) -> None:
        q = np.asarray(self.q, dtype=float)
        if q.ndim != 2 or q.shape[0] < 1:
            raise ValueError(f"trajectory positions must be an N×nq array with N ≥ 1, got shape {q.shape}")
        if not np.all(np.isfinite(q)):
            raise ValueError("trajectory positions contain NaN or inf")
        if not (self.dt > 0 and np.isfinite(self.dt)):
            raise ValueError(f"trajectory dt must be a positive number, got {self.dt}")
        object.__setattr__(self, "q", q)
        if self.dq is not None:
            dq = np.asarray(self.dq, dtype=float)
            if dq.shape != q.shape:
                raise ValueError(f"velocities have shape {dq.shape}, positions {q.shape}")
            object.__setattr__(self, "dq", dq)
        if self.suction is not None:
            s = np.asarray(self.suction, dtype=bool)
            if s.shape != (q.shape[0], len(SIDES)):
                raise ValueError(f"suction commands must be N×{len(SIDES)}, got {s.shape}")
            object.__setattr__(self, "suction", s)
            # Each row's valve states as one small integer, so that the loop's per-tick
            # suction_at is a lookup instead of a dict built from numpy scalars.
            object.__setattr__(self, "_suction_code", (s @ (1 << np.arange(len(SIDES)))).tolist())

    def __len__(self) -> int:
        return self.q.shape[0]

    @property
    def duration(self) -> float:
        return (len(self) - 1) * self.dt

    @property
    def times(self) -> np.ndarray:
        return np.arange(len(self)) * self.dt

    def suction_at(self, i: int) -> dict[str, bool] | None:
        """Suction command of sample ``i`` (None: leave the cups as they are)."""
        if self.suction is None:
            return None
        return dict(_SUCTION_DICTS[self._suction_code[i]])

    @staticmethod
    def hold(q: np.ndarray, dt: float, duration: float, suction: dict[str, bool] | None = None, label: str = "hold") -> "JointTrajectory":
        """Stand still at ``q`` for ``duration`` seconds (at least one sample)."""
        n = max(1, int(round(duration / dt)) + 1)
        qs = np.repeat(np.asarray(q, dtype=float)[None, :], n, axis=0)
        s = None if suction is None else np.repeat(np.array([[suction[side] for side in SIDES]]), n, axis=0)
        return JointTrajectory(dt, qs, np.zeros_like(qs), s, label)

    @staticmethod
    def concatenate(parts: list["JointTrajectory"], label: str = "") -> "JointTrajectory":
        """Join trajectories with the same dt end to end (their end/start samples should meet)."""
        if not parts:
            raise ValueError("nothing to concatenate")
        dt = parts[0].dt
        if any(abs(p.dt - dt) > 1e-12 for p in parts):
            raise ValueError("all parts must share one dt")
        q = np.concatenate([p.q for p in parts])
        dq = None if any(p.dq is None for p in parts) else np.concatenate([p.dq for p in parts])  # type: ignore[misc]  # no dq is None here
        if all(p.suction is None for p in parts):
            s = None
        else:
            # A part without suction commands keeps the last commanded state.
            chunks, last = [], np.zeros(len(SIDES), dtype=bool)
            for p in parts:
                if p.suction is None:
                    chunks.append(np.repeat(last[None, :], len(p), axis=0))
                else:
                    chunks.append(p.suction)
                    last = p.suction[-1]
            s = np.concatenate(chunks)
        return JointTrajectory(dt, q, dq, s, label or "+".join(p.label for p in parts if p.label))
