"""SimWorld: the MuJoCo model and data of one scene (``sim/models/<robot>_scene.xml``).

Holds what the arm and the camera share: the MjModel/MjData, the robot's joint, actuator,
camera and target indices (resolved by the names of the model conventions in
sim/models/README.md), the simulated time, and a lock (the real-time arm steps the physics
in a background thread; anyone touching ``data`` from another thread holds ``world.lock``).
"""

from __future__ import annotations

import threading
from pathlib import Path

import numpy as np

from hal.errors import ModelError
from hal.robot import (
    CAMERA_SITE,
    HOME_KEYFRAME,
    MUJOCO_CAMERA,
    RobotModel,
    resolve_model,
)
from sim.gl import import_mujoco

TARGET_DOT_SITES = tuple(f"target_dot{i}" for i in range(4))
TARGET_SITE = "target"


class SimWorld:
    """One MuJoCo scene with one robot in it.

    ``robot``: a ``--robot-model`` value (:func:`hal.robot.resolve_model`: a model name of
    sim/models such as "ur5e", a robot MJCF with its ``<stem>_scene.xml``, or a camera-mount
    file: the simulated camera then sits at that mount); ``scene``: another scene file that
    includes the robot file (default the robot's scene); ``rendering``: import mujoco with an
    offscreen GL backend if it is not imported yet (see sim.gl); ``board``: a
    :class:`vision.calibration.CalibrationBoard` to lay on the target (:mod:`sim.board`);
    ``target_pose``: (pos (3,) [m], quat (w, x, y, z)) of the target body in the world, in
    place of the scene's (a scenario that moves the target to match its goal);
    ``unlimited``: MuJoCo ignores the joints' ranges (the servo "with the joint limits
    ignored" of a scenario rule; the arm's own guard must be widened too).
    The world starts at the ``home`` keyframe.
    """

    def __init__(
        self,
        robot: str = "ur5e",
        scene: str | Path | None = None,
        *,
        rendering: bool = False,
        board=None,
        target_pose: tuple | None = None,
        unlimited: bool = False,
    ) -> None:
        mujoco = import_mujoco(rendering=rendering)
        self.mujoco = mujoco
        spec = resolve_model(robot)
        self.robot_name = spec.name
        self.scene_path = Path(scene) if scene is not None else spec.scene
        if self.scene_path is None or not self.scene_path.exists():
            raise ModelError(f"no scene for robot {robot!r} (a <name>_scene.xml beside the robot file)", str(self.scene_path or spec.path))
        self.robot = RobotModel(spec.path, self.scene_path, mount=spec.mount)
        self.board = board
        try:
            if board is None:
                self.model = mujoco.MjModel.from_xml_path(str(self.scene_path))
            else:
                from sim.board import add_board

                mj_spec = mujoco.MjSpec.from_file(str(self.scene_path))
                add_board(mj_spec, board)
                self.model = mj_spec.compile()
        except ValueError as exc:
            raise ModelError(f"MuJoCo cannot compile it: {exc}", str(self.scene_path)) from exc
        self.data = mujoco.MjData(self.model)
        self.lock = threading.RLock()
        m = self.model
        try:
            joint_ids = [m.joint(name).id for name in self.robot.joint_names]
        except KeyError as exc:
            raise ModelError(f"scene lacks a robot joint: {exc}", str(self.scene_path)) from None
        self.qpos_adr = np.array([m.jnt_qposadr[j] for j in joint_ids])
        self.dof_adr = np.array([m.jnt_dofadr[j] for j in joint_ids])
        # one velocity actuator per joint, found by its transmission
        act_of_joint = {int(m.actuator_trnid[a, 0]): a for a in range(m.nu)
                        if m.actuator_trntype[a] == mujoco.mjtTrn.mjTRN_JOINT}
        missing = [self.robot.joint_names[i] for i, j in enumerate(joint_ids) if j not in act_of_joint]
        if missing:
            raise ModelError(f"joints without an actuator: {missing}", str(self.scene_path))
        self.actuator_ids = np.array([act_of_joint[j] for j in joint_ids])
        try:
            self.camera_id = m.camera(MUJOCO_CAMERA).id
            self.camera_site_id = m.site(CAMERA_SITE).id
            self.dot_site_ids = np.array([m.site(name).id for name in TARGET_DOT_SITES])
            self.target_site_id = m.site(TARGET_SITE).id
        except KeyError as exc:
            raise ModelError(f"scene does not follow the conventions: {exc}", str(self.scene_path)) from None
        if spec.mount is not None:
            self.place_camera(spec.mount)
        self.timestep = float(m.opt.timestep)
        if target_pose is not None:
            self.place_target(*target_pose)
        if unlimited:
            m.jnt_limited[joint_ids] = 0
        self.reset()

    def place_target(self, pos, quat) -> None:
        """Move the (fixed) target body to world position ``pos`` (3,) [m] and orientation
        ``quat`` (w, x, y, z); its dots follow.  Raises ModelError on a bad pose."""
        pos = np.asarray(pos, dtype=float).reshape(-1)
        quat = np.asarray(quat, dtype=float).reshape(-1)
        norm = float(np.linalg.norm(quat)) if quat.shape == (4,) else 0.0
        if pos.shape != (3,) or not np.all(np.isfinite(pos)) or not (norm > 0.0 and np.isfinite(norm)):
            raise ModelError(f"target pose needs pos (3,) and a non-zero quat (4,), got {pos} {quat}", str(self.scene_path))
        try:
            body = self.model.body(TARGET_SITE).id
        except KeyError:
            raise ModelError("scene has no target body", str(self.scene_path)) from None
        with self.lock:
            self.model.body_pos[body] = pos
            self.model.body_quat[body] = quat / norm
            self.mujoco.mj_forward(self.model, self.data)

    def place_camera(self, mount) -> None:
        """Put the simulated camera (site ``camera_optical`` and MuJoCo camera ``eye_in_hand``) at
        ``mount`` (:class:`hal.mount.CameraMount`, flange_from_camera) on its body, and give the
        world's robot model the same mount."""
        from hal.mount import matrix_to_quat

        m = self.model
        body = m.site_bodyid[self.camera_site_id]
        if m.body(body).name != mount.parent or m.cam_bodyid[self.camera_id] != body:
            raise ModelError(f"the camera mount is on {mount.parent!r}, the simulated camera is on {m.body(body).name!r}", str(self.scene_path))
        quat = matrix_to_quat(mount.rotation)
        m.site_pos[self.camera_site_id] = mount.translation
        m.site_quat[self.camera_site_id] = quat
        m.site_sameframe[self.camera_site_id] = 0  # the compiler's shortcut for a site at its body's frame no longer holds
        m.cam_pos[self.camera_id] = mount.translation
        camera_quat = np.zeros(4)
        self.mujoco.mju_mulQuat(camera_quat, quat, np.array([0.0, 1.0, 0.0, 0.0]))  # MuJoCo cameras look along -z
        m.cam_quat[self.camera_id] = camera_quat
        if self.robot.mount is not mount:
            self.robot.set_mount(mount)
        with self.lock:
            self.mujoco.mj_forward(m, self.data)

    # ------------------------------------------------------------------ state
    @property
    def time(self) -> float:
        """Simulated time [s] since the last reset."""
        return float(self.data.time)

    def reset(self, keyframe: str | None = HOME_KEYFRAME, q: np.ndarray | None = None) -> None:
        """Reset the simulation to ``keyframe`` (or the model's default), then to joint
        positions ``q`` [rad or m] if given; velocities and time zero."""
        mujoco = self.mujoco
        with self.lock:
            try:
                key_id = self.model.keyframe(keyframe).id if keyframe is not None else -1
            except KeyError:
                key_id = -1
            if key_id >= 0:
                mujoco.mj_resetDataKeyframe(self.model, self.data, key_id)
            else:
                mujoco.mj_resetData(self.model, self.data)
            if q is not None:
                self.data.qpos[self.qpos_adr] = np.asarray(q, dtype=float)
            self.data.ctrl[:] = 0.0
            mujoco.mj_forward(self.model, self.data)

    def joint_positions(self) -> np.ndarray:
        """Robot joint positions q (n,) [rad or m]."""
        return self.data.qpos[self.qpos_adr].copy()

    def joint_velocities(self) -> np.ndarray:
        """Robot joint velocities (n,) [rad/s or m/s]."""
        return self.data.qvel[self.dof_adr].copy()

    def set_velocity_targets(self, qdot: np.ndarray) -> None:
        """Velocity actuator set-points (n,) [rad/s or m/s] (no checks: use MujocoArm)."""
        self.data.ctrl[self.actuator_ids] = qdot

    def step(self, n: int = 1) -> None:
        """Advance the physics by ``n`` time steps (caller holds the lock if threaded)."""
        self.mujoco.mj_step(self.model, self.data, nstep=int(n))

    def sync_kinematics(self) -> None:
        """Recompute poses (bodies, sites, cameras) for the current qpos: mj_step leaves
        them at the state before its last integration."""
        self.mujoco.mj_kinematics(self.model, self.data)
        self.mujoco.mj_camlight(self.model, self.data)

    def warnings(self) -> dict[str, int]:
        """Simulator warnings raised since the last reset: name -> count (empty if none)."""
        out = {}
        if not any(self.data.warning[i].number for i in range(len(self.data.warning))):
            return out
        for name, w in self.mujoco.mjtWarning.__members__.items():
            if name == "mjNWARNING":
                continue
            count = int(self.data.warning[int(w)].number)
            if count:
                out[name] = count
        return out

    # ------------------------------------------------------------------ geometry (MuJoCo side)
    def camera_pose(self) -> tuple[np.ndarray, np.ndarray]:
        """World-from-optical-frame (R (3,3), p (3,) [m]) from MuJoCo's ``camera_optical`` site
        (after :meth:`sync_kinematics`)."""
        s = self.camera_site_id
        return self.data.site_xmat[s].reshape(3, 3).copy(), self.data.site_xpos[s].copy()

    def dot_positions(self) -> np.ndarray:
        """(4, 3) world positions [m] of the target dots target_dot0..3."""
        return self.data.site_xpos[self.dot_site_ids].copy()

    def target_pose(self) -> tuple[np.ndarray, np.ndarray]:
        """World-from-target (R (3,3), p (3,) [m]) of the ``target`` site on the plate's face:
        its z is the plate normal pointing away from the side the dots are printed on
        (after :meth:`sync_kinematics`)."""
        s = self.target_site_id
        return self.data.site_xmat[s].reshape(3, 3).copy(), self.data.site_xpos[s].copy()

    def camera_fovy(self) -> float:
        """Vertical field of view [deg] of the eye_in_hand camera."""
        return float(self.model.cam_fovy[self.camera_id])

    def __repr__(self) -> str:
        return f"SimWorld({self.robot_name!r}, t={self.time:.3f} s)"
