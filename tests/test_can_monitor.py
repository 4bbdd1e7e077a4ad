"""``vservo can-monitor`` and ``vservo emulate-arm``: the traffic decoder on hand-made
frames (pure), the monitor on live traffic of a driver + emulated arm (hil), and the two
programs started as commands."""

from __future__ import annotations

import argparse
import subprocess
import sys
import threading

import can
import numpy as np
import pytest

from hal.can import cia402 as co
from hal.can import piper as pp
from hal.can.monitor import TrafficDecoder, add_arguments
from hal.can.monitor import run as monitor_run


def m(arbitration_id: int, data: bytes = b"") -> can.Message:
    return can.Message(arbitration_id=arbitration_id, data=data, is_extended_id=False)


def test_decoder_cia402_frames():
    d = TrafficDecoder("cia402", counts_per_unit=1000.0)
    assert d.decode(m(co.NMT_ID, bytes((co.NMT_START, 0)))).text == "start -> all nodes"
    r = d.decode(m(*co.rpdo1_frame(2, 0x000F, 500)))
    assert (r.service, r.joint) == ("RPDO1", 1) and "enable operation" in r.text and "+0.5000 rad/s" in r.text
    r = d.decode(m(*co.tpdo1_frame(2, 1500, -250)))
    assert "+1.50000 rad" in r.text and "-0.2500 rad/s" in r.text
    r = d.decode(m(*co.tpdo2_frame(2, 0x0218, 9)))
    assert r.fault and "fault" in r.text
    r = d.decode(m(*co.emcy_frame(2, 0x8250, 0x11)))
    assert r.fault and r.service == "EMCY" and "0x8250" in r.text
    assert not d.decode(m(*co.emcy_frame(2, 0x0000))).fault
    assert d.decode(m(*co.heartbeat_frame(3, 0x05))).text == "node 3 OPERATIONAL"
    assert d.decode(m(0x603, bytes.fromhex("2f60600009000000"))).text.startswith("node 3 -> download 0x6060:00")
    assert d.decode(m(0x583, bytes.fromhex("8060600000000206"))).fault  # SDO abort
    assert d.decode(can.Message(is_error_frame=True)).fault
    assert d.joints[1].state == "fault" and d.joints[1].position == pytest.approx(1.5)
    assert "fault" in d.summary()


def test_decoder_auto_tells_piper_from_canopen():
    d = TrafficDecoder("auto")
    assert d.decode(m(*pp.joint_feedback_frames([0.1] * 6)[0])).service == "JOINTS"
    assert d.decode(m(*pp.motion_ctrl_1_frame(pp.EMERGENCY_STOP))).fault
    assert d.decode(m(*pp.status_frame(pp.PiperStatus(1, 0, 1, 0, 0, 0, 1)))).fault
    assert d.decode(m(*co.tpdo1_frame(1, 0, 0))).service == "TPDO1"  # node 1 is one of ours
    # 0x2A1 is the PiPER status, and also TPDO2 of CANopen node 0x21: the node ids decide
    assert d.decode(m(0x2A1, bytes.fromhex("0100010000000000"))).service == "STATUS"
    d21 = TrafficDecoder("auto", node_ids=(0x21, 2, 3, 4, 5, 6))
    assert d21.decode(m(0x2A1, bytes.fromhex("370209"))).service == "TPDO2"


@pytest.mark.hil
def test_monitor_decodes_live_traffic_and_faults(capsys):
    from sim.can_emulator.setup import EmulatedCanSetup

    pair = EmulatedCanSetup("cia402", robot=None, clock="stepped")
    try:
        parser = argparse.ArgumentParser()
        add_arguments(parser)
        args = parser.parse_args(["--can-interface", "virtual", "--can-channel", pair.channel, "--duration", "1.0",
                                  "--summary", "0.5", "--no-sync"])
        thread = threading.Thread(target=monitor_run, args=(args,))
        thread.start()
        arm = pair.arm
        arm.configure()
        arm.activate()
        for _ in range(20):
            arm.write(np.full(6, 0.1))
            pair.advance(0.01)
        pair.emulator.inject_emcy(2)
        pair.advance(0.05)
        thread.join(timeout=5)
    finally:
        pair.close()
    out = capsys.readouterr().out
    assert "download 0x1017:00" in out  # bring-up by SDO
    assert "start -> all nodes" in out
    assert "operation enabled" in out and "RPDO1" in out and "TPDO1" in out
    assert "!!" in out and "EMCY 0x2310" in out
    assert "SYNC" not in out
    assert "joint  state" in out


@pytest.mark.hil
def test_programs_start_and_stop_as_commands():
    base = [sys.executable, "-m", "hal.tools.cli"]
    emu = subprocess.run(base + ["emulate-arm", "--can-protocol", "piper", "--kinematic", "--can-interface", "virtual",
                                 "--can-channel", "cmdtest", "--duration", "0.3", "--status", "0.1"],
                         capture_output=True, text=True, timeout=60)
    assert emu.returncode == 0, emu.stderr
    assert "emulated piper arm" in emu.stdout and "states=" in emu.stdout
    mon = subprocess.run(base + ["can-monitor", "--can-interface", "virtual", "--can-channel", "cmdtest", "--duration", "0.2"],
                         capture_output=True, text=True, timeout=60)
    assert mon.returncode == 0 and "0 frames" in mon.stdout
    bad = subprocess.run(base + ["can-monitor", "--can-interface", "no-such-interface", "--duration", "0.1"],
                         capture_output=True, text=True, timeout=60)
    assert bad.returncode == 1 and "cannot open CAN bus" in bad.stderr
