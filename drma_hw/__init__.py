"""DRMA hardware layer: robot description, kinematics, motion planning, control loop,
backends, CANopen driver, drive emulator, safety supervisor and the ``drma-hw`` CLI."""

from .description import RobotDescription, load_description
from .errors import DrmaError

__all__ = ["RobotDescription", "load_description", "DrmaError", "emulate_drives"]


def emulate_drives(bus, robot=None, **kwargs):
    """Start the robot's emulated CiA 402 drives and suction I/O node on a python-can bus;
    returns the running emulator (``.stop()`` when done). See
    :func:`drma_hw.can.emulator.emulate_drives` (imported lazily: python-can only when used)."""
    from .can.emulator import emulate_drives as _emulate

    return _emulate(bus, robot, **kwargs)
