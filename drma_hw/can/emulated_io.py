"""An emulated CiA 401 digital I/O node: the suction cups' valves (outputs) and vacuum-ok
pressure switches (inputs), on the CiA 301 core of
:class:`~drma_hw.can.emulated_node.EmulatedNode`."""

from __future__ import annotations

from canopen.objectdictionary import datatypes as dt

from . import objects as od
from .emulated_node import RO, RW, EmulatedNode


class EmulatedIONode(EmulatedNode):
    """A CiA 401 digital I/O node: outputs switch the vacuum valves, inputs are the
    vacuum-ok pressure switches."""

    device_type = od.DEVICE_TYPE_IO
    name = "DRMA emulated CiA401 suction I/O"
    product_code = 0x0401_0001
    n_rpdo = 1
    n_tpdo = 1
    default_rpdo = (((od.DIGITAL_OUTPUTS, 1),),)
    default_tpdo = (((od.DIGITAL_INPUTS, 1),),)

    def add_application_objects(self) -> None:
        self.add(od.DIGITAL_INPUTS, 0, dt.UNSIGNED8, 1, RO, name="read input 8-bit")
        self.add(od.DIGITAL_INPUTS, 1, dt.UNSIGNED8, 0, RO, pdo=True, name="inputs 1-8")
        self.add(od.DIGITAL_OUTPUTS, 0, dt.UNSIGNED8, 1, RO, name="write output 8-bit")
        self.add(od.DIGITAL_OUTPUTS, 1, dt.UNSIGNED8, 0, RW, pdo=True, name="outputs 1-8")
