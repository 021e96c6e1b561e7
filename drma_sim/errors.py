"""Exceptions of the MuJoCo twin, derived from the controller's tree (:mod:`drma_hw.errors`)."""

from __future__ import annotations

from drma_hw.errors import BackendError, DrmaError


class SceneError(DrmaError, ValueError):
    """A scene cannot be built: unknown name, bad seed, or a layout the robot cannot reach."""


class TwinError(BackendError):
    """The twin cannot do what was asked (wrong lifecycle state, bad setpoint shape, ...)."""
