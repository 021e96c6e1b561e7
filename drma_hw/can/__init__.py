"""CANopen (CiA 301 / CiA 402 / CiA 401) stack of the robot: the master that drives the
servos and the suction I/O node, the drive emulator that answers on a virtual bus, the
bus budget and bus traces.

Modules: ``objects`` (object dictionary indices), ``cia402`` (the drive state machine as
tables), ``emcy`` (emergency codes → named faults), ``budget`` (bus load), ``plant``
(what emulated drives move), ``nodes`` (the emulated devices), ``emulator`` (them on a python-can bus),
``driver`` (the master), ``backend`` (``CanBackend``, the control loop's view),
``trace`` (candump/ASC/BLF logs), ``faults`` (fault injection).
"""

from .plant import MotorPlant, Plant

__all__ = ["MotorPlant", "Plant"]
