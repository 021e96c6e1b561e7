"""DRMA hardware layer: robot description, kinematics, motion planning, control loop,
backends, CANopen driver, drive emulator, safety supervisor and the ``drma-hw`` CLI."""

from .description import RobotDescription, load_description
from .errors import DrmaError

__all__ = ["RobotDescription", "load_description", "DrmaError"]
