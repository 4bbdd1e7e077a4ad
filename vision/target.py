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
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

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
        return {"width": self.width, "height": self.height, "dot_radius": self.dot_radius}

    @classmethod
    def from_dict(cls, data: dict) -> TargetModel:
        return cls(float(data["width"]), float(data["height"]), float(data.get("dot_radius", 0.012)))
