"""The bring-up of one CiA 402 drive through the ``canopen`` library and the drive's EDS.

The EDS (CiA 306) describes the drive's object dictionary: :data:`DEFAULT_EDS` (the one this
package ships, which the emulated drives of ``sim.can_emulator`` are built from) or the
drive maker's file (the protocol option ``eds``).  :func:`drive_node` loads it into a
``canopen.RemoteNode`` and refuses (:class:`~hal.can.protocol.BringUpError`, naming the object
and the file) an EDS that lacks an object the bring-up writes, declares it read-only, or gives
a mapped object another type than the one the raw cyclic frames carry
(:mod:`hal.can.cia402`): every check is done before the first frame is sent.

:func:`configure_drive` then does, by SDO through the EDS's objects:

1. device type 0x1000 must be profile 402;
2. producer heartbeat 0x1017, consumer heartbeat 0x1016:01 (watching the master's
   heartbeat), abort-connection reaction 0x6007 (fault), quick-stop option 0x605A (ramp
   then switch on disabled), quick-stop deceleration 0x6085, software position limits
   0x607D, max speed 0x6080, mode 0x6060 = 9;
3. the PDOs with canopen's own procedure (per map of ``node.rpdo`` / ``node.tpdo``: ``read()``,
   ``clear``, ``add_variable``, ``trans_type``, ``event_timer``, ``cob_id``, ``enabled``,
   ``save()``; ``save`` follows CiA 301: COB-ID invalid, communication
   parameters, mapping count 0, entries, count, COB-ID valid): :data:`PDO_LAYOUT`; any other
   PDO the drive had enabled is disabled (its frames would reach the driver's ids).

The PDO objects are for the configuration only: once saved they are unsubscribed from the
network, and the cyclic exchange builds and decodes the frames itself
(:class:`~hal.can.cia402_protocol.Cia402Protocol`, whose speed ``vservo bench can`` measures).
NMT (pre-operational before, start after) is canopen's too, sent by the protocol.
"""

from __future__ import annotations

import functools
import os
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path

from hal.can import cia402 as co
from hal.can.protocol import BringUpError

#: the EDS of the drive the driver expects, shipped with this package (the emulated drive's)
DEFAULT_EDS = Path(__file__).with_name("cia402_drive.eds")

#: canopen data type codes (CiA 301) of the objects the raw cyclic frames carry, and their names
_INTEGER8, _INTEGER32, _UNSIGNED16 = 0x2, 0x4, 0x6
_TYPE_NAMES = {0x1: "BOOLEAN", 0x2: "INTEGER8", 0x3: "INTEGER16", 0x4: "INTEGER32", 0x5: "UNSIGNED8",
               0x6: "UNSIGNED16", 0x7: "UNSIGNED32", 0x8: "REAL32", 0x9: "VISIBLE_STRING"}  # fmt: skip


@dataclass(frozen=True)
class PdoSetting:
    """One PDO the driver uses: ``direction`` "rpdo" or "tpdo", its ``number`` (1..4),
    ``cob_base`` (+ node id: its COB-ID), the ``objects`` it maps ((index, sub-index, data type)
    each, in frame order), the ``transmission_type`` and the name of the protocol attribute
    [s] that gives its event timer (``timer``; sub-index 5: RPDO deadline / TPDO event timer),
    or None to leave the drive's."""

    direction: str
    number: int
    cob_base: int
    objects: tuple[tuple[int, int, int], ...]
    transmission_type: int
    timer: str | None = None

    @property
    def comm_index(self) -> int:
        return (0x1400 if self.direction == "rpdo" else 0x1800) + self.number - 1

    @property
    def map_index(self) -> int:
        return self.comm_index + 0x200


#: the PDOs of :mod:`hal.can.cia402`'s frame table (the raw cyclic path packs exactly these)
PDO_LAYOUT = (
    # RPDO1: controlword + target velocity, every SYNC, with the RPDO deadline
    PdoSetting("rpdo", 1, co.RPDO1_BASE, ((co.OD_CONTROLWORD, 0, _UNSIGNED16), (co.OD_TARGET_VELOCITY, 0, _INTEGER32)),
               1, "rpdo_deadline"),
    # TPDO1: position + velocity actual, every SYNC
    PdoSetting("tpdo", 1, co.TPDO1_BASE, ((co.OD_POSITION_ACTUAL, 0, _INTEGER32), (co.OD_VELOCITY_ACTUAL, 0, _INTEGER32)), 1),
    # TPDO2: statusword + mode display, on change (type 255) + event timer
    PdoSetting("tpdo", 2, co.TPDO2_BASE, ((co.OD_STATUSWORD, 0, _UNSIGNED16), (co.OD_MODES_DISPLAY, 0, _INTEGER8)),
               255, "statusword_event_timer"),
)  # fmt: skip

#: (index, sub-index) -> what it is, of every object the bring-up reads or writes by SDO
SDO_OBJECTS = {
    (0x1000, 0): "device type",
    (co.OD_PRODUCER_HEARTBEAT, 0): "producer heartbeat time",
    (co.OD_CONSUMER_HEARTBEAT, 1): "consumer heartbeat time",
    (co.OD_ABORT_CONNECTION, 0): "abort connection option code",
    (co.OD_QUICK_STOP_OPTION, 0): "quick stop option code",
    (co.OD_QUICK_STOP_DECELERATION, 0): "quick stop deceleration",
    (co.OD_SOFTWARE_POSITION_LIMIT, 1): "min position limit",
    (co.OD_SOFTWARE_POSITION_LIMIT, 2): "max position limit",
    (co.OD_MAX_MOTOR_SPEED, 0): "max motor speed",
    (co.OD_MODES_OF_OPERATION, 0): "modes of operation",
}


def _pdo_parameters(pdo: PdoSetting) -> dict[tuple[int, int], str]:
    """The communication and mapping sub-indices ``pdo``'s configuration writes."""
    name = f"{pdo.direction.upper()}{pdo.number}"
    out = {(pdo.comm_index, 1): f"{name} COB-ID", (pdo.comm_index, 2): f"{name} transmission type",
           (pdo.map_index, 0): f"{name} number of mapped objects"}  # fmt: skip
    if pdo.timer is not None:
        out[(pdo.comm_index, 5)] = f"{name} event timer"
    for k in range(1, len(pdo.objects) + 1):
        out[(pdo.map_index, k)] = f"{name} mapped object {k}"
    return out


def eds_paths(eds: str | os.PathLike | Sequence[str | os.PathLike] | None, n: int) -> tuple[str, ...]:
    """One EDS path per drive: ``eds`` None (:data:`DEFAULT_EDS`), one path for every drive, or
    ``n`` paths in joint order (ValueError otherwise)."""
    if eds is None or isinstance(eds, (str, os.PathLike)):
        return (os.fspath(eds if eds is not None else DEFAULT_EDS),) * n
    paths = tuple(os.fspath(p) for p in eds)
    if len(paths) != n:
        raise ValueError(f"need one EDS for every drive or one per joint ({n}), got {len(paths)}")
    return paths


def _entry(od, index: int, sub: int):
    """The OD variable at ``index``:``sub`` (None when the EDS lacks it)."""
    from canopen import objectdictionary as odm

    if index not in od:
        return None
    obj = od[index]
    if isinstance(obj, odm.ODVariable):
        return obj if sub == 0 else None
    return obj[sub] if sub in obj else None


def check_eds(od, path: str, node_id: int) -> None:
    """Refuse (:class:`BringUpError`, step "EDS") an object dictionary ``od`` (of the file
    ``path``) without every object the bring-up of node ``node_id`` needs: the SDO parameters
    (readable / writable as used), each PDO's parameters, and the mapped objects, mappable and
    of the type the raw cyclic frames carry."""

    def refuse(index: int, sub: int, what: str, problem: str) -> None:
        raise BringUpError("EDS", f"0x{index:04X}:{sub:02X} ({what}) {problem} in {path}", node_id)

    needed = dict(SDO_OBJECTS)
    for pdo in PDO_LAYOUT:
        needed.update(_pdo_parameters(pdo))
    for (index, sub), what in needed.items():
        var = _entry(od, index, sub)
        if var is None:
            refuse(index, sub, what, "is missing")
        if index == 0x1000 and not var.readable:
            refuse(index, sub, what, "is not readable")
        if index != 0x1000 and not var.writable:
            refuse(index, sub, what, f"is not writable (access {var.access_type})")
    for pdo in PDO_LAYOUT:
        for index, sub, data_type in pdo.objects:
            what = f"mapped by {pdo.direction.upper()}{pdo.number}"
            var = _entry(od, index, sub)
            if var is None:
                refuse(index, sub, what, "is missing")
            if not var.pdo_mappable:
                refuse(index, sub, what, "is not PDO-mappable")
            if var.data_type != data_type:
                found = _TYPE_NAMES.get(var.data_type, f"type 0x{var.data_type or 0:X}")
                refuse(index, sub, what, f"is {found}, CiA 402 and the cyclic frames need {_TYPE_NAMES[data_type]}")


@functools.lru_cache(maxsize=64)
def _parsed_eds(path: str, node_id: int, _mtime_ns: int, _size: int):
    """``path`` parsed for ``node_id`` (once per version of the file: parsing costs ~15 ms a
    node, and a bring-up after a fault or a test suite's many repeat it; the driver's nodes
    only read their object dictionary)."""
    import canopen

    return canopen.import_od(path, node_id)


def drive_node(node_id: int, path: str):
    """A ``canopen.RemoteNode`` for drive ``node_id`` with the EDS ``path`` (checked by
    :func:`check_eds`; a file that cannot be read or parsed: :class:`BringUpError`)."""
    import canopen

    try:
        stat = os.stat(path)
        od = _parsed_eds(os.path.abspath(path), node_id, stat.st_mtime_ns, stat.st_size)
    except Exception as exc:  # noqa: BLE001 - missing file, not an EDS, a malformed entry: one line
        raise BringUpError("EDS", f"cannot load {path}: {exc}", node_id) from exc
    check_eds(od, path, node_id)
    return canopen.RemoteNode(node_id, od)


def configure_drive(node, protocol, axis: int, limits) -> None:
    """Steps 1-3 of the module docstring for ``node`` (a :func:`drive_node` on the network,
    NMT pre-operational), joint ``axis`` of ``protocol`` (a
    :class:`~hal.can.cia402_protocol.Cia402Protocol`: its scaling, heartbeat and timer
    settings) with the joint ``limits``.  SDO aborts and time-outs propagate (canopen's
    exceptions); a value the EDS's type cannot hold is a :class:`BringUpError`."""
    from canopen.sdo import SdoVariable

    sdo = node.sdo
    device_type = sdo[0x1000].raw
    if device_type & 0xFFFF != 402:
        raise BringUpError("device type 0x1000", f"profile {device_type & 0xFFFF}, expected 402", node.id)
    scaling = protocol.scaling[axis]
    c = abs(protocol.counts[axis])  # magnitudes: deceleration, speed
    # the limits in counts: a reversed axis (direction -1) swaps them
    lo, hi = sorted((scaling.position_to_counts(limits.q_min[axis]), scaling.position_to_counts(limits.q_max[axis])))
    timeout_ms = max(1, round(protocol.heartbeat_timeout * 1000))
    values = (
        (co.OD_PRODUCER_HEARTBEAT, 0, max(1, round(protocol.heartbeat_period * 1000))),
        (co.OD_CONSUMER_HEARTBEAT, 1, co.consumer_heartbeat_entry(protocol.master_node_id, timeout_ms)),
        (co.OD_ABORT_CONNECTION, 0, co.ABORT_FAULT),
        (co.OD_QUICK_STOP_OPTION, 0, 2),  # quick-stop ramp, then switch on disabled
        (co.OD_QUICK_STOP_DECELERATION, 0, int(round(limits.a_max[axis] * c))),
        (co.OD_SOFTWARE_POSITION_LIMIT, 1, lo),
        (co.OD_SOFTWARE_POSITION_LIMIT, 2, hi),
        (co.OD_MAX_MOTOR_SPEED, 0, int(round(limits.v_max[axis] * c))),
        (co.OD_MODES_OF_OPERATION, 0, co.MODE_CSV),
    )
    for index, sub, value in values:
        try:
            SdoVariable(sdo, _entry(node.object_dictionary, index, sub)).raw = value
        except ValueError as exc:  # the value does not fit the EDS's type (e.g. a limit beyond int32 counts)
            raise BringUpError("SDO configuration", f"0x{index:04X}:{sub:02X} = {value}: {exc}", node.id) from exc
    configure_pdos(node, protocol)


def configure_pdos(node, protocol) -> None:
    """Step 3: :data:`PDO_LAYOUT` through canopen's PDO API, the other PDOs disabled, then
    every PDO map unsubscribed (the cyclic path reads the frames itself).

    Each map of the layout is ``read()`` from the drive first (what the layout does not set,
    e.g. a TPDO's inhibit time, is written back as it was); of the others only the COB-ID is
    read, and a PDO found enabled is read and saved disabled: at most 5 SDO reads a PDO, not a
    ``read()`` of all eight maps (about twice the bring-up's SDO traffic)."""
    wanted = {(pdo.direction, pdo.number): pdo for pdo in PDO_LAYOUT}
    to_save = []
    for direction, pdos in (("rpdo", node.rpdo), ("tpdo", node.tpdo)):
        for number, pdo_map in pdos.map.items():
            setting = wanted.get((direction, number))
            if setting is None:
                if not pdo_map.com_record[1].raw & 0x80000000:  # enabled: its frames would land on the driver's ids
                    pdo_map.read()
                    pdo_map.enabled = False
                    to_save.append(pdo_map)
                continue
            pdo_map.read()
            pdo_map.clear()
            for index, sub, _data_type in setting.objects:
                pdo_map.add_variable(index, sub)
            pdo_map.trans_type = setting.transmission_type
            if setting.timer is not None:
                pdo_map.event_timer = max(1, round(getattr(protocol, setting.timer) * 1000))  # [ms]
            pdo_map.cob_id = setting.cob_base + node.id
            pdo_map.enabled = True
            to_save.append(pdo_map)
    for pdo_map in to_save:
        pdo_map.save()
    unsubscribe_pdos(node)


def unsubscribe_pdos(node) -> None:
    """Remove ``node``'s PDO maps from its network's subscribers (``read()`` and ``save()``
    subscribe the enabled ones): canopen then does no work per PDO frame."""
    subscribers = node.network.subscribers
    for pdos in (node.rpdo, node.tpdo):
        for pdo_map in pdos.map.values():
            for cob_id, callbacks in list(subscribers.items()):
                if pdo_map.on_message in callbacks:
                    node.network.unsubscribe(cob_id, pdo_map.on_message)
