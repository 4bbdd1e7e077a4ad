"""The simulated calibration cell: the arm, its camera and a board laid on the target, with ground truth.

:class:`SimCalibrationCell` is what ``vservo calibrate ... --simulate`` runs against: a
:class:`sim.world.SimWorld` with the board (:mod:`sim.board`), the eye-in-hand camera rendered
offscreen (EGL, no fallback: a calibration needs images), Gaussian image noise of ``noise`` grey
levels, optionally the simulated camera moved to another mount than the robot model's (the
truth a hand-eye calibration must find). The truth: :attr:`truth` (the camera's intrinsics,
MuJoCo's pinhole) and :attr:`true_mount` (where the simulated camera sits on the flange).
"""

from __future__ import annotations

import numpy as np

from sim.board import world_from_board
from sim.camera import SimCamera
from sim.world import SimWorld
from vision.calibration import CalibrationBoard

#: a view's joints must be this far inside every joint range [rad or m]
VIEW_JOINT_MARGIN = 0.05


def add_noise(image: np.ndarray, sigma: float, rng: np.random.Generator) -> np.ndarray:
    """``image`` (uint8) with Gaussian noise of ``sigma`` grey levels, rounded and clipped."""
    if sigma <= 0:
        return image
    noisy = image.astype(np.float32) + rng.normal(0.0, sigma, image.shape).astype(np.float32)
    return np.clip(np.rint(noisy), 0, 255).astype(np.uint8)


class SimCalibrationCell:
    """See the module docstring. ``robot``: a ``--robot-model`` value; ``true_mount``: a
    :class:`hal.mount.CameraMount` for the simulated camera (default: the model's)."""

    def __init__(self, robot: str, board: CalibrationBoard, *, width: int = 640, height: int = 480,
                 noise: float = 2.0, seed: int = 0, true_mount=None) -> None:  # fmt: skip
        self.board = board
        self.world = SimWorld(robot, rendering=True, board=board)
        if true_mount is not None:
            self.world.place_camera(true_mount)
        self.camera = SimCamera(self.world, "rendered", width, height, fallback=False)
        self.noise = float(noise)
        self.rng = np.random.default_rng(seed)

    @property
    def truth(self):
        """The simulated camera's intrinsics (:class:`vision.camera.CameraIntrinsics`)."""
        return self.camera.intrinsics

    @property
    def true_mount(self):
        """Where the simulated camera sits on the flange (:class:`hal.mount.CameraMount`)."""
        return self.world.robot.mount

    def joints_for_view(self, R_board_camera, t_board_camera) -> np.ndarray | None:
        """Joint positions that put the camera at board_from_camera (R, t [m]) (from the home
        pose), or None when out of reach or within :data:`VIEW_JOINT_MARGIN` of a joint limit."""
        robot = self.world.robot
        R_wb, p_wb = world_from_board(self.world, self.board)
        q = robot.solve_camera_pose(R_wb @ R_board_camera, R_wb @ t_board_camera + p_wb, robot.q_home)
        if q is None or np.any(q < robot.q_min + VIEW_JOINT_MARGIN) or np.any(q > robot.q_max - VIEW_JOINT_MARGIN):
            return None
        return q

    def teleport(self, q) -> None:
        """Put the arm at rest at ``q`` (views for the intrinsics: no motion needed)."""
        self.world.reset(q=np.asarray(q, dtype=float))

    def image(self) -> np.ndarray:
        """A rendered BGR image of the current state, with the noise."""
        _stamp, image = self.camera.read()
        return add_noise(image, self.noise, self.rng)

    def close(self) -> None:
        self.camera.close()
