"""Every command-line mistake: one clear line, exit status 2 (usage) or 1 (runtime), never a
traceback, a hang or a status of 0, and nothing left behind (issues 13 and 27).

One table of bad invocations across the programs (:data:`CASES`). A case whose mistake is
found before anything starts (argparse, the checks at the edge of ``run``) calls the command
line's :func:`hal.tools.cli.main` in this process, in a scratch folder, with a SIGALRM
guard against a hang; a case that opens a Zenoh session, a port, a child process or waits
for a signal runs as a real process (``python -m hal.tools.cli ...``, a few at a time, each
with :data:`HANG_S` to finish). Every case then checks the same things: no ``Traceback``,
the expected status (never 0), the error said in one line that names the mistake, and the
scratch folder as it was (nothing created where the user did not ask for it).

The exit-status rule (docs/cli.md): 2 when the command line itself is wrong (an unknown
option, a value of the wrong type or out of range, a malformed endpoint, options that do
not go together); 1 when it is well-formed but cannot run here (a file that does not exist
or is not of its kind, a port in use, a measurement over its target with ``bench --check``);
130 after Ctrl-C.
"""

from __future__ import annotations

import contextlib
import io
import json
import os
import re
import signal
import socket
import subprocess
import sys
import time
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass, field
from pathlib import Path

import pytest

from hal.runtime.processes import free_tcp_port

USAGE, RUNTIME, INTERRUPTED = 2, 1, 130
#: a case still running after this long [s] is a hang (issue 27's target: none over 10 s)
HANG_S = 10.0


@dataclass(frozen=True)
class Case:
    """``argv`` (with {placeholders} filled by :func:`scratch`), the exit ``status`` expected,
    a piece of the error line (``expect``; None: no line asked for, e.g. after Ctrl-C),
    ``proc``: run as a real process; ``interrupt``: send SIGINT after this long [s]."""

    name: str
    argv: tuple[str, ...]
    status: int
    expect: str | None
    proc: bool = False
    interrupt: float | None = None
    marks: tuple = field(default=())


CASES: list[Case] = []


def case(name: str, argv: list[str], status: int, expect: str | None, *, proc: bool = False, interrupt: float | None = None) -> None:
    CASES.append(Case(name, tuple(argv), status, expect, proc or interrupt is not None, interrupt))


D = "{desired}"
POSE = ["--fovy", "45", "--pose", "0", "0", "0.6", "20", "0", "0"]
# -- the command itself
case("no-command", [], USAGE, "COMMAND")
case("unknown-command", ["fly"], USAGE, "invalid choice")
case("command-typo-suggests", ["dmeo"], USAGE, "did you mean demo")
case("top-level-unknown-option", ["--fast"], USAGE, "unrecognized")
# -- controller
case("controller-no-desired", ["controller"], USAGE, "--desired")
case("controller-missing-desired", ["controller", "--desired", "missing.json"], RUNTIME, "missing.json")
case("controller-desired-is-a-folder", ["controller", "--desired", "{dir}"], RUNTIME, "not a file")
case("controller-desired-fifo", ["controller", "--desired", "{fifo}"], RUNTIME, "not a regular file")
case("controller-desired-png", ["controller", "--desired", "{png}"], RUNTIME, "JSON")
case("controller-nan-s-star", ["controller", "--desired", "{nan}"], RUNTIME, "finite")
case("controller-not-json", ["controller", "--desired", "{badjson}"], RUNTIME, "JSON")
case("controller-desired-empty", ["controller", "--desired", "{empty}"], RUNTIME, "JSON")
case("controller-rate-0", ["controller", "--desired", D, "--rate", "0"], USAGE, "must be > 0")
case("controller-rate-negative", ["controller", "--desired", D, "--rate", "-5"], USAGE, "must be > 0")
case("controller-rate-text", ["controller", "--desired", D, "--rate", "fast"], USAGE, "not a number")
case("controller-rate-huge", ["controller", "--desired", D, "--rate", "1e9"], USAGE, "Hz")
case("controller-rate-inf", ["controller", "--desired", D, "--rate", "inf"], USAGE, "finite")
case("controller-gain-0", ["controller", "--desired", D, "--gain", "0"], USAGE, "must be > 0")
case("controller-gain-nan", ["controller", "--desired", D, "--gain", "nan"], USAGE, "finite")
case("controller-feature-timeout-negative", ["controller", "--desired", D, "--feature-timeout", "-1"], USAGE, "must be > 0")
case("controller-feature-timeout-nan", ["controller", "--desired", D, "--feature-timeout", "nan"], USAGE, "finite")
case("controller-feature-timeout-under-2-periods", ["controller", "--desired", D, "--feature-timeout", "0.05"], USAGE, "shorter than 2 periods of the camera and vision at 30 Hz", proc=True)
case("controller-state-timeout-under-2-periods", ["controller", "--desired", D, "--hal-rate", "50", "--state-timeout", "0.03"], USAGE, "shorter than 2 periods of the HAL at 50 Hz", proc=True)
case("controller-feature-rate-0", ["controller", "--desired", D, "--feature-rate", "0"], USAGE, "must be > 0")
case("controller-variant", ["controller", "--desired", D, "--variant", "magic"], USAGE, "invalid choice")
case("controller-model", ["controller", "--desired", D, "--robot-model", "nosuchrobot"], USAGE, "nosuchrobot")
case("controller-connect-garbage", ["controller", "--desired", D, "--connect", "garbage"], USAGE, "garbage")
case("controller-connect-no-protocol", ["controller", "--desired", D, "--connect", "127.0.0.1:7447"], USAGE, "tcp/127.0.0.1:7447")
case("controller-connect-bad-port", ["controller", "--desired", D, "--connect", "tcp/127.0.0.1:99999"], USAGE, "port")
case("controller-connect-bad-ip", ["controller", "--desired", D, "--connect", "tcp/256.1.1.1:7447"], USAGE, "256.1.1.1")
case("controller-connect-bad-host", ["controller", "--desired", D, "--connect", "tcp/robot_1..lan:7447"], USAGE, "host")
case("controller-connect-tls-without-tls", ["controller", "--desired", D, "--connect", "tls/127.0.0.1:7447"], USAGE, "--tls")
case("controller-listen-tls-without-tls", ["controller", "--desired", D, "--listen", "tls/127.0.0.1:0"], USAGE, "--tls")
case("controller-connect-empty", ["controller", "--desired", D, "--connect", ""], USAGE, "endpoint")
case("controller-config-missing", ["controller", "--desired", D, "--config", "nope.json5"], RUNTIME, "nope.json5")
case("controller-config-fifo", ["controller", "--desired", D, "--config", "{fifo}"], RUNTIME, "not a regular file")
case("controller-config-invalid", ["controller", "--desired", D, "--config", "{badcfg}"], RUNTIME, "not valid", proc=True)
case("controller-port-in-use", ["controller", "--desired", D, "--listen", "tcp/127.0.0.1:{busy}"], RUNTIME, "in use", proc=True)
case("controller-listen-public-no-tls", ["controller", "--desired", D, "--listen", "tcp/0.0.0.0:0"], USAGE, "--insecure")
case("controller-robot-name", ["controller", "--desired", D, "--robot", "a/b"], USAGE, "not a valid name")
case("controller-robot-name-empty", ["controller", "--desired", D, "--robot", ""], USAGE, "not a valid name")
case("controller-tls-missing-dir", ["controller", "--desired", D, "--tls", "nocerts"], RUNTIME, "vservo certs")
case("controller-tls-tcp-endpoint", ["controller", "--desired", D, "--tls", "{tls}", "--connect", "tcp/127.0.0.1:7447"], USAGE, "tls/")
case("controller-tls-unknown-identity", ["controller", "--desired", D, "--tls", "{tls}", "--identity", "ghost"], RUNTIME, "ghost")
case("controller-tls-not-a-controller-s-certificate", ["controller", "--desired", D, "--tls", "{tls}", "--identity", "vision"], RUNTIME, "not 'controller'", proc=True)
case("controller-nice", ["controller", "--desired", D, "--nice", "50"], USAGE, "-20..19")
case("controller-mode", ["controller", "--desired", D, "--mode", "router"], USAGE, "invalid choice")
case("controller-shm", ["controller", "--desired", D, "--shm", "maybe"], USAGE, "invalid choice")
case("controller-flag-typo", ["controller", "--desired", D, "--gian", "1"], USAGE, "did you mean --gain")
case("controller-positional", ["controller", "--desired", D, "extra"], USAGE, "unrecognized")
# -- hal
case("hal-rate-negative", ["hal", "--rate", "-100"], USAGE, "must be > 0")
case("hal-rate-0", ["hal", "--rate", "0"], USAGE, "must be > 0")
case("hal-command-timeout-0", ["hal", "--command-timeout", "0"], USAGE, "must be > 0")
case("hal-command-timeout-under-2-periods", ["hal", "--command-timeout", "0.015"], USAGE, "shorter than 2 periods of the controller at 100 Hz", proc=True)
case("hal-command-timeout-under-2-periods-of-a-slow-controller", ["hal", "--controller-rate", "20", "--command-timeout", "0.05"], USAGE, "(0.1 s; --controller-rate)", proc=True)
case("hal-decel-negative", ["hal", "--decel", "-1"], USAGE, "must be > 0")
case("hal-q-start-short", ["hal", "--q-start", "1", "2"], USAGE, "6 joints", proc=True)
case("hal-q-start-outside", ["hal", "--q-start", "100", "0", "0", "0", "0", "0"], USAGE, "outside its range", proc=True)
case("hal-q-start-nan", ["hal", "--q-start", "nan", "0", "0", "0", "0", "0"], USAGE, "finite")
case("hal-camera-rate-negative", ["hal", "--camera-rate", "-30"], USAGE, "must be > 0")
case("hal-camera-mode", ["hal", "--camera", "fisheye"], USAGE, "invalid choice")
case("hal-port-in-use", ["hal", "--camera", "none", "--listen", "tcp/127.0.0.1:{busy}"], RUNTIME, "in use", proc=True)
case("hal-connect-garbage", ["hal", "--connect", "garbage"], USAGE, "garbage")
case("hal-config-missing", ["hal", "--config", "nope.json5"], RUNTIME, "nope.json5")
case("hal-config-is-a-folder", ["hal", "--config", "{dir}"], RUNTIME, "not a file")
case("hal-listen-public-no-tls", ["hal", "--listen", "tcp/0.0.0.0:7447"], USAGE, "--insecure")
case("hal-backend-unknown", ["hal", "--backend", "warpdrive"], USAGE, "warpdrive")
case("hal-backend-typo-names-sim", ["hal", "--backend", "cann"], USAGE, "sim")
case("hal-resume-backoff", ["hal", "--resume-backoff", "-2"], USAGE, "must be > 0")
case("hal-model-unknown", ["hal", "--robot-model", "nosuchrobot"], USAGE, "nosuchrobot")
case("hal-can-rate-0", ["hal", "--backend", "can", "--can-rate", "0"], USAGE, "must be > 0")
case("hal-can-rate-nan", ["hal", "--backend", "can", "--can-rate", "nan"], USAGE, "finite")
case("hal-can-bitrate-negative", ["hal", "--backend", "can", "--can-bitrate", "-500000"], USAGE, "must be > 0")
case("hal-can-protocol", ["hal", "--backend", "can", "--can-protocol", "ethercat"], USAGE, "unknown CAN protocol")
case("hal-can-switch-interval", ["hal", "--backend", "can", "--can-switch-interval", "-1"], USAGE, "must be > 0")
case("hal-backend-arg-form", ["hal", "--backend-arg", "novalue"], USAGE, "KEY=VALUE")
case("hal-can-protocol-option-form", ["hal", "--backend", "can", "--can-protocol-option", "x"], USAGE, "KEY=VALUE")
case("hal-old-can-flag", ["hal", "--backend", "can", "--interface", "socketcan"], USAGE, "did you mean --can-interface")
# -- vision
case("vision-intrinsics-missing", ["vision", "--intrinsics", "missing-intr.json"], RUNTIME, "missing-intr.json")
case("vision-intrinsics-bad", ["vision", "--intrinsics", "{intr_bad}"], RUNTIME, "intrinsics")
case("vision-intrinsics-png", ["vision", "--intrinsics", "{png}"], RUNTIME, "JSON")
case("vision-intrinsics-fifo", ["vision", "--intrinsics", "{fifo}"], RUNTIME, "not a regular file")
case("vision-desired-missing", ["vision", "--desired", "missing.json"], RUNTIME, "missing.json")
case("vision-desired-nan", ["vision", "--desired", "{nan}"], RUNTIME, "finite")
case("vision-depth-mode", ["vision", "--depth-mode", "sonar"], USAGE, "invalid choice")
case("vision-connect-garbage", ["vision", "--connect", "garbage"], USAGE, "garbage")
case("vision-sim-arm", ["vision", "--robot-model", "nosuchrobot"], USAGE, "nosuchrobot")
case("vision-teach-timeout", ["vision", "--teach", "x.json", "--teach-timeout", "0"], USAGE, "must be > 0")
case("vision-teach-into-missing-folder", ["vision", "--teach", "no/such/x.json"], RUNTIME, "does not exist")
case("vision-teach-is-a-folder", ["vision", "--teach", "{dir}"], RUNTIME, "folder")
# -- camera
case("camera-no-source", ["camera"], USAGE, "source")
case("camera-missing-folder", ["camera", "/nonexistent/images"], RUNTIME, "image source", proc=True)
case("camera-rate-negative", ["camera", "{folder}", "--rate", "-1"], USAGE, "must be > 0")
case("camera-encoding", ["camera", "{folder}", "--encoding", "webp"], USAGE, "invalid choice")
case("camera-jpeg-quality", ["camera", "{folder}", "--jpeg-quality", "0"], USAGE, "1..100")
case("camera-width", ["camera", "{folder}", "--width", "-640"], USAGE, "width")
case("camera-config-missing", ["camera", "{folder}", "--config", "nope.json5"], RUNTIME, "nope.json5")
# -- status
case("status-wait-0", ["status", "--wait", "0"], USAGE, "must be > 0")
case("status-wait-nan", ["status", "--wait", "nan"], USAGE, "finite")
case("status-connect-garbage", ["status", "--connect", "garbage"], USAGE, "garbage")
case("status-config-missing", ["status", "--config", "nope.json5"], RUNTIME, "nope.json5")
case("status-expect-typo", ["status", "--expect", "hal", "--expect", "visoin", "--connect", "tcp/127.0.0.1:{free}", "--wait", "0.3"], RUNTIME, "no vservo program alive", proc=True)
case("status-wrong-robot", ["status", "--robot", "nosuch", "--connect", "tcp/127.0.0.1:{free}", "--wait", "0.3"], RUNTIME, "no vservo program alive for robot 'nosuch'", proc=True)
case("status-tls-endpoint-without-tls", ["status", "--connect", "tls/127.0.0.1:7447"], USAGE, "--tls")
case("status-interrupted", ["status", "--connect", "tcp/127.0.0.1:{free}", "--wait", "30"], INTERRUPTED, None, interrupt=2.5)
case("demo-interrupted-while-starting", ["demo", "--run-dir", "run", "--no-figures"], INTERRUPTED, None, interrupt=1.5)
# -- certs
case("certs-out-is-a-file", ["certs", "--output", "{file}"], RUNTIME, "not a folder")
case("certs-out-missing-parent", ["certs", "--output", "no/such/certs"], RUNTIME, "does not exist")
case("certs-robot-name", ["certs", "--output", "certs-x", "--robot", "a b"], USAGE, "not a valid name")
case("certs-identity", ["certs", "--output", "certs-y", "--identity", "x/y"], USAGE, "identity")
case("certs-host-empty", ["certs", "--output", "certs-z", "--hostname", ""], USAGE, "host name")
case("certs-host-spaces", ["certs", "--output", "certs-z", "--hostname", "my robot"], USAGE, "host name")
case("certs-host-bad-ip", ["certs", "--output", "certs-z", "--hostname", "300.1.1.1"], USAGE, "300.1.1.1")
# -- router
case("router-public-no-tls", ["router", "--listen", "tcp/0.0.0.0:7447"], USAGE, "--insecure")
case("router-port-in-use", ["router", "--listen", "tcp/127.0.0.1:{busy}"], RUNTIME, "in use", proc=True)
case("router-connect-garbage", ["router", "--connect", "garbage"], USAGE, "garbage")
case("router-mode", ["router", "--mode", "client"], USAGE, "router")
# -- demo
case("demo-timeout-text", ["demo", "--timeout", "soon"], USAGE, "not a number")
case("demo-timeout-negative", ["demo", "--timeout", "-1"], USAGE, "must be > 0")
case("demo-tolerance-nan", ["demo", "--tolerance", "nan"], USAGE, "finite")
case("demo-gain-0", ["demo", "--gain", "0"], USAGE, "must be > 0")
case("demo-rate-0", ["demo", "--rate", "0"], USAGE, "must be > 0")
case("demo-hal-port", ["demo", "--hal-port", "99999"], USAGE, "0..65535")
case("demo-viz-port", ["demo", "--viz-port", "-1"], USAGE, "0..65535")
case("demo-image-rate-negative", ["demo", "--image-rate", "-5"], USAGE, ">= 0")
case("demo-robot-name", ["demo", "--robot", "a/b"], USAGE, "not a valid name")
case("demo-scenario", ["demo", "--scenario", "moon"], USAGE, "invalid choice")
case("demo-camera", ["demo", "--camera", "fisheye"], USAGE, "invalid choice")
case("demo-can-rate", ["demo", "--backend", "can", "--can-rate", "0"], USAGE, "must be > 0")
case("demo-can-port", ["demo", "--backend", "can", "--can-port", "70000"], USAGE, "0..65535")
case("demo-unknown-option", ["demo", "--fast"], USAGE, "unrecognized arguments")
case("demo-flag-typo", ["demo", "--viz-prot", "0"], USAGE, "did you mean --viz-port")
case("demo-run-dir-is-a-file", ["demo", "--run-dir", "{file}"], RUNTIME, "not a folder")
case("demo-run-dir-missing-parent", ["demo", "--run-dir", "no/such/run"], RUNTIME, "does not exist")
case("demo-hal-port-in-use", ["demo", "--hal-port", "{busy}"], RUNTIME, "in use")
case("demo-viz-port-in-use", ["demo", "--viz", "--viz-port", "{busy}"], RUNTIME, "in use")
case("demo-can-port-in-use", ["demo", "--backend", "can", "--can-port", "{busy}"], RUNTIME, "in use")
case("demo-same-ports", ["demo", "--viz", "--hal-port", "{free}", "--viz-port", "{free}"], USAGE, "same port")
# -- teach
case("teach-no-goal", ["teach", "-o", "x.json"], USAGE, "--image --pose")
case("teach-no-output", ["teach", *POSE], USAGE, "--output")
case("teach-pose-short", ["teach", "--fovy", "45", "--pose", "0", "0", "0.6", "-o", "x.json"], USAGE, "expected 6 arguments")
case("teach-pose-nan", ["teach", "--fovy", "45", "--pose", "0", "0", "nan", "20", "0", "0", "-o", "x.json"], USAGE, "finite")
case("teach-pose-behind", ["teach", "--fovy", "45", "--pose", "0", "0", "-0.6", "0", "0", "0", "-o", "x.json"], RUNTIME, "behind")
case("teach-fovy-negative", ["teach", "--fovy", "-45", *POSE[2:], "-o", "x.json"], USAGE, "(0, 180)")
case("teach-size", ["teach", "--fovy", "45", "--size", "big", *POSE[2:], "-o", "x.json"], USAGE, "WIDTHxHEIGHT")
case("teach-target-width", ["teach", *POSE, "--target-width", "-0.2", "-o", "x.json"], USAGE, "must be > 0")
case("teach-threshold", ["teach", "--fovy", "45", "--threshold", "magic", "--image", "{png}", "-o", "x.json"], USAGE, "grey level")
case("teach-threshold-range", ["teach", "--fovy", "45", "--threshold", "300", "--image", "{png}", "-o", "x.json"], USAGE, "grey level")
case("teach-max-condition", ["teach", *POSE, "--max-condition", "0", "-o", "x.json"], USAGE, "must be > 0")
case("teach-image-missing", ["teach", "--fovy", "45", "--image", "missing.png", "-o", "x.json"], RUNTIME, "missing.png")
case("teach-image-not-an-image", ["teach", "--fovy", "45", "--image", "{notmcap}", "-o", "x.json"], RUNTIME, "cannot read image")
case("teach-intrinsics-missing", ["teach", "--intrinsics", "missing-intr.json", "--image", "{png}", "-o", "x.json"], RUNTIME, "missing-intr.json")
case("teach-intrinsics-is-the-image", ["teach", "--intrinsics", "{png}", "--image", "{png}", "-o", "x.json"], RUNTIME, "JSON")
case("teach-intrinsics-fifo", ["teach", "--intrinsics", "{fifo}", "--image", "{png}", "-o", "x.json"], RUNTIME, "not a regular file")
case("teach-no-camera", ["teach", *POSE[2:], "-o", "x.json"], USAGE, "--fovy")
case("teach-output-unwritable", ["teach", *POSE, "-o", "/proc/x.json"], RUNTIME, "cannot write")
case("teach-output-missing-folder", ["teach", *POSE, "-o", "no/such/x.json"], RUNTIME, "does not exist")
case("teach-output-is-a-folder", ["teach", *POSE, "-o", "{dir}"], RUNTIME, "folder")
case("teach-depth-prior-no-depth", ["teach", "--fovy", "45", "--image", "{png}", "--depth-mode", "prior", "-o", "x.json"], USAGE, "--depth")
# -- calibrate (issue 24: a refusal of calibrate is exit 2, a file it cannot write exit 1)
CAL_INTR = ["calibrate", "intrinsics"]
case("calibrate-no-what", ["calibrate"], USAGE, "WHAT")
case("calibrate-what-typo", ["calibrate", "intrinsic"], USAGE, "did you mean intrinsics")
case("calibrate-intrinsics-no-source", [*CAL_INTR, "-o", "x.json"], USAGE, "--images")
case("calibrate-intrinsics-two-sources", [*CAL_INTR, "--images", "{folder}", "--simulate", "-o", "x.json"], USAGE, "not allowed with")
case("calibrate-intrinsics-images-missing", [*CAL_INTR, "--images", "missing-dir", "-o", "x.json"], USAGE, "no such file")
case("calibrate-intrinsics-no-output", [*CAL_INTR, "--images", "{folder}"], USAGE, "say where to write")
case("calibrate-intrinsics-size-garbage", [*CAL_INTR, "--simulate", "--size", "big", "-o", "x.json"], USAGE, "WIDTHxHEIGHT")
case("calibrate-intrinsics-seed-negative", [*CAL_INTR, "--simulate", "--seed", "-1", "-o", "x.json"], USAGE, ">= 0")
case("calibrate-intrinsics-model-unknown", [*CAL_INTR, "--simulate", "--robot-model", "nosuchrobot", "-o", "x.json"], USAGE, "nosuchrobot")
case("calibrate-mount-no-output", ["calibrate", "mount"], USAGE, "--output")
case("calibrate-mount-model-file-missing", ["calibrate", "mount", "--robot-model", "missing.urdf", "-o", "m.json"], USAGE, "no such file")
case("calibrate-mount-old-model-spelling", ["calibrate", "mount", "--model", "ur5e", "-o", "m.json"], USAGE, "unrecognized")
case("calibrate-mount-output-missing-folder", ["calibrate", "mount", "-o", "no/such/m.json"], RUNTIME, "cannot write")
case("calibrate-convert-png", ["calibrate", "convert", "{png}", "x.json"], USAGE, "JSON")
case("calibrate-convert-missing", ["calibrate", "convert", "missing.yaml", "x.json"], USAGE, "no such file")
case("calibrate-board-dpi-too-low", ["calibrate", "board", "--dpi", "10", "-o", "b.png"], USAGE, "--dpi")
case("calibrate-hand-eye-no-intrinsics", ["calibrate", "hand-eye", "--live"], USAGE, "--intrinsics")
case("calibrate-hand-eye-cell-live", ["calibrate", "hand-eye", "--live", "--intrinsics", "{intr_bad}", "--cell", "ur5e"], USAGE, "only with --simulate")
case("calibrate-hand-eye-intrinsics-png", ["calibrate", "hand-eye", "--simulate", "--intrinsics", "{png}"], USAGE, "JSON")
# -- viz
case("viz-port-range", ["viz", "--port", "99999"], USAGE, "0..65535")
case("viz-port-text", ["viz", "--port", "http"], USAGE, "port number")
case("viz-port-in-use", ["viz", "--port", "{busy}", "--connect", "tcp/127.0.0.1:{free}"], RUNTIME, "in use")
case("viz-desired-corrupt", ["viz", "--desired", "{badjson}"], RUNTIME, "JSON")
case("viz-desired-missing", ["viz", "--desired", "missing.json"], RUNTIME, "missing.json")
case("viz-intrinsics-png", ["viz", "--intrinsics", "{png}"], RUNTIME, "JSON")
case("viz-record-missing-folder", ["viz", "--record", "no/such/x.mcap"], RUNTIME, "does not exist")
case("viz-record-exists", ["viz", "--record", "{file}"], RUNTIME, "exists")
case("viz-record-is-a-folder", ["viz", "--record", "{dir}"], RUNTIME, "folder")
case("viz-image-rate-negative", ["viz", "--image-rate", "-1"], USAGE, ">= 0")
case("viz-rho-nan", ["viz", "--rho", "nan"], USAGE, "finite")
case("viz-rho-range", ["viz", "--rho", "0.7"], USAGE, "(0, 0.5)")
case("viz-duration-negative", ["viz", "--duration", "-1"], USAGE, ">= 0")
case("viz-logs-missing", ["viz", "--logs", "no/such/logs"], RUNTIME, "does not exist")
case("viz-model", ["viz", "--robot-model", "nosuchrobot"], USAGE, "nosuchrobot")
case("viz-write-layout-missing-folder", ["viz", "--write-layout", "no/such/layout.json"], RUNTIME, "does not exist")
case("viz-host-garbage", ["viz", "--host", "not a host"], USAGE, "host")
# -- replay
case("replay-no-path", ["replay"], USAGE, "path")
case("replay-missing", ["replay", "missing.mcap"], RUNTIME, "missing.mcap")
case("replay-not-mcap", ["replay", "{notmcap}"], RUNTIME, "not an MCAP file")
case("replay-unfinished", ["replay", "{truncated}"], RUNTIME, "unfinished")
case("replay-check-unfinished", ["replay", "--check", "{truncated}"], RUNTIME, "unfinished")
case("replay-topic-not-mcap", ["replay", "{notmcap}", "--topic", "/log"], RUNTIME, "not an MCAP file")
case("replay-run-dir-without-recording", ["replay", "{dir}"], RUNTIME, "messages.mcap")
case("replay-fifo", ["replay", "{fifo}"], RUNTIME, "not a regular file")
case("replay-speed-0", ["replay", "{truncated}", "--serve", "--speed", "0"], USAGE, "must be > 0")
case("replay-limit-negative", ["replay", "{truncated}", "--topic", "/log", "--limit", "-1"], USAGE, ">= 0")
case("replay-port-range", ["replay", "{truncated}", "--serve", "--port", "99999"], USAGE, "0..65535")
case("replay-port-in-use", ["replay", "{mcap}", "--serve", "--port", "{busy}"], RUNTIME, "in use")
# -- bench
case("bench-unknown-group", ["bench", "foo"], USAGE, "unknown group")
case("bench-output-is-a-folder", ["bench", "control", "--output", "{dir}"], RUNTIME, "folder")
case("bench-output-missing-folder", ["bench", "control", "--output", "no/such/x.json"], RUNTIME, "does not exist")
case("bench-unknown-option", ["bench", "--fast"], USAGE, "unrecognized")
# -- reproduce
case("reproduce-period-0", ["reproduce", "--period", "0"], USAGE, "must be > 0")
case("reproduce-period-nan", ["reproduce", "--period", "nan"], USAGE, "finite")
case("reproduce-camera-rate-0", ["reproduce", "--camera-rate", "0"], USAGE, "must be > 0")
case("reproduce-run-dir-is-a-file", ["reproduce", "--run-dir", "{file}"], RUNTIME, "not a folder")
case("reproduce-run-dir-missing-parent", ["reproduce", "--run-dir", "no/such/run"], RUNTIME, "does not exist")
case("reproduce-robot-model", ["reproduce", "--robot-model", "r2d2"], USAGE, "invalid choice")
case("reproduce-variant", ["reproduce", "--variant", "magic"], USAGE, "invalid choice")
case("reproduce-rules", ["reproduce", "--rules", "push,teleport"], USAGE, "teleport")
case("reproduce-sweep-0", ["reproduce", "--sweep", "0"], USAGE, "must be > 0")
case("reproduce-sweep-text", ["reproduce", "--sweep", "many"], USAGE, "integer")
case("reproduce-workers-0", ["reproduce", "--sweep", "2", "--workers", "0"], USAGE, "must be > 0")
case("reproduce-rotation-nan", ["reproduce", "--sweep", "2", "--rotation-deg", "nan"], USAGE, "finite")
case("reproduce-translation-negative", ["reproduce", "--sweep", "2", "--translation-m", "-1"], USAGE, ">= 0")
case("reproduce-sweep-both-features", ["reproduce", "--sweep", "2", "--features", "both"], USAGE, "one feature mode")
# -- can-monitor
case("can-monitor-counts-per-rad-0", ["can-monitor", "--counts-per-rad", "0"], USAGE, "must be > 0")
case("can-monitor-counts-per-rad-nan", ["can-monitor", "--counts-per-rad", "nan"], USAGE, "finite")
case("can-monitor-duration-negative", ["can-monitor", "--duration", "-1"], USAGE, "must be > 0")
case("can-monitor-summary-negative", ["can-monitor", "--summary", "-1"], USAGE, ">= 0")
case("can-monitor-count-0", ["can-monitor", "--count", "0"], USAGE, "must be > 0")
case("can-monitor-node-ids", ["can-monitor", "--node-ids", "1,2,x"], USAGE, "node id")
case("can-monitor-node-ids-range", ["can-monitor", "--node-ids", "0,200"], USAGE, "node id")
case("can-monitor-bitrate", ["can-monitor", "--can-bitrate", "fast"], USAGE, "integer")
case("can-monitor-protocol", ["can-monitor", "--can-protocol", "ethercat"], USAGE, "invalid choice")
case("can-monitor-no-interface", ["can-monitor", "--duration", "1"], RUNTIME, "no CAN interface")
case("can-monitor-unknown-interface", ["can-monitor", "--can-interface", "nosuchbus", "--can-channel", "x", "--duration", "1"], RUNTIME, "nosuchbus")
# -- can-bus
case("can-bus-port-range", ["can-bus", "--port", "70000"], USAGE, "0..65535")
case("can-bus-port-in-use", ["can-bus", "--port", "{busy}"], RUNTIME, "in use", proc=True)
case("can-bus-host-garbage", ["can-bus", "--host", "not a host"], USAGE, "host name")
case("can-bus-bitrate", ["can-bus", "--can-bitrate", "-1"], USAGE, "must be > 0")
# -- emulate-arm
case("emulate-arm-rate-0", ["emulate-arm", "--rate", "0"], USAGE, "must be > 0")
case("emulate-arm-protocol", ["emulate-arm", "--can-protocol", "ethercat"], USAGE, "invalid choice")
case("emulate-arm-node-ids", ["emulate-arm", "--node-ids", "1,1,2"], USAGE, "node id")
case("emulate-arm-q-start-nan", ["emulate-arm", "--q-start", "nan"], USAGE, "finite")
case("emulate-arm-status-negative", ["emulate-arm", "--status", "-1"], USAGE, ">= 0")
case("emulate-arm-camera-mode", ["emulate-arm", "--camera", "fisheye"], USAGE, "invalid choice")
case("emulate-arm-model", ["emulate-arm", "--robot-model", "nosuchrobot", "--can-interface", "virtual", "--can-channel", "x"], USAGE, "nosuchrobot", proc=True)
case("emulate-arm-no-interface", ["emulate-arm", "--duration", "1"], RUNTIME, "CAN interface", proc=True)
# -- doctor
case("doctor-unknown-option", ["doctor", "--fix"], USAGE, "unrecognized")


def _ids(cases):
    return [c.name for c in cases]


# ---------------------------------------------------------------------------------- fixtures
@pytest.fixture(scope="module")
def files(tmp_path_factory):
    """The files the cases name ({placeholders}), outside the cases' scratch folders."""
    from sim.experiments.demo import teach_goal

    d = tmp_path_factory.mktemp("inputs")
    teach_goal([-1.5708, -1.5708, 1.5708, -1.5708, -1.5708, 0.0], "analytic", d)
    good = json.loads((d / "desired.json").read_text())
    (d / "nan.json").write_text(json.dumps(dict(good, s_star=[float("nan")] + good["s_star"][1:])))  # Python's json writes NaN
    (d / "bad.json").write_text("{not json")
    (d / "empty.json").write_text("")
    (d / "intr_bad.json").write_text(json.dumps({"width": 640, "height": 480, "fx": -5.0, "fy": 500.0, "cx": 320.0, "cy": 240.0}))
    (d / "afile").write_text("x")
    (d / "notes.txt").write_text("not a recording, not an image\n")
    (d / "bad.json5").write_text("{ mode: peer, listen: { endpoints: [ 42 ] } ")
    (d / "images").mkdir()
    (d / "adir").mkdir()
    os.mkfifo(d / "fifo")
    png = Path(__file__).resolve().parents[1] / "vision" / "samples" / "goal.png"
    _recording(d / "good.mcap")
    whole = (d / "good.mcap").read_bytes()
    (d / "truncated.mcap").write_bytes(whole[: len(whole) // 2])  # a recording still being written
    from hal.runtime.certs import generate

    generate(d / "tls")
    return {
        "desired": d / "desired.json", "nan": d / "nan.json", "badjson": d / "bad.json", "empty": d / "empty.json",
        "intr_bad": d / "intr_bad.json", "file": d / "afile", "folder": d / "images", "dir": d / "adir",
        "tls": d / "tls", "badcfg": d / "bad.json5", "fifo": d / "fifo", "png": png, "notmcap": d / "notes.txt",
        "mcap": d / "good.mcap", "truncated": d / "truncated.mcap",
    }  # fmt: skip


def _recording(path: Path) -> None:
    """A small finished recording (the live view's channels, a few messages)."""
    import foxglove

    from sim.experiments.foxglove_view import open_recording

    ctx = foxglove.Context()
    writer = open_recording(path, ctx)
    channel = foxglove.Channel("/probe", message_encoding="json", context=ctx)
    for k in range(200):
        channel.log(json.dumps({"k": k, "pad": "x" * 200}).encode(), log_time=1_000_000_000 + k * 10_000_000)
    writer.close()


@pytest.fixture(scope="module")
def busy_port():
    """A TCP port on 127.0.0.1 that something else listens on (another demo, say)."""
    s = socket.socket(socket.AF_INET, socket.SOCK_STREAM)
    s.bind(("127.0.0.1", 0))
    s.listen(1)
    yield s.getsockname()[1]
    s.close()


def _argv(c: Case, files: dict, busy: int) -> list[str]:
    values = {k: str(v) for k, v in files.items()}
    values.update(busy=str(busy), free=str(free_tcp_port()))
    return [a.format(**values) for a in c.argv]


def _tree(root: Path) -> set[str]:
    return {str(p.relative_to(root)) for p in root.rglob("*")}


def _run_in_process(argv: list[str], cwd: Path) -> tuple[int | None, str, str]:
    """:func:`hal.tools.cli.main` in ``cwd``; (status, stdout, stderr). A SIGALRM after
    :data:`HANG_S` ends a hang (status None). The signal handlers, the working folder and
    the root logger's handlers, their filters and its level are put back after."""
    from hal.tools.cli import main

    out, err = io.StringIO(), io.StringIO()
    handlers = {s: signal.getsignal(s) for s in (signal.SIGINT, signal.SIGTERM, signal.SIGUSR1)}
    import logging

    root_handlers = list(logging.getLogger().handlers)
    # setup_logging filters the root's handlers, pytest's own (caplog's, session-wide) among them
    handler_filters = {h: list(h.filters) for h in root_handlers}
    root_level = logging.getLogger().level  # and sets the root's level

    class Hang(BaseException):
        pass

    def on_alarm(*_):
        raise Hang

    previous_alarm = signal.signal(signal.SIGALRM, on_alarm)
    here = os.getcwd()
    os.chdir(cwd)
    runtime = os.environ.get("XDG_RUNTIME_DIR")
    os.environ["XDG_RUNTIME_DIR"] = str(cwd.parent)  # no demo of another test (or user session) is found
    signal.setitimer(signal.ITIMER_REAL, HANG_S)
    try:
        with contextlib.redirect_stdout(out), contextlib.redirect_stderr(err):
            try:
                code = main(argv)
            except SystemExit as exc:
                code = exc.code if isinstance(exc.code, int) else (1 if exc.code else 0)
                if isinstance(exc.code, str):
                    print(exc.code, file=sys.stderr)
            except Hang:
                code = None
            except Exception:  # noqa: BLE001 - what a user would see as a traceback
                import traceback

                traceback.print_exc()
                code = 1
    finally:
        signal.setitimer(signal.ITIMER_REAL, 0)
        signal.signal(signal.SIGALRM, previous_alarm)
        os.chdir(here)
        if runtime is None:
            os.environ.pop("XDG_RUNTIME_DIR", None)
        else:
            os.environ["XDG_RUNTIME_DIR"] = runtime
        for s, h in handlers.items():
            signal.signal(s, h)
        logging.getLogger().handlers[:] = root_handlers
        for h, filters in handler_filters.items():
            h.filters[:] = filters
        logging.getLogger().setLevel(root_level)
    return code, out.getvalue(), err.getvalue()


def _run_process(c: Case, argv: list[str], cwd: Path) -> tuple[int | None, str, str]:
    env = {**os.environ, "PYTHONUNBUFFERED": "1", "XDG_RUNTIME_DIR": str(cwd.parent / "runtime")}
    p = subprocess.Popen([sys.executable, "-m", "hal.tools.cli", *argv], cwd=cwd, env=env, stdin=subprocess.DEVNULL,
                         stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)  # fmt: skip
    deadline = time.monotonic() + HANG_S
    if c.interrupt is not None:
        time.sleep(c.interrupt)
        p.send_signal(signal.SIGINT)
        deadline = time.monotonic() + HANG_S
    try:
        out, err = p.communicate(timeout=max(0.1, deadline - time.monotonic()))
        return p.returncode, out, err
    except subprocess.TimeoutExpired:
        p.kill()
        out, err = p.communicate()
        return None, out, err


@pytest.fixture(scope="module")
def process_results(files, busy_port, tmp_path_factory):
    """Every process case, 3 at a time: name -> (status, stdout, stderr, folder before, after)."""
    root = tmp_path_factory.mktemp("proc")
    (root / "runtime").mkdir(mode=0o700)

    def one(c: Case):
        cwd = root / c.name
        cwd.mkdir()
        before = _tree(cwd)
        code, out, err = _run_process(c, _argv(c, files, busy_port), cwd)
        return c.name, (code, out, err, before, _tree(cwd))

    with ThreadPoolExecutor(max_workers=3) as pool:
        return dict(pool.map(one, [c for c in CASES if c.proc]))


# ------------------------------------------------------------------------------------- tests
def _check(c: Case, code, out: str, err: str, before: set, after: set) -> None:
    text = out + err
    assert code is not None, f"{c.name}: still running after {HANG_S:g} s: {text[-2000:]}"
    assert "Traceback" not in text, text
    assert code != 0, f"{c.name}: exit 0 on a mistake\n{text}"
    assert code == c.status, f"{c.name}: exit {code}, expected {c.status}\n{text}"
    left = after - before
    if c.interrupt is not None:  # a run stopped by Ctrl-C keeps what it made where it was told to (a run directory)
        left = {p for p in left if Path(p).parts[0] not in c.argv}
    assert not left, f"{c.name}: left {sorted(left)} behind"
    if c.expect is None:
        return
    lines = [line for line in err.splitlines() if line.strip() and "deprecated" not in line]
    assert lines, f"{c.name}: nothing on stderr\n{out}"
    # logs may come before a runtime failure; the failure itself is the last line, and one
    assert c.expect in lines[-1], f"{c.name}: the last line does not say {c.expect!r}\n{err}"
    assert lines[-1].startswith("vservo"), f"{c.name}: the error line does not name the program\n{err}"
    if c.status == USAGE:
        assert len(lines) == 1, f"{c.name}: more than one line\n{err}"


def test_the_table_covers_every_program_with_at_least_150_mistakes():
    from hal.tools.cli import SUBCOMMANDS

    assert len(CASES) >= 150
    assert len({c.name for c in CASES}) == len(CASES)
    assert {c.argv[0] for c in CASES if c.argv} >= set(SUBCOMMANDS)


IN_PROCESS = [c for c in CASES if not c.proc]
PROCESSES = [c for c in CASES if c.proc]


@pytest.mark.parametrize("c", IN_PROCESS, ids=_ids(IN_PROCESS))
def test_mistake_found_at_the_edge(c: Case, files, busy_port, tmp_path):
    cwd = tmp_path / "cwd"
    cwd.mkdir()
    before = _tree(cwd)
    code, out, err = _run_in_process(_argv(c, files, busy_port), cwd)
    _check(c, code, out, err, before, _tree(cwd))


@pytest.mark.multiproc
@pytest.mark.parametrize("c", PROCESSES, ids=_ids(PROCESSES))
def test_mistake_of_a_running_program(c: Case, process_results):
    _check(c, *process_results[c.name])


@pytest.mark.multiproc
def test_programs_waiting_for_a_peer_say_so(tmp_path):
    """A controller with no HAL, a vision with no camera: each says what it waits for, on
    which key, after 5 s (and still stops cleanly)."""
    from hal.runtime.processes import Program
    from sim.experiments.demo import teach_goal

    teach_goal([-1.5708, -1.5708, 1.5708, -1.5708, -1.5708, 0.0], "analytic", tmp_path)
    nowhere = f"tcp/127.0.0.1:{free_tcp_port()}"  # nobody listens there
    common = ["--robot", "lonely", "--connect", nowhere]
    ctl = Program("controller", ["controller", "--desired", str(tmp_path / "desired.json"), *common], tmp_path)
    vis = Program("vision", ["vision", *common], tmp_path)
    expected = {
        ctl: "waiting for the HAL: no joint state on vservo/lonely/hal/state for 5 s",
        vis: "waiting for the camera: no frame on vservo/lonely/camera/image or vservo/lonely/camera/dots for 5 s",
    }
    try:
        deadline = time.monotonic() + 60
        while time.monotonic() < deadline and not all(text in p.log_path.read_text() for p, text in expected.items()):
            time.sleep(0.2)
        for p, text in expected.items():
            assert text in p.log_path.read_text(), p.log_tail()
        assert "waiting for vision: no feature set on vservo/lonely/vision/features" in ctl.log_path.read_text()
    finally:
        codes = [ctl.stop(), vis.stop()]
    assert codes == [0, 0]


#: programs that run until stopped: Ctrl-C is how a user ends them, a clean stop (status 0)
SERVERS = {
    "controller": ["controller", "--desired", D, "--connect", "tcp/127.0.0.1:{free}"],
    "router": ["router", "--listen", "tcp/127.0.0.1:{free}"],
    "viz": ["viz", "--port", "0", "--connect", "tcp/127.0.0.1:{free}"],
    "can-bus": ["can-bus", "--port", "0"],
    "hal": ["hal", "--camera", "none", "--listen", "tcp/127.0.0.1:{free}"],
    "vision": ["vision", "--connect", "tcp/127.0.0.1:{free}"],
    "replay-serve": ["replay", "{mcap}", "--serve", "--port", "0", "--loop"],
}


@pytest.mark.multiproc
@pytest.mark.parametrize("program", sorted(SERVERS))
def test_ctrl_c_stops_a_server_cleanly(program, files, busy_port, tmp_path):
    c = Case(f"{program}-ctrl-c", tuple(SERVERS[program]), 0, None, proc=True, interrupt=3.0)
    code, out, err = _run_process(c, _argv(c, files, busy_port), tmp_path)
    assert code == 0, f"{program}: exit {code}\n{out}{err}"
    assert "Traceback" not in out + err, out + err


def test_old_spellings_still_work_and_say_so(capsys):
    """Each renamed option's old spelling parses to the same value, with one warning line."""
    import argparse
    import importlib

    from hal.tools.cli import SUBCOMMANDS

    cases = [
        ("hal", ["--model", "afma6"], "robot_model", "afma6", "--robot-model"),
        ("vision", ["--sim-arm", "afma6"], "robot_model", "afma6", "--robot-model"),
        ("reproduce", ["--robot", "ur5e"], "robot", "ur5e", "--robot-model"),
        ("demo", ["--port", "7000"], "hal_port", 7000, "--hal-port"),
        ("can-monitor", ["--interface", "virtual"], "can_interface", "virtual", "--can-interface"),
        ("can-monitor", ["--protocol", "piper"], "can_protocol", "piper", "--can-protocol"),
        ("emulate-arm", ["--channel", "x"], "can_channel", "x", "--can-channel"),
        ("can-bus", ["--bitrate", "500000"], "can_bitrate", 500000, "--can-bitrate"),
        ("certs", ["--out", "c"], "output", Path("c"), "--output"),
        ("certs", ["--host", "robot.lan"], "hostname", ["robot.lan"], "--hostname"),
    ]
    for program, argv, dest, value, new in cases:
        parser = argparse.ArgumentParser(prog=f"vservo {program}")
        importlib.import_module(SUBCOMMANDS[program][0]).add_arguments(parser)
        assert getattr(parser.parse_args(argv), dest) == value, (program, argv)
        err = capsys.readouterr().err
        assert f"vservo {program}: warning: {argv[0]} is deprecated, use {new}" in err, err
        assert not re.search(rf"{re.escape(argv[0])}(?![-\w])", parser.format_usage()), (program, argv[0])  # hidden from the usage
