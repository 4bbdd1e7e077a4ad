"""Kinematic model of an arm, built by Pinocchio from the SAME MJCF file as the simulator,
without the simulator: importing or loading it never imports MuJoCo (a CAN-only deployment
does not need it).

``RobotModel.load("ur5e")`` reads ``sim/models/ur5e.xml`` (the robot alone) with
``pinocchio.buildModelFromMJCF`` for the kinematics, the Jacobians and the joint ranges,
and as plain XML for what Pinocchio's parser does not keep: the ``vservo/...`` custom
numerics (velocity, acceleration, jerk limits) and the fixed placement of the root body
in the world.  The ``home`` keyframe of ``sim/models/ur5e_scene.xml`` gives ``q_home``.
The file conventions are in ``sim/models/README.md``; tests/test_models.py checks every
value against MuJoCo's own reading of the same files.

Frames: the world frame is MuJoCo's.  Pinocchio 4.1 drops the placement of the root body
of an MJCF tree (its "universe" is the root body's frame), so this class re-applies it:
``world_from_universe = T_xml(root body) · T_pinocchio(root body)^-1`` (checked against
MuJoCo in tests/test_models.py).  MJCF sites become Pinocchio operational frames of the same
name; the camera's is ``camera_optical`` (OpenCV optical frame: z forward, x right, y down).

A URDF file (``--robot-model arm.urdf``, or an ``.xml`` whose root element is ``<robot>``) is read
with ``pinocchio.buildModelFromUrdf``: the kinematics and the limits, for the controller, the
CAN HAL and the calibration, not the simulator (it needs an MJCF and its scene). Its world frame
is its root link's (a fixed joint from a ``world`` link places the robot); the joints'
``<limit lower upper velocity>`` give q_min, q_max, v_max; the acceleration and jerk limits
(and optionally v_max, q_home) are the same numerics as an MJCF's, in a ``<vservo>`` element::

    <robot name="arm"> ...
      <vservo>
        <numeric name="vservo/acceleration_limit" data="4 4 4 6 6 6"/>
        <numeric name="vservo/jerk_limit" data="40 40 40 60 60 60"/>
      </vservo>
    </robot>

The camera's optical frame is a link ``camera_optical`` (OpenCV axes), fixed to the flange link;
the camera mount is expressed in that flange link.

Not thread-safe: one instance per thread (it holds one ``pinocchio.Data``).
"""

from __future__ import annotations

import os
import xml.etree.ElementTree as ET
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from hal.arm.limits import JointLimits
from hal.errors import ModelError
from hal.mount import CameraMount, is_mount_file

#: directory of the MJCF models (override with $VSERVO_MODELS_DIR)
MODELS_DIR = Path(os.environ.get("VSERVO_MODELS_DIR", Path(__file__).resolve().parents[1] / "sim" / "models"))

CAMERA_SITE = "camera_optical"
#: MuJoCo camera at the optical site, rotated 180 deg about x (MuJoCo cameras look along -z)
MUJOCO_CAMERA = "eye_in_hand"
HOME_KEYFRAME = "home"
NUMERIC_VELOCITY = "vservo/velocity_limit"
NUMERIC_ACCELERATION = "vservo/acceleration_limit"
NUMERIC_JERK = "vservo/jerk_limit"
NUMERIC_HOME = "vservo/q_home"


def robot_path(name: str) -> Path:
    """``sim/models/<name>.xml``: the robot file."""
    return MODELS_DIR / f"{name}.xml"


def scene_path(name: str) -> Path:
    """``sim/models/<name>_scene.xml``: the scene that includes the robot file."""
    return MODELS_DIR / f"{name}_scene.xml"


@dataclass(frozen=True)
class ModelSpec:
    """What a ``--robot-model`` value names: the robot MJCF ``path``, its ``scene`` (or None), and a
    measured camera ``mount`` to load over the MJCF's camera site (or None)."""

    path: Path
    scene: Path | None
    mount: CameraMount | None = None

    @property
    def name(self) -> str:
        return self.path.stem


def resolve_model(spec: str | Path) -> ModelSpec:
    """A ``--robot-model`` value: a robot name of MODELS_DIR (``ur5e``), the path of a robot MJCF file
    anywhere (its scene, if any, is ``<stem>_scene.xml`` beside it), the path of a URDF file
    (kinematics only: no scene, no simulator; module docstring), or a camera-mount JSON file
    (:mod:`hal.mount`: its ``robot``, a name or a path relative to the mount file, with the
    measured mount). Raises ModelError naming what is missing."""
    text = str(spec)
    path = Path(text).expanduser()
    if is_mount_file(path):
        mount = CameraMount.load(path)
        if not mount.robot:
            raise ModelError("the camera mount does not say which robot it belongs to (\"robot\")", str(path))
        inner = mount.robot
        if not robot_path(inner).exists() and not Path(inner).is_absolute():
            inner = str(path.parent / inner)
        if is_mount_file(inner):
            raise ModelError("a camera mount's robot cannot be another mount file", str(path))
        resolved = resolve_model(inner)
        return ModelSpec(resolved.path, resolved.scene, mount)
    if path.suffix.lower() == ".json":
        raise ModelError("not a camera mount file (no \"format\": \"vservo-camera-mount/1\")" if path.is_file() else "no such file", str(path))
    if path.suffix.lower() in (".xml", ".urdf") or os.sep in text or "/" in text:
        if not path.is_file():
            raise ModelError("robot model file (MJCF or URDF) not found", str(path))
        scene = path.with_name(f"{path.stem}_scene.xml")
        return ModelSpec(path, scene if scene.is_file() and not is_urdf(path) else None)
    robot = robot_path(text)
    if not robot.exists():
        known = ", ".join(available_robots()) or "none"
        raise ModelError(f"no robot model {text!r} (available: {known}; or give an MJCF file or a camera mount file)", str(robot))
    scene = scene_path(text)
    return ModelSpec(robot, scene if scene.exists() else None)


def available_robots() -> list[str]:
    """Names of the robots whose robot file AND scene file exist in MODELS_DIR."""
    return sorted(
        p.stem for p in MODELS_DIR.glob("*.xml") if not p.stem.endswith("_scene") and scene_path(p.stem).exists()
    )


def _parse_xml(path: Path) -> ET.Element:
    try:
        return ET.parse(path).getroot()
    except ET.ParseError as exc:
        raise ModelError(f"not valid XML: {exc}", str(path)) from exc


def _floats(text: str) -> np.ndarray:
    return np.array([float(v) for v in text.split()], dtype=float)


def _numerics(root: ET.Element) -> dict[str, np.ndarray]:
    """``<custom><numeric name=... data=...>`` of an MJCF file: name -> values."""
    return {n.get("name"): _floats(n.get("data", "")) for n in root.iter("numeric") if n.get("name")}


def _placement(body: ET.Element, path: Path):
    """The body's ``pos`` + ``quat`` (w x y z) as a pinocchio.SE3 (sim/models/README.md:
    bodies are placed with pos and quat only)."""
    import pinocchio as pin

    for attr in ("euler", "axisangle", "xyaxes", "zaxis"):
        if body.get(attr) is not None:
            raise ModelError(f"body {body.get('name')!r}: place the root body with pos + quat, not {attr}", str(path))
    pos = _floats(body.get("pos", "0 0 0"))
    w, x, y, z = _floats(body.get("quat", "1 0 0 0"))
    quat = pin.Quaternion(w, x, y, z)
    quat.normalize()
    return pin.SE3(quat.matrix(), pos)


def _mjcf_root(root_xml: ET.Element, path: Path):
    """(name, world_from_root pinocchio.SE3) of an MJCF robot's one fixed root body."""
    worldbody = root_xml.find("worldbody")
    roots = [] if worldbody is None else worldbody.findall("body")
    if len(roots) != 1:
        raise ModelError(f"expected exactly one body under <worldbody>, found {len(roots)}", str(path))
    root = roots[0]
    if root.find("joint") is not None or root.find("freejoint") is not None:
        raise ModelError("the root body must be fixed (no joint)", str(path))
    return root.get("name", ""), _placement(root, path)


def _urdf_root(root_xml: ET.Element, path: Path):
    """(name, identity) of a URDF's root link: the world frame is the root link's (a fixed joint
    from a ``world`` link places the robot)."""
    import pinocchio as pin

    children = {j.find("child").get("link") for j in root_xml.findall("joint") if j.find("child") is not None}
    roots = [link.get("name") for link in root_xml.findall("link") if link.get("name") not in children]
    if len(roots) != 1:
        raise ModelError(f"expected exactly one root link, found {roots}", str(path))
    return roots[0], pin.SE3.Identity()


def is_urdf(path: str | Path) -> bool:
    """Is this robot file a URDF (``.urdf``, or XML whose root element is ``<robot>``)?"""
    p = Path(path)
    if p.suffix.lower() == ".urdf":
        return True
    try:
        return p.suffix.lower() == ".xml" and next(ET.iterparse(p, events=("start",)))[1].tag == "robot"
    except (OSError, ET.ParseError, StopIteration):
        return False


@dataclass(frozen=True)
class JointInfo:
    """One actuated joint: name, kind ("revolute" [rad] or "prismatic" [m]), index in q."""

    name: str
    kind: str
    index: int


class RobotModel:
    """Pinocchio kinematics + per-joint limits of one arm (see the module docstring).

    Attributes: name, path (robot MJCF), scene (scene MJCF or None), joint_names, joints,
    n, q_min, q_max [rad or m], v_max [rad/s or m/s], a_max [.../s^2], j_max [.../s^3],
    q_home, model (pinocchio.Model), base_body (root body name), world_from_base and
    world_from_universe (pinocchio.SE3).
    """

    def __init__(self, path: str | Path, scene: str | Path | None = None, camera_site: str = CAMERA_SITE,
                 mount: CameraMount | None = None) -> None:  # fmt: skip
        import pinocchio as pin

        self.path = Path(path)
        self.scene = Path(scene) if scene is not None else None
        if not self.path.exists():
            raise ModelError("robot model file not found", str(self.path))
        root_xml = _parse_xml(self.path)
        self.name = self.path.stem
        #: "urdf" or "mjcf": what the robot file is (a URDF gives the kinematics only, no simulator)
        self.format = "urdf" if is_urdf(self.path) else "mjcf"
        builder = pin.buildModelFromUrdf if self.format == "urdf" else pin.buildModelFromMJCF
        try:
            self.model = builder(str(self.path))
        except Exception as exc:  # pinocchio raises plain RuntimeError / ValueError
            raise ModelError(f"pinocchio.{builder.__name__} failed: {exc}", str(self.path)) from exc
        self.data = self.model.createData()

        joints = []
        for i in range(1, self.model.njoints):
            name, short = self.model.names[i], self.model.joints[i].shortname()
            kind = "revolute" if short.startswith("JointModelR") else "prismatic" if short.startswith("JointModelP") else None
            if kind is None or self.model.joints[i].nq != 1:
                raise ModelError(f"joint {name!r} is not a hinge or slide joint ({short})", str(self.path))
            joints.append(JointInfo(name, kind, i - 1))
        self.joints = tuple(joints)
        self.joint_names = tuple(j.name for j in joints)
        self.n = len(joints)
        q_min = self.model.lowerPositionLimit.copy()
        q_max = self.model.upperPositionLimit.copy()
        unlimited = [j.name for j, lo, hi in zip(joints, q_min, q_max) if not (np.isfinite(lo) and np.isfinite(hi) and abs(lo) < 1e9 and abs(hi) < 1e9 and hi > lo)]
        if unlimited:
            raise ModelError(f"joints {unlimited} have no range", str(self.path))
        numerics = _numerics(root_xml)
        if self.format == "urdf" and NUMERIC_VELOCITY not in numerics:
            numerics[NUMERIC_VELOCITY] = self.model.velocityLimit.copy()  # the joints' <limit velocity=...>
        #: the arm's one joint-limit model (positions, velocity, acceleration, jerk)
        self.limits = JointLimits(
            q_min,
            q_max,
            self._numeric(numerics, NUMERIC_VELOCITY),
            self._numeric(numerics, NUMERIC_ACCELERATION),
            self._numeric(numerics, NUMERIC_JERK),
        )
        self.q_home = self._home(numerics)

        # root body placement in the world (constant: the root body has no joint)
        root_name, world_from_root = _urdf_root(root_xml, self.path) if self.format == "urdf" else _mjcf_root(root_xml, self.path)
        #: name of the robot's fixed root body, and its (constant) placement in the world
        self.base_body = root_name
        self.world_from_base = world_from_root

        if not self.model.existFrame(camera_site):
            raise ModelError(f"no site (MJCF) or link (URDF) {camera_site!r}: the camera's optical frame", str(self.path))
        self.camera_frame_id = self.model.getFrameId(camera_site)
        self.camera_site = camera_site
        #: the body carrying the camera: the frame a camera mount is expressed in (a URDF's
        #: fixed joint between the flange link and the camera link is passed over)
        self.flange_frame_id = int(self.model.frames[self.camera_frame_id].parentFrame)
        while self.model.frames[self.flange_frame_id].type == pin.FrameType.FIXED_JOINT:
            self.flange_frame_id = int(self.model.frames[self.flange_frame_id].parentFrame)
        self.flange_frame = self.model.frames[self.flange_frame_id].name
        #: the camera mount of the MJCF file (its site's placement in the flange)
        self.mjcf_mount = self._current_mount()
        self._mount_in_use = self.mjcf_mount
        if mount is not None:
            self.set_mount(mount)
        q0 = np.clip(np.zeros(self.n), self.q_min, self.q_max)
        pin.framesForwardKinematics(self.model, self.data, q0)
        if not self.model.existFrame(root_name):
            raise ModelError(f"Pinocchio has no frame for the root body {root_name!r}", str(self.path))
        universe_from_root = self.data.oMf[self.model.getFrameId(root_name)]
        self.world_from_universe = world_from_root * universe_from_root.inverse()

    # the limits, by name (one model: :attr:`limits`)
    q_min = property(lambda self: self.limits.q_min, doc="lower position limits (n,) [rad or m]")
    q_max = property(lambda self: self.limits.q_max, doc="upper position limits (n,) [rad or m]")
    v_max = property(lambda self: self.limits.v_max, doc="velocity limits (n,) [rad/s or m/s]")
    a_max = property(lambda self: self.limits.a_max, doc="acceleration limits (n,) [rad/s² or m/s²]")
    j_max = property(lambda self: self.limits.j_max, doc="jerk limits (n,) [rad/s³ or m/s³]")

    # ------------------------------------------------------------------ construction
    @classmethod
    def load(cls, spec: str | Path) -> RobotModel:
        """The robot a ``--robot-model`` value names (:func:`resolve_model`): a name of sim/models
        (``"ur5e"``, ``"afma6"``), an MJCF file, or a camera-mount file (that robot with the
        measured mount)."""
        resolved = resolve_model(spec)
        return cls(resolved.path, resolved.scene, mount=resolved.mount)

    @classmethod
    def from_mjcf(cls, path: str | Path, scene: str | Path | None = None) -> RobotModel:
        """A robot from any MJCF file following sim/models/README.md."""
        return cls(path, scene)

    def _numeric(self, numerics: dict[str, np.ndarray], name: str) -> np.ndarray:
        values = numerics.get(name)
        if values is None:
            raise ModelError(f"missing <custom><numeric name={name!r}>", str(self.path))
        if values.shape != (self.n,) or not np.all(values > 0):
            raise ModelError(f"numeric {name!r} must hold {self.n} values > 0, got {values}", str(self.path))
        return values

    def _home(self, numerics: dict[str, np.ndarray]) -> np.ndarray:
        """The scene's ``home`` keyframe (the robot is the scene's only thing with dofs, so its
        qpos is in joint order), else the ``vservo/q_home`` numeric, else mid-range."""
        if self.scene is not None and self.scene.exists():
            for key in _parse_xml(self.scene).iter("key"):
                if key.get("name") == HOME_KEYFRAME and key.get("qpos"):
                    qpos = _floats(key.get("qpos"))
                    if qpos.shape != (self.n,):
                        raise ModelError(f"keyframe {HOME_KEYFRAME!r} has {qpos.size} qpos, expected {self.n}", str(self.scene))
                    return qpos
        if NUMERIC_HOME in numerics:
            return numerics[NUMERIC_HOME]
        return 0.5 * (self.q_min + self.q_max)

    # ------------------------------------------------------------------ the camera mount
    def _current_mount(self) -> CameraMount:
        flange = self.model.frames[self.flange_frame_id].placement
        camera = self.model.frames[self.camera_frame_id].placement
        T = flange.inverse() * camera
        return CameraMount(self.flange_frame, T.rotation.copy(), T.translation.copy(), self.name, {"source": self.format})

    @property
    def mount(self) -> CameraMount:
        """The camera mount in use (flange_from_camera): the MJCF's, or the one loaded over it."""
        return self._mount_in_use

    def set_mount(self, mount: CameraMount) -> None:
        """Place the camera's optical frame at ``mount`` in the flange (over the MJCF's site)."""
        import pinocchio as pin

        if mount.parent != self.flange_frame:
            raise ModelError(f"the camera mount is on {mount.parent!r}, the camera of this robot is on {self.flange_frame!r}", str(self.path))
        flange = self.model.frames[self.flange_frame_id].placement
        self.model.frames[self.camera_frame_id].placement = flange * pin.SE3(mount.rotation, mount.translation)
        self.data = self.model.createData()
        self._mount_in_use = mount

    def flange_pose(self, q) -> tuple[np.ndarray, np.ndarray]:
        """World-from-flange (R (3,3), p (3,) [m]) at joint positions q: the hand of hand-eye calibration."""
        return self.frame_pose(self.flange_frame, q)

    def solve_camera_pose(self, R, p, q_start, *, iterations: int = 400, tolerance: float = 1e-10,
                          damping: float = 1e-6, max_step: float = 0.1) -> np.ndarray | None:  # fmt: skip
        """Joints [rad or m] putting the camera's optical frame at world pose (R (3, 3), p (3,) [m]),
        by damped Gauss-Newton from ``q_start`` on the camera's body twist error (Pinocchio log6),
        each step at most ``max_step`` [rad or m] per joint so that it stays on ``q_start``'s branch
        of the solutions; None when it does not converge within ``iterations``. The joint limits
        are not enforced here (the caller checks them)."""
        import pinocchio as pin

        R_goal, p_goal = np.asarray(R, dtype=float), np.asarray(p, dtype=float)
        q = np.array(self._check_q(q_start), dtype=float)
        for _ in range(iterations):
            Rc, pc = self.camera_pose(q)
            error = pin.log6(pin.SE3(Rc.T @ R_goal, Rc.T @ (p_goal - pc))).vector  # (v, w) in the camera frame
            if float(error @ error) < tolerance:
                return q
            J = self.camera_jacobian(q)
            step = np.linalg.solve(J.T @ J + damping * np.eye(self.n), J.T @ error)
            q = q + step * min(1.0, max_step / max(float(np.max(np.abs(step))), 1e-300))
        return None

    # ------------------------------------------------------------------ kinematics
    def _check_q(self, q) -> np.ndarray:
        q = np.asarray(q, dtype=float)
        if q.shape != (self.n,):
            raise ValueError(f"q must have shape ({self.n},), got {q.shape}")
        return q

    def frame_pose(self, frame: str, q) -> tuple[np.ndarray, np.ndarray]:
        """(R (3,3), p (3,) [m]) of Pinocchio frame ``frame`` (a site or body name) in the world."""
        import pinocchio as pin

        fid = self.model.getFrameId(frame)
        if fid >= self.model.nframes:
            raise ModelError(f"no frame {frame!r}", str(self.path))
        pin.framesForwardKinematics(self.model, self.data, self._check_q(q))
        T = self.world_from_universe * self.data.oMf[fid]
        return T.rotation.copy(), T.translation.copy()

    def camera_pose(self, q) -> tuple[np.ndarray, np.ndarray]:
        """World-from-camera-optical-frame: (R (3,3), p (3,) [m]) at joint positions q."""
        import pinocchio as pin

        pin.framesForwardKinematics(self.model, self.data, self._check_q(q))
        T = self.world_from_universe * self.data.oMf[self.camera_frame_id]
        return T.rotation.copy(), T.translation.copy()

    def camera_jacobian(self, q) -> np.ndarray:
        """(6, n) matrix J with (v, ω) = J q̇: the camera twist in the camera frame.

        Linear velocity v [m/s] of the optical centre and angular velocity ω [rad/s], both
        expressed in the optical frame (Pinocchio LOCAL frame Jacobian; the paper's cVe·eJe).
        The fixed base placement does not change a LOCAL Jacobian."""
        import pinocchio as pin

        return pin.computeFrameJacobian(
            self.model, self.data, self._check_q(q), self.camera_frame_id, pin.ReferenceFrame.LOCAL
        ).copy()

    def __repr__(self) -> str:
        return f"RobotModel({self.name!r}, n={self.n}, joints={self.joint_names})"
