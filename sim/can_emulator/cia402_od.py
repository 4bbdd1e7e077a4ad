"""The object dictionary of the emulated CiA 402 drive (:mod:`sim.can_emulator.cia402_drives`):
loaded from the EDS the driver ships and loads by default (``hal/can/cia402_drive.eds``, what a
generic CANopen master reads), the SDO abort codes it answers, the mappable objects and the PDO
parameter records."""

from __future__ import annotations

import struct

from hal.can import cia402 as co
from hal.can.cia402_bringup import DEFAULT_EDS

#: the emulated drive's EDS: the driver's default one
EDS_PATH = DEFAULT_EDS
#: CiA 301 EMCY "communication, generic": here the SYNC was lost (0x1006 supervision)
EMCY_SYNC_LOSS = 0x8100
#: CiA 301 SDO abort codes used by the drive
ABORT_UNSUPPORTED_ACCESS = 0x06010000
ABORT_NOT_MAPPABLE = 0x06040041
ABORT_PDO_LENGTH = 0x06040042
ABORT_VALUE_RANGE = 0x06090030
ABORT_WRONG_STATE = 0x08000022  # data cannot be stored because of the present device state
#: objects a PDO may map (the EDS's PDOMapping=1), with their size [bits]
MAPPABLE = {
    (0x1001, 0): 8,
    (0x603F, 0): 16,
    (0x6040, 0): 16,
    (0x6041, 0): 16,
    (0x6060, 0): 8,
    (0x6061, 0): 8,
    (0x6064, 0): 32,
    (0x606C, 0): 32,
    (0x60FF, 0): 32,
}
#: the modes of operation this drive accepts in 0x6060 (0: no mode)
MODES = (0, co.MODE_CSV)
#: PDO parameter indices: (communication, mapping) of RPDO1..4 and TPDO1..4
RPDOS = tuple((0x1400 + k, 0x1600 + k) for k in range(4))
TPDOS = tuple((0x1800 + k, 0x1A00 + k) for k in range(4))
_STRUCT_OF_TYPE = {0x1: "?", 0x2: "b", 0x3: "h", 0x4: "i", 0x5: "B", 0x6: "H", 0x7: "I"}
#: NMT states (heartbeat byte)
NMT_BOOT, NMT_STOPPED, NMT_OPERATIONAL, NMT_PRE_OPERATIONAL = 0x00, 0x04, 0x05, 0x7F
_NMT_NAME = {NMT_BOOT: "INITIALISING", NMT_STOPPED: "STOPPED", NMT_OPERATIONAL: "OPERATIONAL", NMT_PRE_OPERATIONAL: "PRE-OPERATIONAL"}
_CANOPEN_NMT = {NMT_BOOT: 0, NMT_STOPPED: 4, NMT_OPERATIONAL: 5, NMT_PRE_OPERATIONAL: 127}


def drive_object_dictionary(node_id: int | None = None):
    """The object dictionary of an emulated CiA 402 CSV drive, from :data:`EDS_PATH`
    (``$NODEID`` in the defaults resolved with ``node_id``)."""
    import canopen

    return canopen.import_od(str(EDS_PATH), node_id)


def _variables(od):
    """Every (index, subindex) -> ODVariable of ``od``."""
    from canopen import objectdictionary as odm

    out = {}
    for index in od:
        obj = od[index]
        if isinstance(obj, odm.ODVariable):
            out[(index, 0)] = obj
        else:
            for sub in obj:
                out[(index, sub)] = obj[sub]
    return out


class _Pdo:
    """One PDO's compiled mapping: ``objects`` ((index, sub) each), ``codec`` (a Struct)."""

    __slots__ = ("objects", "codec")

    def __init__(self, objects: list[tuple[int, int]], codec: struct.Struct) -> None:
        self.objects = objects
        self.codec = codec
