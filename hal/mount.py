"""The camera mount as data: where the camera's optical frame sits on the flange (the hand-eye transform).

The robot model (MJCF) places the site ``camera_optical`` in the body that carries the camera, the
*flange* (``camera_link`` on the UR5e, ``afma6_camera`` on the gantry). On a real cell that
placement is measured (``vservo calibrate hand-eye``) and written as a small JSON file, which
:class:`hal.robot.RobotModel` loads over the MJCF's site::

    {"format": "vservo-camera-mount/1", "robot": "ur5e", "parent": "camera_link",
     "translation_m": [0.0, 0.0, 0.06], "rotation_quat_wxyz": [1.0, 0.0, 0.0, 0.0],
     "measured": {"method": "park", "stations": 15, "scatter_m": 0.0003}}

``robot`` names the model it belongs to (a name of ``sim/models`` or a path, relative to the
mount file), so ``--robot-model mount.json`` means "that robot with this measured mount" to every
program taking ``--robot-model``. ``parent`` is the flange body, ``translation_m`` and
``rotation_quat_wxyz`` give flange_from_camera: P_flange = R P_camera + t [m]. ``measured`` is
free-form (how the mount was obtained).
"""

from __future__ import annotations

import json
import math
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from hal.errors import ModelError
from hal.files import read_json, write_json

MOUNT_FORMAT = "vservo-camera-mount/1"


def quat_to_matrix(q) -> np.ndarray:
    """Rotation matrix of a quaternion (w, x, y, z) (normalised first; Pinocchio's)."""
    import pinocchio as pin

    w, x, y, z = (float(v) for v in q)
    quat = pin.Quaternion(w, x, y, z)
    quat.normalize()
    return quat.matrix()


def matrix_to_quat(R) -> np.ndarray:
    """(w, x, y, z) unit quaternion, w >= 0, of a rotation matrix (Pinocchio's)."""
    import pinocchio as pin

    x, y, z, w = pin.Quaternion(np.asarray(R, dtype=float)).coeffs()
    q = np.array([w, x, y, z]) / math.sqrt(w * w + x * x + y * y + z * z)
    return q if q[0] >= 0 else -q


@dataclass(frozen=True)
class CameraMount:
    """flange_from_camera: ``rotation`` (3, 3) and ``translation`` (3,) [m] of the optical frame in
    the ``parent`` body's frame; ``robot``: the model it belongs to; ``measured``: how it was obtained."""

    parent: str
    rotation: np.ndarray
    translation: np.ndarray
    robot: str = ""
    measured: dict = field(default_factory=dict)

    def __post_init__(self) -> None:
        R = np.asarray(self.rotation, dtype=float)
        t = np.asarray(self.translation, dtype=float).reshape(-1)
        if R.shape != (3, 3) or t.shape != (3,) or not (np.all(np.isfinite(R)) and np.all(np.isfinite(t))):
            raise ModelError(f"a camera mount needs a finite 3x3 rotation and 3-vector, got shapes {R.shape} and {t.shape}")
        if not np.allclose(R.T @ R, np.eye(3), atol=1e-6) or np.linalg.det(R) < 0:
            raise ModelError("the camera mount's rotation is not a rotation matrix")
        object.__setattr__(self, "rotation", R)
        object.__setattr__(self, "translation", t)

    # ------------------------------------------------------------------ comparisons
    def difference(self, other: CameraMount) -> tuple[float, float]:
        """(translation distance [m], rotation angle [rad]) between two mounts."""
        from vision.geometry import rotation_angle  # numpy only

        return float(np.linalg.norm(self.translation - other.translation)), rotation_angle(self.rotation, other.rotation)

    def perturbed(self, translation_m: float, rotation_deg: float, seed: int = 0) -> CameraMount:
        """This mount moved by ``translation_m`` [m] in a random direction and turned by
        ``rotation_deg`` [deg] about a random axis (in the camera frame), reproducibly by ``seed``."""
        rng = np.random.default_rng(seed)
        direction = rng.normal(size=3)
        axis = rng.normal(size=3)
        import pinocchio as pin

        dR = pin.exp3(axis / np.linalg.norm(axis) * math.radians(rotation_deg))
        t = self.translation + translation_m * direction / np.linalg.norm(direction)
        note = {"perturbed_from": self.to_dict()["translation_m"], "translation_m": translation_m, "rotation_deg": rotation_deg, "seed": seed}
        return CameraMount(self.parent, self.rotation @ dR, t, self.robot, note)

    # ------------------------------------------------------------------ file
    def to_dict(self) -> dict:
        return {
            "format": MOUNT_FORMAT, "robot": self.robot, "parent": self.parent,
            "translation_m": [float(v) for v in self.translation],
            "rotation_quat_wxyz": [float(v) for v in matrix_to_quat(self.rotation)],
            "measured": self.measured,
        }  # fmt: skip

    @classmethod
    def from_dict(cls, data: dict, source: str = "mount") -> CameraMount:
        if not isinstance(data, dict) or data.get("format") != MOUNT_FORMAT:
            raise ModelError(f"not a camera mount file (expected \"format\": \"{MOUNT_FORMAT}\")", source)
        try:
            q = np.asarray(data["rotation_quat_wxyz"], dtype=float)
            t = np.asarray(data["translation_m"], dtype=float)
            parent = str(data["parent"])
        except KeyError as exc:
            raise ModelError(f"camera mount lacks {exc}", source) from None
        except (TypeError, ValueError) as exc:
            raise ModelError(f"camera mount: {exc}", source) from None
        if q.shape != (4,) or not np.all(np.isfinite(q)) or np.linalg.norm(q) < 1e-9:
            raise ModelError(f"rotation_quat_wxyz must be 4 finite numbers, not all zero, got {data['rotation_quat_wxyz']!r}", source)
        if abs(np.linalg.norm(q) - 1.0) > 1e-3:
            raise ModelError(f"rotation_quat_wxyz has norm {np.linalg.norm(q):.4f}, a unit quaternion is needed", source)
        if t.shape != (3,):
            raise ModelError(f"translation_m must be 3 numbers [m], got {data['translation_m']!r}", source)
        try:
            return cls(parent, quat_to_matrix(q), t, str(data.get("robot", "")), dict(data.get("measured") or {}))
        except ModelError as exc:
            raise ModelError(exc.reason, source) from None

    def save(self, path: str | Path) -> None:
        write_json(path, self.to_dict())

    @classmethod
    def load(cls, path: str | Path) -> CameraMount:
        return cls.from_dict(read_json(path, ModelError, "the camera mount"), str(path))


def is_mount_file(path: str | Path) -> bool:
    """Does ``path`` name an existing JSON file with the mount format tag?"""
    p = Path(path)
    if p.suffix.lower() != ".json" or not p.is_file():
        return False
    try:
        data = read_json(p, ValueError)
    except ValueError:
        return False
    return isinstance(data, dict) and data.get("format") == MOUNT_FORMAT
