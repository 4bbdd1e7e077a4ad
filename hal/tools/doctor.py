"""``vservo doctor``: check that this machine can run vservo, piece by piece.

Each check prints ``ok`` with what it found, or ``FAIL`` with what is wrong and
how to fix it.  The exit code is 0 when every required check passes; offscreen
rendering is optional (the analytic camera works without GL), so its failure is
a warning that says which camera mode the programs will use.
"""

from __future__ import annotations

import argparse
import importlib
import json
import os
import subprocess
import sys
import time
from dataclasses import asdict

from hal.tools.checks import CheckResult

MIN_PYTHON = (3, 11)

#: (distribution name, import name) of every runtime dependency
DEPENDENCIES: tuple[tuple[str, str], ...] = (
    ("eclipse-zenoh", "zenoh"),
    ("numpy", "numpy"),
    ("pin", "pinocchio"),
    ("python-can", "can"),
    ("opencv-python-headless", "cv2"),
    ("mujoco", "mujoco"),
    ("ruckig", "ruckig"),
    ("canopen", "canopen"),
    ("matplotlib", "matplotlib"),
)

GL_PACKAGES = "libegl1 libgl1-mesa-dri libegl-mesa0"


def check_python() -> CheckResult:
    found = ".".join(map(str, sys.version_info[:3]))
    ok = sys.version_info[:2] >= MIN_PYTHON
    return CheckResult(
        "python",
        ok,
        f"Python {found}",
        "" if ok else f"install Python >= {'.'.join(map(str, MIN_PYTHON))}",
    )


def check_dependency(distribution: str, import_name: str) -> CheckResult:
    try:
        module = importlib.import_module(import_name)
    except Exception as exc:  # ImportError, or a broken native extension
        return CheckResult(
            distribution,
            False,
            f"cannot import {import_name!r}: {type(exc).__name__}: {exc}",
            f"python3 -m pip install '{distribution}'  (or reinstall vservo: pip install -e .)",
        )
    version = getattr(module, "__version__", None)
    if version is None:
        from importlib.metadata import PackageNotFoundError
        from importlib.metadata import version as dist_version

        try:
            version = dist_version(distribution)
        except PackageNotFoundError:
            version = "unknown version"
    return CheckResult(distribution, True, f"{import_name} {version}")


#: the compiled modules of the tracked frames (vision/*.c, built by the install when a C compiler is there)
COMPILED_VISION = ("vision._window_moments", "vision._frame_math")


def compiled_vision() -> dict[str, bool]:
    """Whether the install built each of :data:`COMPILED_VISION` (``vservo bench vision`` and
    CI report it too)."""
    built = {}
    for name in COMPILED_VISION:
        try:
            importlib.import_module(name)
            built[name] = True
        except ImportError:
            built[name] = False
    return built


def check_compiled_vision() -> CheckResult:
    """The tracked frames' compiled code (the tracker's windows, the pose, the features):
    optional, their portable paths (OpenCV calls, cv2.solvePnP, numpy) then compute the same
    numbers, slower."""
    missing = [name for name, built in compiled_vision().items() if not built]
    if not missing:
        return CheckResult("compiled vision", True, f"{', '.join(COMPILED_VISION)} built", required=False)
    return CheckResult("compiled vision", False, f"{', '.join(missing)} not built: tracked frames run the portable "
                       "path, cv2.solvePnP and numpy (the same numbers, slower)",
                       "sudo apt-get install -y gcc libc6-dev python3-dev, then reinstall: python3 -m pip install -e .",
                       required=False)


_RENDER_PROBE = """
import mujoco
xml = ('<mujoco><worldbody><light pos="0 0 2"/><geom type="sphere" size=".1"/>'
       '<camera name="c" pos="0 0 1"/></worldbody></mujoco>')
m = mujoco.MjModel.from_xml_string(xml)
d = mujoco.MjData(m)
mujoco.mj_forward(m, d)
r = mujoco.Renderer(m, 48, 64)
r.update_scene(d, "c")
img = r.render()
assert img.shape == (48, 64, 3) and img.max() > 0, "blank image"
print("rendered", img.shape)
"""


def _render_probe(backend: str, timeout_s: float) -> tuple[bool, str]:
    """(renders, why not) with ``MUJOCO_GL=backend``, in a child process (MUJOCO_GL is
    read when mujoco is first imported)."""
    try:
        proc = subprocess.run([sys.executable, "-c", _RENDER_PROBE], env=dict(os.environ, MUJOCO_GL=backend),
                              capture_output=True, text=True, timeout=timeout_s)  # fmt: skip
    except subprocess.TimeoutExpired:
        return False, "timed out"
    return proc.returncode == 0, (proc.stderr.strip().splitlines() or ["no output"])[-1]


def check_offscreen_rendering(timeout_s: float = 60.0) -> CheckResult:
    """Render one small frame with the user's MUJOCO_GL (default egl); when another backend
    fails, try egl too: the fix is then the variable, not packages already installed."""
    backend = os.environ.get("MUJOCO_GL", "egl")
    ok, reason = _render_probe(backend, timeout_s)
    if ok:
        return CheckResult("offscreen rendering", True, f"MUJOCO_GL={backend}: MuJoCo renders offscreen; --camera rendered works", required=False)
    detail = f"MUJOCO_GL={backend}: cannot render ({reason}); --camera rendered fails, --camera auto gives 'analytic'"
    if backend != "egl" and _render_probe("egl", timeout_s)[0]:
        return CheckResult("offscreen rendering", False, detail, "MUJOCO_GL=egl renders here: unset MUJOCO_GL or export MUJOCO_GL=egl", required=False)
    return CheckResult("offscreen rendering", False, detail, f"sudo apt-get install -y {GL_PACKAGES}   (software Mesa; then MUJOCO_GL=egl)", required=False)


def check_zenoh_loopback(timeout_s: float = 5.0) -> CheckResult:
    """Open a peer session on loopback, multicast scouting off, and receive our own put."""
    try:
        import zenoh

        from hal.runtime.config import make_config

        conf = make_config()
        received: list[bytes] = []
        t0 = time.perf_counter()
        with zenoh.open(conf) as session:
            key = f"vservo/doctor/{os.getpid()}"
            sub = session.declare_subscriber(key, lambda sample: received.append(bytes(sample.payload.to_bytes())))
            session.put(key, b"ping")
            deadline = time.monotonic() + timeout_s
            while not received and time.monotonic() < deadline:
                time.sleep(0.005)
            sub.undeclare()
        elapsed_ms = (time.perf_counter() - t0) * 1e3
    except Exception as exc:
        return CheckResult(
            "zenoh on loopback",
            False,
            f"{type(exc).__name__}: {exc}",
            "check that eclipse-zenoh is installed and that TCP on 127.0.0.1 is allowed",
        )
    if received != [b"ping"]:
        return CheckResult(
            "zenoh on loopback",
            False,
            f"session opened but the message did not come back within {timeout_s} s",
            "check firewall rules for TCP on 127.0.0.1",
        )
    return CheckResult(
        "zenoh on loopback",
        True,
        f"peer session on tcp/127.0.0.1, multicast scouting off, put/subscribe round trip ({elapsed_ms:.0f} ms)",
    )


_SIM_CAMERA_PROBE = """
from hal.robot import available_robots
from sim.camera import camera_mode_report
from sim.gl import DEFAULT_CAMERA_MODE
mode, reason = camera_mode_report("rendered")
print(DEFAULT_CAMERA_MODE, "|", mode, "|", reason, "|", ",".join(available_robots()))
"""


def check_sim_camera(timeout_s: float = 60.0) -> CheckResult:
    """The camera mode the programs will really use: their default (``vservo demo``,
    ``hal``, ``reproduce`` without ``--camera``), and what ``--camera auto`` gives here (a
    child process with this environment); also lists the robot models found."""
    try:
        proc = subprocess.run(
            [sys.executable, "-c", _SIM_CAMERA_PROBE], capture_output=True, text=True, timeout=timeout_s
        )
    except subprocess.TimeoutExpired:
        return CheckResult("sim camera", False, "probe timed out", required=False)
    if proc.returncode != 0:
        last = (proc.stderr.strip().splitlines() or ["no output"])[-1]
        return CheckResult("sim camera", False, f"cannot load the simulator: {last}", "pip install -e .")
    default, auto, reason, robots = (part.strip() for part in proc.stdout.strip().splitlines()[-1].split("|"))
    return CheckResult(
        "sim camera",
        True,
        f"the programs use the {default!r} camera (demo, hal, reproduce without --camera); --camera auto gives {auto!r} here ({reason}); "
        f"robot models: {robots or 'none'}",
        required=True,
    )


def run_checks(render: bool = True) -> list[CheckResult]:
    # ``import mujoco`` loads the GL backend named by MUJOCO_GL and fails when it
    # cannot: the dependency check imports it without one (this process never
    # renders), and the rendering check tries the user's choice in a child.
    gl_backend = os.environ.pop("MUJOCO_GL", None)
    results = [check_python()]
    results += [check_dependency(dist, mod) for dist, mod in DEPENDENCIES]
    if all(r.ok for r in results if r.name in ("numpy", "opencv-python-headless")):
        results.append(check_compiled_vision())
    if gl_backend is not None:
        os.environ["MUJOCO_GL"] = gl_backend
    if render:
        results.append(check_offscreen_rendering())
        results.append(check_sim_camera())
    if all(r.ok for r in results if r.name == "eclipse-zenoh"):
        results.append(check_zenoh_loopback())
    return results


def add_arguments(parser: argparse.ArgumentParser) -> None:
    from hal.runtime.config import add_zenoh_arguments
    from hal.tools import doctor_cell

    parser.add_argument("--json", action="store_true", help="print the results as JSON")
    parser.add_argument("--no-render", action="store_true", help="skip the offscreen rendering check")
    parser.add_argument("--cell", action="store_true", help="check a deployed cell live instead: a running vservo hal and vision over Zenoh "
                        "(files, target, predicted image motion, limits, stop; hal/tools/doctor_cell.py)")
    doctor_cell.add_arguments(parser.add_argument_group("the cell (--cell)"))
    add_zenoh_arguments(parser)


def run(args: argparse.Namespace) -> int:
    if args.cell:
        from hal.tools import doctor_cell

        return doctor_cell.run(args)
    results = run_checks(render=not args.no_render)
    failed = [r for r in results if r.required and not r.ok]
    if args.json:
        print(json.dumps({"ok": not failed, "checks": [asdict(r) for r in results]}, indent=2))
    else:
        width = max(len(r.name) for r in results)
        for r in results:
            status = "ok  " if r.ok else ("FAIL" if r.required else "warn")
            print(f"{status}  {r.name:<{width}}  {r.detail}")
            if not r.ok and r.fix:
                print(f"{'':6}{'':<{width}}  fix: {r.fix}")
        print("all required checks passed" if not failed else f"{len(failed)} required check(s) failed")
    return 0 if not failed else 1
