"""The CiA 402 bring-up through canopen and the drive's EDS (hal.can.cia402_bringup), against
the emulated drives on python-can's virtual bus: what goes on the wire (NMT by canopen, the
CiA 301 PDO procedure of canopen's ``save()``), the emulator's refusals that make the
procedure checkable, and a user's EDS that lacks what the bring-up needs."""

from __future__ import annotations

import struct
from pathlib import Path

import can
import pytest

from hal.can import cia402 as co
from hal.can.cia402_bringup import DEFAULT_EDS, PDO_LAYOUT
from hal.can.protocol import BringUpError
from sim.can_emulator.cia402_od import ABORT_UNSUPPORTED_ACCESS, ABORT_VALUE_RANGE
from sim.can_emulator.setup import EmulatedCanSetup

pytestmark = pytest.mark.hil

NODES = range(1, 7)


def bus_frames(sniffer: can.BusABC) -> list[can.Message]:
    out = []
    while (msg := sniffer.recv(timeout=0)) is not None:
        out.append(msg)
    return out


def sdo_downloads(frames, node_id: int) -> list[tuple[int, int, int]]:
    """(index, sub-index, value) of each expedited SDO download request to ``node_id``, in order."""
    out = []
    for msg in frames:
        if msg.arbitration_id == co.SDO_RX_BASE + node_id and msg.data[0] >> 5 == 1:
            assert msg.data[0] & 0x02, "a parameter of at most 4 bytes goes expedited"
            size = 4 - ((msg.data[0] >> 2) & 0x3)
            index, sub = struct.unpack_from("<HB", msg.data, 1)
            out.append((index, sub, int.from_bytes(msg.data[4:4 + size], "little")))
    return out


@pytest.fixture
def sniffed():
    """A stepped pair and a listener on its bus (opened before the driver's first frame)."""
    pair = EmulatedCanSetup("cia402", "ur5e", clock="stepped", rate=250.0)
    sniffer = can.Bus(interface="virtual", channel=pair.channel)
    yield pair, sniffer
    sniffer.shutdown()
    pair.close()


def test_nmt_goes_through_canopen_pre_operational_per_drive_then_one_start(sniffed):
    pair, sniffer = sniffed
    pair.arm.configure()
    frames = bus_frames(sniffer)
    nmt = [(i, bytes(m.data)) for i, m in enumerate(frames) if m.arbitration_id == co.NMT_ID]
    assert [data for _i, data in nmt] == [bytes((co.NMT_PRE_OPERATIONAL, n)) for n in NODES] + [bytes((co.NMT_START, 0))]
    for (position, _data), node in zip(nmt, NODES):  # each drive's pre-operational before its first SDO
        first_sdo = next(i for i, m in enumerate(frames) if m.arbitration_id == co.SDO_RX_BASE + node)
        assert position < first_sdo
    last_sdo = max(i for i, m in enumerate(frames) if m.arbitration_id & 0x780 == co.SDO_RX_BASE)
    assert nmt[-1][0] > last_sdo  # started once configured
    assert [d.node.nmt.state for d in pair.emulator.drives] == ["OPERATIONAL"] * 6
    network = pair.arm.link.network
    assert network.nmt.state == "OPERATIONAL"  # canopen's NMT master (node id 0) sent it
    pair.arm.shutdown()  # the drives back to pre-operational, by canopen's broadcast
    assert [bytes(m.data) for m in bus_frames(sniffer) if m.arbitration_id == co.NMT_ID] == [bytes((co.NMT_PRE_OPERATIONAL, 0))]
    assert network.nmt.state == "PRE-OPERATIONAL"


def test_pdos_are_saved_by_the_cia301_procedure_and_left_to_the_cyclic_path(sniffed):
    """Per PDO on the wire: COB-ID invalid first, mapping count 0 before the entries, the count
    after them, COB-ID valid last; nothing else mapped; then no canopen PDO callback remains."""
    pair, sniffer = sniffed
    pair.arm.configure()
    frames = bus_frames(sniffer)
    for node in NODES:
        writes = sdo_downloads(frames, node)
        for pdo in PDO_LAYOUT:
            comm, mapping = pdo.comm_index, pdo.map_index
            mine = [(k, w) for k, w in enumerate(writes) if w[0] in (comm, mapping)]
            cob_writes = [(k, value) for k, (_i, sub, value) in mine if _i == comm and sub == 1]
            assert cob_writes[0][1] & 0x80000000 and cob_writes[0][0] == mine[0][0]  # invalid first
            assert cob_writes[-1] == (mine[-1][0], pdo.cob_base + node)  # valid last, its COB-ID
            map_writes = [(sub, value) for _k, (i, sub, value) in mine if i == mapping]
            entries = [(o, s, 32 if t == 0x4 else 16 if t == 0x6 else 8) for o, s, t in pdo.objects]
            assert map_writes == [(0, 0)] + [(k, co.pdo_mapping_entry(*e)) for k, e in enumerate(entries, 1)] \
                + [(0, len(entries))]
            assert (comm, 2, pdo.transmission_type) in writes
        drive = pair.emulator.drives[node - 1]
        assert drive.get(0x1400, 5) == 50 and drive.get(0x1801, 5) == 100  # deadline, event timer [ms]
        assert [drive.pdo_enabled(c)[0] for c in (0x1401, 0x1402, 0x1403, 0x1802, 0x1803)] == [False] * 5
    subscribed = set(pair.arm.link.network.subscribers)
    assert not {c for c in subscribed if c & 0x780 in (0x180, 0x200, 0x280, 0x300, 0x380, 0x400, 0x480, 0x500)}


def test_a_pdo_enabled_by_the_drive_is_disabled():
    """A drive whose defaults enable another TPDO: the bring-up turns it off (its frames would land
    on the drive's ids), by the same save()."""
    pair = EmulatedCanSetup("cia402", "ur5e", clock="stepped", rate=250.0)
    try:
        drive = pair.emulator.drives[2]
        drive.put(0x1A02, 1, co.pdo_mapping_entry(0x6041, 0, 16))
        drive.put(0x1A02, 0, 1)
        drive.put(0x1802, 1, 0x380 + drive.node_id)  # valid
        pair.arm.configure()
        assert drive.pdo_enabled(0x1802) == (False, 0x380 + drive.node_id)
        assert drive.mapping(0x1A02) == [(0x6041, 0, 16)]  # only disabled, as a master should
    finally:
        pair.close()


def test_the_emulated_drive_refuses_what_cia301_forbids(sniffed):
    """Through the driver's own canopen node, after the bring-up: the refusals that make the
    PDO procedure checkable, with CiA 301's abort codes."""
    import canopen

    pair, _sniffer = sniffed
    pair.arm.configure()
    node = pair.arm.link.network[1]
    with pytest.raises(canopen.SdoAbortedError) as err:
        node.sdo[0x1A00][1].raw = co.pdo_mapping_entry(0x6041, 0, 16)  # mapping of a valid PDO
    assert err.value.code == ABORT_UNSUPPORTED_ACCESS
    with pytest.raises(canopen.SdoAbortedError) as err:
        node.sdo[0x1A00][0].raw = 0
    assert err.value.code == ABORT_UNSUPPORTED_ACCESS
    with pytest.raises(canopen.SdoAbortedError) as err:
        node.sdo[0x1800][1].raw = 0x190  # another COB-ID while valid
    assert err.value.code == ABORT_VALUE_RANGE
    node.sdo[0x1800][1].raw = 0x80000181  # invalid: the mapping may change, but sub-index 0 first
    with pytest.raises(canopen.SdoAbortedError) as err:
        node.sdo[0x1A00][1].raw = co.pdo_mapping_entry(0x6041, 0, 16)
    assert err.value.code == ABORT_UNSUPPORTED_ACCESS
    with pytest.raises(canopen.SdoAbortedError) as err:
        node.sdo[0x1800][2].raw = 245  # reserved transmission type
    assert err.value.code == ABORT_VALUE_RANGE
    assert pair.emulator.drives[0].mapping(0x1A00) == [(0x6064, 0, 32), (0x606C, 0, 32)]  # untouched


def edited_eds(tmp_path: Path, name: str, edit) -> Path:
    """A copy of the shipped EDS with its sections edited by ``edit(sections)``
    ({section name: its lines})."""
    sections: dict[str, list[str]] = {}
    current = ""
    for line in DEFAULT_EDS.read_text().splitlines():
        if line.startswith("["):
            current = line.strip("[]")
            sections[current] = []
        sections.setdefault(current, []).append(line)
    edit(sections)
    path = tmp_path / name
    path.write_text("\n".join(line for lines in sections.values() for line in lines) + "\n")
    return path


def without(*names):
    def edit(sections):
        for name in names:
            del sections[name]
    return edit


def replacing(section: str, key: str, value: str):
    def edit(sections):
        sections[section] = [f"{key}={value}" if line.startswith(f"{key}=") else line for line in sections[section]]
    return edit


@pytest.mark.parametrize("edit, object_name, problem", [
    (without("6007"), "0x6007:00", "is missing"),
    (without("1400sub5"), "0x1400:05", "is missing"),
    (without("606C"), "0x606C:00", "is missing"),
    (replacing("1017", "AccessType", "ro"), "0x1017:00", "is not writable"),
    (replacing("60FF", "DataType", "0x0003"), "0x60FF:00", "is INTEGER16, CiA 402 and the cyclic frames need INTEGER32"),
    (replacing("6041", "PDOMapping", "0"), "0x6041:00", "is not PDO-mappable"),
])  # fmt: skip
def test_a_user_eds_without_what_the_bringup_needs_is_refused_before_any_frame(tmp_path, edit, object_name, problem):
    from hal.can.driver import CanArm

    eds = edited_eds(tmp_path, "maker_drive.eds", edit)
    pair = EmulatedCanSetup("cia402", "ur5e", clock="stepped", rate=250.0, driver_options={"protocol_options": {"eds": str(eds)}})
    sniffer = can.Bus(interface="virtual", channel=pair.channel)
    try:
        with pytest.raises(BringUpError) as err:
            pair.arm.configure()
        assert err.value.step == "EDS" and err.value.node == 1
        assert object_name in str(err.value) and problem in str(err.value) and str(eds) in str(err.value)
        if object_name == "0x6007:00":  # the message docs/can-deploy.md quotes
            assert str(err.value) == f"CAN bring-up failed at EDS (node 1): 0x6007:00 (abort connection option code) is missing in {eds}"
        assert not [m for m in bus_frames(sniffer) if m.arbitration_id in (co.NMT_ID,) or m.arbitration_id & 0x780 == co.SDO_RX_BASE]
        assert isinstance(pair.arm, CanArm) and pair.arm.link is None
    finally:
        sniffer.shutdown()
        pair.close()


def test_an_eds_that_is_no_file_is_refused_naming_it(tmp_path):
    missing = tmp_path / "nowhere.eds"
    pair = EmulatedCanSetup("cia402", "ur5e", clock="stepped", rate=250.0, driver_options={"protocol_options": {"eds": str(missing)}})
    try:
        with pytest.raises(BringUpError) as err:
            pair.arm.configure()
        assert err.value.step == "EDS" and str(missing) in str(err.value)
    finally:
        pair.close()


def test_a_user_eds_per_joint_is_what_each_drive_is_brought_up_with(tmp_path):
    """A maker's EDS with more than the bring-up needs (an extra object) per joint: loaded into each
    node, the arm runs."""
    extra = edited_eds(tmp_path, "maker_drive.eds", lambda s: s.update({"2000": [
        "[2000]", "ParameterName=Maker's own setting", "ObjectType=0x7", "DataType=0x0007", "AccessType=rw",
        "DefaultValue=0", "PDOMapping=0", ""]}))  # fmt: skip
    paths = [str(DEFAULT_EDS)] * 3 + [str(extra)] * 3
    pair = EmulatedCanSetup("cia402", "ur5e", clock="stepped", rate=250.0, driver_options={"protocol_options": {"eds": paths}})
    try:
        pair.arm.configure()
        network = pair.arm.link.network
        assert [0x2000 in network[n].object_dictionary for n in NODES] == [False] * 3 + [True] * 3
        assert pair.arm.diagnostics()["eds"] == sorted(set(paths))
        pair.arm.activate()
        assert pair.emulator.states() == ["operation enabled"] * 6
    finally:
        pair.close()


def test_the_command_line_option_names_the_eds(tmp_path):
    """``vservo hal --backend can --can-protocol-option eds=FILE``: the file reaches the bring-up."""
    import argparse

    from hal.node import _can_options, add_arguments

    eds = edited_eds(tmp_path, "maker_drive.eds", without("6085"))
    parser = argparse.ArgumentParser()
    add_arguments(parser)
    args = parser.parse_args(["--backend", "can", "--can-interface", "virtual", "--can-protocol-option", f"eds={eds}"])
    args.drive_scalings = None
    options = _can_options(args)
    assert options["protocol_options"] == {"eds": str(eds)}
    pair = EmulatedCanSetup("cia402", "ur5e", clock="stepped", rate=250.0, driver_options=options)
    try:
        with pytest.raises(BringUpError, match=r"0x6085:00 \(quick stop deceleration\) is missing in .*maker_drive.eds"):
            pair.arm.configure()
    finally:
        pair.close()
