"""--robot-model PATH: the user's own robot file outside the package, MJCF or URDF (hal/robot.py).

The URDF here is written from sim/models/ur5e.xml by a small converter (bodies -> links,
hinges -> revolute joints, sites -> fixed links), so the two readings of the same arm must give
the same kinematics, limits and camera mount."""

from __future__ import annotations

import shutil
import subprocess
import sys
import xml.etree.ElementTree as ET

import numpy as np
import pytest

from hal.errors import ModelError
from hal.mount import CameraMount
from hal.robot import MODELS_DIR, RobotModel, is_urdf

pin = pytest.importorskip("pinocchio")


def _origin(parent: ET.Element, element: ET.Element) -> None:
    quat = [float(v) for v in element.get("quat", "1 0 0 0").split()]
    rpy = pin.rpy.matrixToRpy(pin.Quaternion(*quat).normalized().matrix())
    ET.SubElement(parent, "origin", xyz=element.get("pos", "0 0 0"), rpy=" ".join(f"{v:.12g}" for v in rpy))


def mjcf_to_urdf(mjcf_path, urdf_path, *, with_vservo_limits: bool = True) -> None:
    """Write the URDF of a sim/models robot MJCF (primitive conventions of sim/models/README.md)."""
    mjcf = ET.parse(mjcf_path).getroot()
    numerics = {n.get("name"): n.get("data") for n in mjcf.iter("numeric")}
    velocity = [float(v) for v in numerics["vservo/velocity_limit"].split()]
    robot = ET.Element("robot", name="ur5e_urdf")
    ET.SubElement(robot, "link", name="world")
    joint_index = [0]

    def add(body: ET.Element, parent: str) -> None:
        name = body.get("name")
        ET.SubElement(robot, "link", name=name)
        hinge = body.find("joint")
        joint = ET.SubElement(robot, "joint", name=hinge.get("name") if hinge is not None else f"{name}_fixed",
                              type="revolute" if hinge is not None else "fixed")  # fmt: skip
        ET.SubElement(joint, "parent", link=parent)
        ET.SubElement(joint, "child", link=name)
        _origin(joint, body)
        if hinge is not None:
            lower, upper = hinge.get("range").split()
            ET.SubElement(joint, "axis", xyz=hinge.get("axis"))
            ET.SubElement(joint, "limit", lower=lower, upper=upper, effort="100", velocity=str(velocity[joint_index[0]]))
            joint_index[0] += 1
        for site in body.findall("site"):
            ET.SubElement(robot, "link", name=site.get("name"))
            fixed = ET.SubElement(robot, "joint", name=f"{site.get('name')}_joint", type="fixed")
            ET.SubElement(fixed, "parent", link=name)
            ET.SubElement(fixed, "child", link=site.get("name"))
            _origin(fixed, site)
        for child in body.findall("body"):
            add(child, name)

    add(mjcf.find("worldbody").find("body"), "world")
    if with_vservo_limits:
        limits = ET.SubElement(robot, "vservo")
        for key in ("vservo/acceleration_limit", "vservo/jerk_limit", "vservo/q_home"):
            ET.SubElement(limits, "numeric", name=key, data=numerics[key])
    ET.ElementTree(robot).write(urdf_path)


@pytest.fixture(scope="module")
def urdf_file(tmp_path_factory):
    path = tmp_path_factory.mktemp("urdf") / "arm.urdf"
    mjcf_to_urdf(MODELS_DIR / "ur5e.xml", path)
    return path


def test_a_urdf_gives_the_same_kinematics_limits_and_mount_as_the_mjcf(urdf_file):
    mjcf, urdf = RobotModel.load("ur5e"), RobotModel.load(str(urdf_file))
    assert (urdf.format, mjcf.format) == ("urdf", "mjcf") and is_urdf(urdf_file)
    assert urdf.joint_names == mjcf.joint_names and urdf.scene is None
    for a, b in ((urdf.q_min, mjcf.q_min), (urdf.q_max, mjcf.q_max), (urdf.v_max, mjcf.v_max), (urdf.a_max, mjcf.a_max), (urdf.j_max, mjcf.j_max)):
        np.testing.assert_allclose(a, b)
    np.testing.assert_allclose(urdf.q_home, mjcf.q_home)
    assert urdf.flange_frame == mjcf.flange_frame == "camera_link"
    dt, dr = urdf.mount.difference(mjcf.mount)
    assert dt < 1e-9 and dr < 1e-7
    rng = np.random.default_rng(3)
    for _ in range(20):
        q = rng.uniform(mjcf.q_min, mjcf.q_max)
        for (Ra, pa), (Rb, pb) in ((urdf.camera_pose(q), mjcf.camera_pose(q)), (urdf.flange_pose(q), mjcf.flange_pose(q))):
            np.testing.assert_allclose(pa, pb, atol=1e-9)
            np.testing.assert_allclose(Ra, Rb, atol=1e-9)
        np.testing.assert_allclose(urdf.camera_jacobian(q), mjcf.camera_jacobian(q), atol=1e-9)


def test_a_mount_file_over_a_urdf(urdf_file, tmp_path):
    base = RobotModel.load(str(urdf_file))
    moved = base.mount.perturbed(0.02, 5.0, seed=1)
    mount = CameraMount(moved.parent, moved.rotation, moved.translation, str(urdf_file), {"source": "test"})
    mount.save(tmp_path / "mount.json")
    loaded = RobotModel.load(str(tmp_path / "mount.json"))
    assert loaded.format == "urdf" and max(loaded.mount.difference(mount)) < 1e-12
    q = base.q_home
    Rf, pf = loaded.flange_pose(q)
    Rc, pc = loaded.camera_pose(q)
    np.testing.assert_allclose(Rf.T @ (pc - pf), mount.translation, atol=1e-12)
    np.testing.assert_allclose(Rf.T @ Rc, mount.rotation, atol=1e-12)


def test_a_user_mjcf_outside_the_package(tmp_path):
    for name in ("ur5e.xml", "ur5e_scene.xml"):
        shutil.copy(MODELS_DIR / name, tmp_path / name.replace("ur5e", "mycell"))
    scene = (tmp_path / "mycell_scene.xml").read_text().replace('file="ur5e.xml"', 'file="mycell.xml"')
    (tmp_path / "mycell_scene.xml").write_text(scene)
    model = RobotModel.load(str(tmp_path / "mycell.xml"))
    assert model.format == "mjcf" and model.scene == tmp_path / "mycell_scene.xml"
    np.testing.assert_allclose(model.camera_pose(model.q_home)[1], RobotModel.load("ur5e").camera_pose(model.q_home)[1])


def test_urdf_refusals(urdf_file, tmp_path):
    mjcf_to_urdf(MODELS_DIR / "ur5e.xml", tmp_path / "bare.urdf", with_vservo_limits=False)
    with pytest.raises(ModelError, match="vservo/acceleration_limit"):
        RobotModel.load(str(tmp_path / "bare.urdf"))
    no_camera = urdf_file.read_text().replace('"camera_optical"', '"lens"')
    (tmp_path / "nocam.urdf").write_text(no_camera)
    with pytest.raises(ModelError, match="camera_optical"):
        RobotModel.load(str(tmp_path / "nocam.urdf"))
    with pytest.raises(ModelError, match="not found"):
        RobotModel.load(str(tmp_path / "missing.urdf"))


def _vservo(*argv, timeout=60):
    return subprocess.run([sys.executable, "-m", "hal.tools.cli", *argv], capture_output=True, text=True, timeout=timeout)


def test_the_cli_takes_a_urdf_and_the_simulator_refuses_it(urdf_file, tmp_path):
    r = _vservo("calibrate", "mount", "--robot-model", str(urdf_file), "-o", str(tmp_path / "m.json"))
    assert r.returncode == 0, r.stderr
    assert CameraMount.load(tmp_path / "m.json").robot == str(urdf_file.resolve())
    r = _vservo("hal", "--robot-model", str(urdf_file), "--rate", "50")
    assert r.returncode == 2 and "Traceback" not in r.stderr
    assert len(r.stderr.strip().splitlines()) == 1 and "MJCF" in r.stderr
