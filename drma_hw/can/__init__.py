"""CANopen (CiA 301 / CiA 402 / CiA 401) stack of the robot: the master that drives the
servos and the suction I/O node, the drive emulator that answers on a virtual bus, the
bus budget and bus traces.

Modules: ``objects`` (COB-IDs, object dictionary indices, the master's node id),
``dictionary`` (the master's canopen object dictionaries of a drive and the I/O node),
``cia402`` (the drive state machine as tables), ``emcy`` (emergency codes → named faults),
``frames`` (byte layouts of the cyclic frames), ``budget`` (bus load), ``config`` (``DriverConfig``), ``bringup`` (the master's bring-up
through canopen's objects), ``cyclic`` (the master's hand-written RPDO/SYNC/TPDO path),
``backend`` (``CanBackend``, the control loop's view), ``plant`` (what emulated drives
move), ``emulated_node`` / ``emulated_drive`` / ``emulated_io`` (the emulated devices),
``emulator`` (them on a python-can bus), ``trace`` (candump/ASC/BLF logs), ``faults``
(fault injection).
"""

from .plant import MotorPlant, Plant

__all__ = ["MotorPlant", "Plant"]
