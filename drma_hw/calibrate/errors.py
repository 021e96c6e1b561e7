"""Exceptions of the calibration routines.

::

    DrmaError
     └── CalibrationError          calibration input or result is unusable (message says why)
          ├── MeasurementFileError  a measurement CSV is malformed (names file, line, column)
          ├── DegenerateDataError   the data cannot identify what was asked (names the parameters)
          └── UnsafeCalibrationError the result would put limits/home where the robot cannot go
"""

from __future__ import annotations

from ..errors import DrmaError


class CalibrationError(DrmaError, ValueError):
    """Calibration input or result is unusable; the message says what to do."""


class MeasurementFileError(CalibrationError):
    """A measurement file is malformed; the message names the file, line and column."""


class DegenerateDataError(CalibrationError):
    """The measurements cannot identify the requested parameters (e.g. all at one pose)."""


class UnsafeCalibrationError(CalibrationError):
    """The fitted calibration would put the limits or the home pose outside the joint's travel."""
