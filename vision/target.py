"""The servoing target: a flat rectangle of four white dots on a dark plate.

Target frame (same layout as the camera's optical frame, so that a camera-from-target pose with
R = I, t = (0, 0, Z) sees the target fronto-parallel, centred and upright): origin at the
rectangle's centre, x along the long side (``width``, to the right in an upright view), y along
the short side (``height``, downwards in an upright view), z normal to the plate pointing *into*
it, away from the viewer.  The dots lie in the z = 0 plane, in this fixed order::

    0 (-w/2, -h/2) ---- 1 (+w/2, -h/2)        0 -> 1 is a long edge,
    |                                  |        the order is clockwise as seen by the camera
    3 (-w/2, +h/2) ---- 2 (+w/2, +h/2)        (increasing atan2(v, u) in the image),
                                               the diagonal (0, 2) is the one used for alpha.

The simulator puts sites ``target_dot0..3`` at :attr:`TargetModel.points`.

As data (a target file, and the ``target`` of a desired-features file written by ``vservo
teach``, which ``vservo vision`` reads), the dots' centres in the target frame [m], in the order
above, and their diameter [m]::

    {"format": "vservo-target/1", "dots_m": [[-0.10, -0.07], [0.10, -0.07], [0.10, 0.07], [-0.10, 0.07]],
     "dot_diameter_m": 0.024}

The dots must be the corners of a rectangle centred on the target frame's origin, its long side
along x, in that order (what the labelling and the pose rely on); anything else is refused with
the reason.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np

from hal.files import read_json, write_json
from vision.exceptions import VisionError


@dataclass(frozen=True)
class TargetModel:
    """Rectangle of four dots.  width, height: centre-to-centre distances [m]; dot_radius [m]."""

    width: float = 0.20
    height: float = 0.14
    dot_radius: float = 0.012

    def __post_init__(self) -> None:
        if not (self.width > 0 and self.height > 0 and self.dot_radius > 0):
            raise VisionError(f"target sizes must be > 0: {self}")
        if self.width < self.height:
            raise VisionError(f"target width (long side) must be >= height: {self.width} < {self.height}")
        if 2 * self.dot_radius >= self.height:
            raise VisionError(f"dots of radius {self.dot_radius} m overlap on a {self.height} m side")

    @property
    def points(self) -> np.ndarray:
        """(4, 3) dot centres in the target frame [m], in the documented order."""
        w, h = self.width / 2.0, self.height / 2.0
        return np.array([[-w, -h, 0.0], [w, -h, 0.0], [w, h, 0.0], [-w, h, 0.0]])

    @property
    def count(self) -> int:
        return 4

    def to_dict(self) -> dict:
        """The documented target format (module docstring)."""
        return {"format": TARGET_FORMAT, "dots_m": self.points[:, :2].tolist(), "dot_diameter_m": 2.0 * self.dot_radius}

    @classmethod
    def from_dict(cls, data: dict, source: str = "target") -> TargetModel:
        """From the documented format (or the older ``width``, ``height``, ``dot_radius`` [m])."""
        if not isinstance(data, dict):
            raise VisionError(f"{source}: a target is a JSON object")
        if "dots_m" not in data:
            try:
                return cls(float(data["width"]), float(data["height"]), float(data.get("dot_radius", 0.012)))
            except (KeyError, TypeError, ValueError) as exc:
                raise VisionError(f"{source}: a target needs dots_m and dot_diameter_m ({exc})") from None
        if data.get("format", TARGET_FORMAT) != TARGET_FORMAT:
            raise VisionError(f"{source}: target format {data.get('format')!r}, this code reads {TARGET_FORMAT!r}")
        try:
            dots = np.asarray(data["dots_m"], dtype=float)
            diameter = float(data["dot_diameter_m"])
        except (KeyError, TypeError, ValueError) as exc:
            raise VisionError(f"{source}: bad or missing target field: {exc}") from None
        if dots.shape != (4, 2) or not np.all(np.isfinite(dots)):
            raise VisionError(f"{source}: dots_m must be 4 [x, y] pairs [m], got shape {dots.shape}")
        w, h = dots[1, 0] - dots[0, 0], dots[3, 1] - dots[0, 1]
        try:
            rectangle = cls(float(w), float(h), diameter / 2.0) if w > 0 and h > 0 and diameter > 0 else None
        except VisionError as exc:
            raise VisionError(f"{source}: {exc}") from None
        if rectangle is None or not np.allclose(rectangle.points[:, :2], dots, atol=1e-6):
            raise VisionError(
                f"{source}: the dots must be the corners of a rectangle centred on the target's origin, in the order "
                "(-w/2,-h/2) (w/2,-h/2) (w/2,h/2) (-w/2,h/2) with w >= h, and a diameter > 0 (vision/target.py)"
            )
        return rectangle

    def save(self, path: str | Path) -> None:
        write_json(path, self.to_dict())

    @classmethod
    def load(cls, path: str | Path) -> TargetModel:
        return cls.from_dict(read_json(path, VisionError, "the target file"), str(path))

    def describe(self) -> str:
        return f"4 dots of {2000 * self.dot_radius:g} mm at the corners of {1000 * self.width:g} x {1000 * self.height:g} mm"


TARGET_FORMAT = "vservo-target/1"
