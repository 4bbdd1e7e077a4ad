"""The layers of the code (README "Layout"): import-linter's contracts, and what importing a
core loads at run time (lazy imports included)."""

from __future__ import annotations

import json
import shutil
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
HEAVY = ("mujoco", "cv2", "matplotlib", "zenoh")


def loaded_after_import(module: str, then: str = "") -> list[str]:
    """The heavy libraries present in sys.modules after ``import module`` (and ``then``) in a
    fresh interpreter."""
    code = f"import sys, json, {module}\n{then}\nprint(json.dumps([m for m in {HEAVY!r} if m in sys.modules]))"
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True, cwd=ROOT)
    return json.loads(out.stdout.strip().splitlines()[-1])


@pytest.mark.parametrize(
    "module, then",
    [
        ("hal.can.driver", ""),
        ("hal.can.driver", "from hal.robot import RobotModel; RobotModel.load('ur5e')"),
        ("controller.servo", ""),
        ("hal.arm.limits", ""),
    ],
)
def test_importing_a_core_loads_no_simulator_camera_plotting_or_transport(module, then):
    assert loaded_after_import(module, then) == []


def test_a_can_arm_with_its_robot_model_is_built_without_mujoco():
    then = (
        "from hal.arm.backends import backend_class\n"
        "cls = backend_class('can')\n"
        "assert cls.__module__ == 'hal.can.driver'"
    )
    assert "mujoco" not in loaded_after_import("hal.arm.backends", then)


def test_import_contracts_hold():
    exe = shutil.which("lint-imports") or str(Path(sys.executable).with_name("lint-imports"))
    if not Path(exe).exists():
        pytest.skip("import-linter is not installed (pip install -e '.[test]')")
    out = subprocess.run([exe], capture_output=True, text=True, cwd=ROOT)
    assert out.returncode == 0, out.stdout + out.stderr
    assert "broken" not in out.stdout.lower().split("contracts:")[-1].split(",")[0]


def test_the_runtime_decodes_every_declared_message_module():
    """Messages register themselves; the runtime finds them through the entry points,
    without naming any vservo package."""
    code = (
        "from hal.runtime.codec import registered_schemas\n"
        "import json; print(json.dumps(sorted(registered_schemas())))"
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True, cwd=ROOT)
    schemas = json.loads(out.stdout)
    for name in ("vservo.hal.JointState", "vservo.controller.ControllerStatus", "vservo.vision.FeatureSet", "vservo.node.Health"):
        assert name in schemas
