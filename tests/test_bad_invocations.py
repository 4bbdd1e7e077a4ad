"""Every command-line mistake: one clear line, exit status 2 (usage) or 1 (runtime), never a
traceback. One table of bad invocations across the programs (issue 13), run as real
processes (``python -m hal.tools.cli ...``), a few at a time."""

from __future__ import annotations

import json
import os
import socket
import subprocess
import sys
from concurrent.futures import ThreadPoolExecutor

import pytest

from hal.runtime.processes import free_tcp_port

pytestmark = pytest.mark.multiproc

USAGE, RUNTIME = 2, 1
#: (id, argv, exit status, a piece of the one error line)
CASES: list[tuple[str, list[str], int, str]] = []


def case(name: str, argv: list[str], status: int, expect: str) -> None:
    CASES.append((name, argv, status, expect))


# placeholders filled by the fixture: {desired} {nan} {badjson} {intr_bad} {file} {busy} {folder} {tls} {badcfg}
# -- controller
case("controller-no-desired", ["controller"], USAGE, "--desired")
case("controller-missing-desired", ["controller", "--desired", "missing.json"], RUNTIME, "missing.json")
case("controller-nan-s-star", ["controller", "--desired", "{nan}"], RUNTIME, "finite")
case("controller-not-json", ["controller", "--desired", "{badjson}"], RUNTIME, "JSON")
case("controller-rate-0", ["controller", "--desired", "{desired}", "--rate", "0"], USAGE, "must be > 0")
case("controller-rate-negative", ["controller", "--desired", "{desired}", "--rate", "-5"], USAGE, "must be > 0")
case("controller-rate-text", ["controller", "--desired", "{desired}", "--rate", "fast"], USAGE, "not a number")
case("controller-rate-huge", ["controller", "--desired", "{desired}", "--rate", "1e9"], USAGE, "Hz")
case("controller-gain-0", ["controller", "--desired", "{desired}", "--gain", "0"], USAGE, "must be > 0")
case("controller-feature-timeout-negative", ["controller", "--desired", "{desired}", "--feature-timeout", "-1"], USAGE, "must be > 0")
case("controller-feature-timeout-nan", ["controller", "--desired", "{desired}", "--feature-timeout", "nan"], USAGE, "finite")
case("controller-variant", ["controller", "--desired", "{desired}", "--variant", "magic"], USAGE, "invalid choice")
case("controller-model", ["controller", "--desired", "{desired}", "--model", "nosuchrobot"], USAGE, "nosuchrobot")
case("controller-connect-garbage", ["controller", "--desired", "{desired}", "--connect", "garbage"], USAGE, "garbage")
case("controller-connect-bad-port", ["controller", "--desired", "{desired}", "--connect", "tcp/127.0.0.1:99999"], USAGE, "port")
case("controller-config-missing", ["controller", "--desired", "{desired}", "--config", "nope.json5"], RUNTIME, "nope.json5")
case("controller-config-invalid", ["controller", "--desired", "{desired}", "--config", "{badcfg}"], RUNTIME, "not valid")
case("controller-port-in-use", ["controller", "--desired", "{desired}", "--listen", "tcp/127.0.0.1:{busy}"], RUNTIME, "in use")
case("controller-listen-public-no-tls", ["controller", "--desired", "{desired}", "--listen", "tcp/0.0.0.0:0"], USAGE, "--insecure")
case("controller-robot-name", ["controller", "--desired", "{desired}", "--robot", "a/b"], USAGE, "not a valid name")
case("controller-tls-missing-dir", ["controller", "--desired", "{desired}", "--tls", "nocerts"], RUNTIME, "vservo certs")
case("controller-tls-tcp-endpoint", ["controller", "--desired", "{desired}", "--tls", "{tls}", "--connect", "tcp/127.0.0.1:7447"], USAGE, "tls/")
case("controller-nice", ["controller", "--desired", "{desired}", "--nice", "50"], USAGE, "-20..19")
case("controller-mode", ["controller", "--desired", "{desired}", "--mode", "router"], USAGE, "invalid choice")
# -- hal
case("hal-rate-negative", ["hal", "--rate", "-100"], USAGE, "must be > 0")
case("hal-rate-0", ["hal", "--rate", "0"], USAGE, "must be > 0")
case("hal-command-timeout-0", ["hal", "--command-timeout", "0"], USAGE, "must be > 0")
case("hal-decel-negative", ["hal", "--decel", "-1"], USAGE, "must be > 0")
case("hal-q-start-short", ["hal", "--q-start", "1", "2"], USAGE, "6 joints")
case("hal-q-start-outside", ["hal", "--q-start", "100", "0", "0", "0", "0", "0"], USAGE, "outside its range")
case("hal-q-start-nan", ["hal", "--q-start", "nan", "0", "0", "0", "0", "0"], USAGE, "finite")
case("hal-camera-rate-negative", ["hal", "--camera-rate", "-30"], USAGE, "must be > 0")
case("hal-camera-mode", ["hal", "--camera", "fisheye"], USAGE, "invalid choice")
case("hal-port-in-use", ["hal", "--camera", "none", "--listen", "tcp/127.0.0.1:{busy}"], RUNTIME, "in use")
case("hal-connect-garbage", ["hal", "--connect", "garbage"], USAGE, "garbage")
case("hal-config-missing", ["hal", "--config", "nope.json5"], RUNTIME, "nope.json5")
case("hal-listen-public-no-tls", ["hal", "--listen", "tcp/0.0.0.0:7447"], USAGE, "--insecure")
case("hal-backend-unknown", ["hal", "--backend", "warpdrive"], RUNTIME, "warpdrive")
case("hal-resume-backoff", ["hal", "--resume-backoff", "-2"], USAGE, "must be > 0")
# -- vision
case("vision-intrinsics-missing", ["vision", "--intrinsics", "missing-intr.json"], RUNTIME, "missing-intr.json")
case("vision-intrinsics-bad", ["vision", "--intrinsics", "{intr_bad}"], RUNTIME, "intrinsics")
case("vision-desired-missing", ["vision", "--desired", "missing.json"], RUNTIME, "missing.json")
case("vision-desired-nan", ["vision", "--desired", "{nan}"], RUNTIME, "finite")
case("vision-depth-mode", ["vision", "--depth-mode", "sonar"], USAGE, "invalid choice")
case("vision-connect-garbage", ["vision", "--connect", "garbage"], USAGE, "garbage")
case("vision-sim-arm", ["vision", "--sim-arm", "nosuchrobot"], USAGE, "nosuchrobot")
case("vision-teach-timeout", ["vision", "--teach", "x.json", "--teach-timeout", "0"], USAGE, "must be > 0")
# -- camera
case("camera-no-source", ["camera"], USAGE, "source")
case("camera-missing-folder", ["camera", "/nonexistent/images"], RUNTIME, "image source")
case("camera-rate-negative", ["camera", "{folder}", "--rate", "-1"], USAGE, "must be > 0")
case("camera-encoding", ["camera", "{folder}", "--encoding", "webp"], USAGE, "invalid choice")
case("camera-jpeg-quality", ["camera", "{folder}", "--jpeg-quality", "0"], USAGE, "1..100")
case("camera-config-missing", ["camera", "{folder}", "--config", "nope.json5"], RUNTIME, "nope.json5")
# -- status
case("status-wait-0", ["status", "--wait", "0"], USAGE, "must be > 0")
case("status-connect-garbage", ["status", "--connect", "garbage"], USAGE, "garbage")
case("status-config-missing", ["status", "--config", "nope.json5"], RUNTIME, "nope.json5")
# -- certs
case("certs-out-is-a-file", ["certs", "--out", "{file}"], RUNTIME, "not a directory")
case("certs-robot-name", ["certs", "--out", "certs-x", "--robot", "a b"], USAGE, "not a valid name")
case("certs-identity", ["certs", "--out", "certs-y", "--identity", "x/y"], USAGE, "identity")
# -- router
case("router-public-no-tls", ["router", "--listen", "tcp/0.0.0.0:7447"], USAGE, "--insecure")
case("router-port-in-use", ["router", "--listen", "tcp/127.0.0.1:{busy}"], RUNTIME, "in use")
case("router-connect-garbage", ["router", "--connect", "garbage"], USAGE, "garbage")
# -- demo
case("demo-timeout-text", ["demo", "--timeout", "soon"], USAGE, "not a number")
case("demo-timeout-negative", ["demo", "--timeout", "-1"], USAGE, "must be > 0")
case("demo-tolerance-nan", ["demo", "--tolerance", "nan"], USAGE, "finite")
case("demo-gain-0", ["demo", "--gain", "0"], USAGE, "must be > 0")
case("demo-rate-0", ["demo", "--rate", "0"], USAGE, "must be > 0")
case("demo-port", ["demo", "--port", "99999"], USAGE, "0..65535")
case("demo-viz-port", ["demo", "--viz-port", "-1"], USAGE, "0..65535")
case("demo-image-rate-negative", ["demo", "--image-rate", "-5"], USAGE, ">= 0")
case("demo-robot-name", ["demo", "--robot", "a/b"], USAGE, "not a valid name")
case("demo-scenario", ["demo", "--scenario", "moon"], USAGE, "invalid choice")
case("demo-camera", ["demo", "--camera", "fisheye"], USAGE, "invalid choice")
case("demo-can-rate", ["demo", "--backend", "can", "--can-rate", "0"], USAGE, "must be > 0")
case("demo-unknown-option", ["demo", "--fast"], USAGE, "unrecognized arguments")
case("demo-run-dir-is-a-file", ["demo", "--run-dir", "{file}"], RUNTIME, "File exists")
# -- teach
case("teach-no-goal", ["teach", "-o", "x.json"], USAGE, "--image --pose")
case("teach-no-output", ["teach", "--fovy", "45", "--pose", "0", "0", "0.6", "20", "0", "0"], USAGE, "--output")
case("teach-pose-short", ["teach", "--fovy", "45", "--pose", "0", "0", "0.6", "-o", "x.json"], USAGE, "expected 6 arguments")
case("teach-pose-nan", ["teach", "--fovy", "45", "--pose", "0", "0", "nan", "20", "0", "0", "-o", "x.json"], USAGE, "finite")
case("teach-fovy-negative", ["teach", "--fovy", "-45", "--pose", "0", "0", "0.6", "20", "0", "0", "-o", "x.json"], USAGE, "(0, 180)")
case("teach-size", ["teach", "--fovy", "45", "--size", "big", "--pose", "0", "0", "0.6", "20", "0", "0", "-o", "x.json"], USAGE, "WIDTHxHEIGHT")
case("teach-target-width", ["teach", "--fovy", "45", "--target-width", "-0.2", "--pose", "0", "0", "0.6", "20", "0", "0", "-o", "x.json"], USAGE, "must be > 0")
case("teach-threshold", ["teach", "--fovy", "45", "--threshold", "magic", "--image", "{file}", "-o", "x.json"], USAGE, "grey level")
case("teach-image-missing", ["teach", "--fovy", "45", "--image", "missing.png", "-o", "x.json"], RUNTIME, "missing.png")
case("teach-intrinsics-missing", ["teach", "--intrinsics", "missing-intr.json", "--image", "{file}", "-o", "x.json"], RUNTIME, "missing-intr.json")
case("teach-no-camera", ["teach", "--pose", "0", "0", "0.6", "20", "0", "0", "-o", "x.json"], USAGE, "--fovy")
case("teach-output-unwritable", ["teach", "--fovy", "45", "--pose", "0", "0", "0.6", "20", "0", "0", "-o", "/proc/x.json"], RUNTIME, "cannot write")
# -- the command itself
case("unknown-command", ["fly"], USAGE, "invalid choice")


@pytest.fixture(scope="module")
def results(tmp_path_factory):
    """Run every case (4 at a time) in a scratch directory; id -> (code, stdout, stderr)."""
    from sim.experiments.demo import teach_goal

    d = tmp_path_factory.mktemp("bad")
    teach_goal([-1.5708, -1.5708, 1.5708, -1.5708, -1.5708, 0.0], "analytic", d)
    good = json.loads((d / "desired.json").read_text())
    nan = dict(good, s_star=[float("nan")] + good["s_star"][1:])
    (d / "nan.json").write_text(json.dumps(nan))  # Python's json writes NaN, and reads it back
    (d / "bad.json").write_text("{not json")
    (d / "intr_bad.json").write_text(json.dumps({"width": 640, "height": 480, "fx": -5.0, "fy": 500.0, "cx": 320.0, "cy": 240.0}))
    (d / "afile").write_text("x")
    (d / "bad.json5").write_text("{ mode: peer, listen: { endpoints: [ 42 ] } ")
    (d / "images").mkdir()
    from hal.runtime.certs import generate

    generate(d / "tls")
    busy = socket.socket(socket.AF_INET, socket.SOCK_STREAM)
    busy.bind(("127.0.0.1", free_tcp_port()))
    busy.listen(1)
    values = {
        "desired": str(d / "desired.json"), "nan": str(d / "nan.json"), "badjson": str(d / "bad.json"),
        "intr_bad": str(d / "intr_bad.json"), "file": str(d / "afile"), "busy": str(busy.getsockname()[1]),
        "folder": str(d / "images"), "tls": str(d / "tls"), "badcfg": str(d / "bad.json5"),
    }  # fmt: skip
    env = {**os.environ, "PYTHONUNBUFFERED": "1"}

    def run(item):
        name, argv, _status, _expect = item
        argv = [a.format(**values) for a in argv]
        try:
            p = subprocess.run([sys.executable, "-m", "hal.tools.cli", *argv], capture_output=True, text=True, timeout=120, cwd=d, env=env, stdin=subprocess.DEVNULL)
            return name, (p.returncode, p.stdout, p.stderr)
        except subprocess.TimeoutExpired as exc:
            return name, (None, str(exc.stdout), str(exc.stderr))

    try:
        with ThreadPoolExecutor(max_workers=4) as pool:
            out = dict(pool.map(run, CASES))
    finally:
        busy.close()
    return out


def test_the_table_has_at_least_40_bad_invocations_across_the_programs():
    assert len(CASES) >= 40
    assert len({c[0] for c in CASES}) == len(CASES)
    programs = {c[1][0] for c in CASES}
    assert {"controller", "hal", "vision", "camera", "status", "certs", "router", "demo", "teach"} <= programs


@pytest.mark.parametrize("name,argv,status,expect", CASES, ids=[c[0] for c in CASES])
def test_bad_invocation_gives_one_clear_line_and_the_right_status(results, name, argv, status, expect):
    code, out, err = results[name]
    text = out + err
    assert code is not None, f"{name} did not exit within 120 s: {text[-2000:]}"
    assert "Traceback" not in text, text
    assert code == status, f"{name}: exit {code}, expected {status}\n{text}"
    errors = [line for line in err.splitlines() if "error" in line.lower() or line.startswith("vservo ")]
    assert errors, f"{name}: no error line on stderr\n{err}"
    assert any(expect in line for line in errors), f"{name}: no line with {expect!r}\n{err}"
    lines = [line for line in err.splitlines() if line.strip()]
    if status == USAGE and argv[0] != "fly":  # the top-level parser's own error: usage block + line
        assert len(lines) == 1, f"{name}: more than one line\n{err}"
    else:  # logs may come before a runtime failure; the failure itself is one line, no stack
        assert not any(line.startswith("  File ") for line in lines), err


def test_programs_waiting_for_a_peer_say_so(tmp_path):
    """A controller with no HAL, a vision with no camera: each says what it waits for, on
    which key, after 5 s (and still stops cleanly)."""
    import time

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
