"""What the controller reads each cycle: :class:`ControlInputs`."""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np


@dataclass(frozen=True)
class ControlInputs:
    """The inputs of one control cycle.

    - ``stamp`` [s]: time of the measurement (monotonic; the controller's events use it).
    - ``q`` (n,) joint positions [rad or m]; ``qdot_measured`` (n,) joint velocities
      [rad/s or m/s] (used to start the smoother at the first cycle).
    - ``features``: the current visual features, duck-typed like
      ``vision.pipeline.FeatureSet``: ``.s`` (6,) the features (x_g, y_g, α, a_n, s_x,
      s_y), ``.L`` (6, 6) their interaction matrix, optional ``.valid`` (bool) and
      ``.lost_reason`` (str).  ``None``, or ``valid`` False, means the target is lost:
      the controller ramps its command to zero and reports why.
    - ``camera_jacobian`` (6, n): maps q̇ to the camera twist in the camera frame
      (``hal.robot.RobotModel.camera_jacobian(q)``); may be None when no visual task is
      used.
    """

    stamp: float
    q: np.ndarray
    qdot_measured: np.ndarray | None = None
    features: Any = None
    camera_jacobian: np.ndarray | None = None
