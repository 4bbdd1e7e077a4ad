"""Kinematic model of an arm, built by Pinocchio from the SAME MJCF file as the simulator.

``RobotModel.load("ur5e")`` reads ``sim/models/ur5e.xml`` (the robot alone) twice: with
MuJoCo, for what Pinocchio's MJCF parser does not keep (the joint limits as the simulator
uses them, the ``vservo/...`` custom numerics, the fixed placement of the root body in the
world), and with ``pinocchio.buildModelFromMJCF`` for the kinematics and Jacobians.  The
``home`` keyframe of ``sim/models/ur5e_scene.xml`` gives ``q_home``.  The file conventions
are in ``sim/models/README.md``.

Frames: the world frame is MuJoCo's.  Pinocchio 4.1 drops the placement of the root body
of an MJCF tree (its "universe" is the root body's frame), so this class re-applies it:
``world_from_universe = T_mujoco(root body) · T_pinocchio(root body)^-1`` (checked against
MuJoCo in tests/test_models.py).  MJCF sites become Pinocchio operational frames of the same
name; the camera's is ``camera_optical`` (OpenCV optical frame: z forward, x right, y down).

Not thread-safe: one instance per thread (it holds one ``pinocchio.Data``).
"""

from __future__ import annotations

import os
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from hal.errors import ModelError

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


def available_robots() -> list[str]:
    """Names of the robots whose robot file AND scene file exist in MODELS_DIR."""
    return sorted(
        p.stem for p in MODELS_DIR.glob("*.xml") if not p.stem.endswith("_scene") and scene_path(p.stem).exists()
    )


def _se3_from(R: np.ndarray, p: np.ndarray):
    import pinocchio as pin

    return pin.SE3(np.asarray(R, dtype=float), np.asarray(p, dtype=float))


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

    def __init__(self, path: str | Path, scene: str | Path | None = None, camera_site: str = CAMERA_SITE) -> None:
        import pinocchio as pin

        from sim.gl import import_mujoco  # survives a MUJOCO_GL that cannot load

        mujoco = import_mujoco()

        self.path = Path(path)
        self.scene = Path(scene) if scene is not None else None
        if not self.path.exists():
            raise ModelError("robot MJCF file not found", str(self.path))
        try:
            mj = mujoco.MjModel.from_xml_path(str(self.path))
        except ValueError as exc:
            raise ModelError(f"MuJoCo cannot compile it: {exc}", str(self.path)) from exc
        self.name = self.path.stem

        kinds = {int(mujoco.mjtJoint.mjJNT_HINGE): "revolute", int(mujoco.mjtJoint.mjJNT_SLIDE): "prismatic"}
        joints = []
        for j in range(mj.njnt):
            kind = kinds.get(int(mj.jnt_type[j]))
            if kind is None:
                raise ModelError(f"joint {mj.joint(j).name!r} is not a hinge or slide joint", str(self.path))
            if not mj.jnt_limited[j]:
                raise ModelError(f"joint {mj.joint(j).name!r} has no range", str(self.path))
            joints.append(JointInfo(mj.joint(j).name, kind, j))
        self.joints = tuple(joints)
        self.joint_names = tuple(j.name for j in joints)
        self.n = len(joints)
        self.q_min = mj.jnt_range[:, 0].copy()
        self.q_max = mj.jnt_range[:, 1].copy()
        self.v_max = self._numeric(mj, NUMERIC_VELOCITY)
        self.a_max = self._numeric(mj, NUMERIC_ACCELERATION)
        self.j_max = self._numeric(mj, NUMERIC_JERK)
        self.q_home = self._home(mj)

        # root body placement in the world (constant: the root body has no joint)
        roots = [b for b in range(1, mj.nbody) if mj.body_parentid[b] == 0]
        if len(roots) != 1:
            raise ModelError(f"expected exactly one body under <worldbody>, found {len(roots)}", str(self.path))
        root = roots[0]
        if mj.body_jntnum[root] != 0:
            raise ModelError("the root body must be fixed (no joint)", str(self.path))
        mjd = mujoco.MjData(mj)
        mujoco.mj_kinematics(mj, mjd)
        world_from_root = _se3_from(mjd.xmat[root].reshape(3, 3), mjd.xpos[root])
        root_name = mj.body(root).name
        #: name of the robot's fixed root body, and its (constant) placement in the world
        self.base_body = root_name
        self.world_from_base = world_from_root

        try:
            self.model = pin.buildModelFromMJCF(str(self.path))
        except Exception as exc:  # pinocchio raises plain RuntimeError / ValueError
            raise ModelError(f"pinocchio.buildModelFromMJCF failed: {exc}", str(self.path)) from exc
        self.data = self.model.createData()
        pin_names = tuple(self.model.names[i] for i in range(1, self.model.njoints))
        if pin_names != self.joint_names or self.model.nq != self.n or self.model.nv != self.n:
            raise ModelError(
                f"Pinocchio joints {pin_names} (nq={self.model.nq}) differ from MuJoCo's {self.joint_names}",
                str(self.path),
            )
        if not self.model.existFrame(camera_site):
            raise ModelError(f"no site {camera_site!r} (the camera optical frame)", str(self.path))
        self.camera_frame_id = self.model.getFrameId(camera_site)
        self.camera_site = camera_site
        q0 = np.clip(np.zeros(self.n), self.q_min, self.q_max)
        pin.framesForwardKinematics(self.model, self.data, q0)
        if not self.model.existFrame(root_name):
            raise ModelError(f"Pinocchio has no frame for the root body {root_name!r}", str(self.path))
        universe_from_root = self.data.oMf[self.model.getFrameId(root_name)]
        self.world_from_universe = world_from_root * universe_from_root.inverse()

    # ------------------------------------------------------------------ construction
    @classmethod
    def load(cls, name: str) -> RobotModel:
        """The robot ``name`` of sim/models (``"ur5e"``, ``"afma6"``)."""
        path = robot_path(name)
        if not path.exists():
            known = ", ".join(available_robots()) or "none"
            raise ModelError(f"no robot model {name!r} (available: {known})", str(path))
        scene = scene_path(name)
        return cls(path, scene if scene.exists() else None)

    @classmethod
    def from_mjcf(cls, path: str | Path, scene: str | Path | None = None) -> RobotModel:
        """A robot from any MJCF file following sim/models/README.md."""
        return cls(path, scene)

    def _numeric(self, mj, name: str) -> np.ndarray:
        try:
            values = np.array(mj.numeric(name).data, dtype=float)
        except KeyError:
            raise ModelError(f"missing <custom><numeric name={name!r}>", str(self.path)) from None
        if values.shape != (self.n,) or not np.all(values > 0):
            raise ModelError(f"numeric {name!r} must hold {self.n} values > 0, got {values}", str(self.path))
        return values

    def _home(self, mj) -> np.ndarray:
        from sim.gl import import_mujoco

        mujoco = import_mujoco()
        if self.scene is not None and self.scene.exists():
            scene = mujoco.MjModel.from_xml_path(str(self.scene))
            try:
                key = scene.keyframe(HOME_KEYFRAME)
            except KeyError:
                key = None
            if key is not None:
                adr = [scene.jnt_qposadr[scene.joint(n).id] for n in self.joint_names]
                return np.array(key.qpos, dtype=float)[adr]
        try:
            return np.array(mj.numeric(NUMERIC_HOME).data, dtype=float)
        except KeyError:
            return 0.5 * (self.q_min + self.q_max)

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
