"""Tasks of the stack: an error e (m,) and its Jacobian J = ∂e/∂q (m, n).

A task is a small object with a ``name``, a gain λ [1/s] (its desired rate is
ė* = -λ e, so e decays as e^{-λt} once the task has the freedom it needs) and
``evaluate(inputs) -> (e, J)`` on a :class:`controller.inputs.ControlInputs`.

- :class:`FeatureTask`: rows of the visual features, e = s[rows] - s*[rows] and
  J = L[rows] · camera_jacobian (the paper's L · cVe · eJe); the error of α (row 2) is
  wrapped to (-π/2, π/2] because the target rectangle is symmetric under a half turn.
- :class:`PostureTask`: joints towards a reference posture, e = q[joints] - q*[joints].

Example::

    tasks = paper_tasks(s_star, gain=0.5)      # centre, alpha, area, third_order
    e, J = tasks[0].evaluate(inputs)           # (2,), (2, n)
"""

from __future__ import annotations

import math
from abc import ABC, abstractmethod
from collections.abc import Sequence

import numpy as np

from controller.exceptions import ConfigError, ControllerError, ShapeError
from controller.inputs import ControlInputs

#: Feature order of a feature set (vision.features.FEATURE_NAMES).
FEATURE_NAMES = ("x_g", "y_g", "alpha", "a_n", "s_x", "s_y")
#: Row of the angle α, whose error is wrapped to (-π/2, π/2].
ALPHA_ROW = 2
#: The paper's push order: name -> rows of the feature set.
PAPER_TASK_ROWS: tuple[tuple[str, tuple[int, ...]], ...] = (
    ("centre", (0, 1)),
    ("alpha", (2,)),
    ("area", (3,)),
    ("third_order", (4, 5)),
)


class FeaturesUnavailable(ControllerError):
    """The visual features cannot be used this cycle (target lost, invalid, missing)."""

    def __init__(self, reason: str) -> None:
        self.reason = str(reason)
        super().__init__(f"visual features unavailable: {self.reason}")


def wrap_half_turn(angle):
    """Wrap an angle [rad] (scalar or array) to (-π/2, π/2]."""
    if isinstance(angle, (float, int)):
        return angle - math.pi * math.ceil(angle / math.pi - 0.5)
    return angle - math.pi * np.ceil(np.asarray(angle) / math.pi - 0.5)


class Task(ABC):
    """A task of the stack: ``name``, gain λ [1/s] and :meth:`evaluate`.

    Subclasses define ``dim`` (rows m) and ``evaluate``.
    """

    def __init__(self, name: str, gain: float) -> None:
        if not name:
            raise ConfigError("name", name, "a task needs a non-empty name")
        if not (gain > 0.0 and math.isfinite(gain)):
            raise ConfigError(f"{name}.gain", gain, "the gain λ must be positive and finite [1/s]")
        self.name = str(name)
        self.gain = float(gain)

    @property
    @abstractmethod
    def dim(self) -> int:
        """Number of rows m of e and J."""

    @abstractmethod
    def evaluate(self, inputs: ControlInputs) -> tuple[np.ndarray, np.ndarray]:
        """``(e (m,), J (m, n))`` at these inputs; raises FeaturesUnavailable if impossible."""

    def __repr__(self) -> str:
        return f"{type(self).__name__}({self.name!r}, gain={self.gain})"


def _feature_arrays(inputs: ControlInputs) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    feats = inputs.features
    if feats is None:
        raise FeaturesUnavailable("no feature set")
    if not getattr(feats, "valid", True):
        raise FeaturesUnavailable(getattr(feats, "lost_reason", None) or "feature set marked invalid")
    if inputs.camera_jacobian is None:
        raise FeaturesUnavailable("no camera Jacobian")
    s = np.asarray(feats.s, dtype=float)
    lmat = np.asarray(feats.L, dtype=float)
    jc = np.asarray(inputs.camera_jacobian, dtype=float)
    if s.shape != (6,) or lmat.shape != (6, 6) or jc.ndim != 2 or jc.shape[0] != 6:
        raise FeaturesUnavailable(
            f"bad shapes: s {s.shape} (want (6,)), L {lmat.shape} (want (6, 6)), "
            f"camera_jacobian {jc.shape} (want (6, n))"
        )
    return s, lmat, jc


class FeatureTask(Task):
    """Rows ``rows`` of the visual features towards ``s_star`` (6,).

    e = s[rows] - s*[rows] (α wrapped to (-π/2, π/2]); J = L[rows] @ camera_jacobian
    (m, n).  Units: those of the features (normalised image coordinates, [rad] for α,
    [m] for a_n).
    """

    def __init__(self, name: str, rows: Sequence[int], s_star: Sequence[float], gain: float = 0.5) -> None:
        super().__init__(name, gain)
        rows = tuple(int(r) for r in rows)
        if not rows or any(r < 0 or r > 5 for r in rows) or len(set(rows)) != len(rows):
            raise ConfigError(f"{name}.rows", rows, "rows must be distinct indices in 0..5")
        s_star = np.asarray(s_star, dtype=float).reshape(-1)
        if s_star.shape != (6,):
            raise ShapeError(f"{name}.s_star", "(6,)", s_star.shape)
        self.rows = rows
        self.s_star = s_star
        contiguous = rows == tuple(range(rows[0], rows[0] + len(rows)))
        self._index = slice(rows[0], rows[0] + len(rows)) if contiguous else list(rows)
        self._alpha_pos = rows.index(ALPHA_ROW) if ALPHA_ROW in rows else None

    @property
    def dim(self) -> int:
        return len(self.rows)

    def evaluate(self, inputs: ControlInputs) -> tuple[np.ndarray, np.ndarray]:
        s, lmat, jc = _feature_arrays(inputs)
        return self.error_and_jacobian(s, lmat @ jc)

    def error_and_jacobian(self, s: np.ndarray, feature_jacobian: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(e, J) from the features ``s`` (6,) and ``feature_jacobian`` = L @ camera_jacobian (6, n)."""
        idx = self._index
        e = s[idx] - self.s_star[idx]
        if self._alpha_pos is not None:
            e[self._alpha_pos] = wrap_half_turn(float(e[self._alpha_pos]))
        return e, feature_jacobian[idx]


class PostureTask(Task):
    """Joints ``joints`` towards the posture ``q_target`` (n,): e = q[joints] - q*[joints].

    J is the selection matrix (m, n).  Units: [rad] or [m].
    """

    def __init__(self, name: str, q_target: Sequence[float], joints: Sequence[int] | None = None, gain: float = 0.5) -> None:
        super().__init__(name, gain)
        q_target = np.asarray(q_target, dtype=float).reshape(-1)
        n = q_target.shape[0]
        joints = tuple(range(n)) if joints is None else tuple(int(j) for j in joints)
        if not joints or any(j < 0 or j >= n for j in joints) or len(set(joints)) != len(joints):
            raise ConfigError(f"{name}.joints", joints, f"joints must be distinct indices in 0..{n - 1}")
        self.q_target = q_target
        self.joints = joints
        self._selection = np.eye(n)[list(joints)]

    @property
    def dim(self) -> int:
        return len(self.joints)

    def evaluate(self, inputs: ControlInputs) -> tuple[np.ndarray, np.ndarray]:
        q = np.asarray(inputs.q, dtype=float)
        if q.shape != self.q_target.shape:
            raise ShapeError("q", str(self.q_target.shape), q.shape)
        idx = list(self.joints)
        return q[idx] - self.q_target[idx], self._selection


def paper_tasks(s_star: Sequence[float], gain: float = 0.5, gains: dict[str, float] | None = None) -> list[FeatureTask]:
    """The paper's four visual tasks in push order: centre (x_g, y_g), alpha, area (a_n),
    third_order (s_x, s_y); ``gains`` overrides λ per task name."""
    gains = gains or {}
    return [FeatureTask(name, rows, s_star, gains.get(name, gain)) for name, rows in PAPER_TASK_ROWS]


def classical_task(s_star: Sequence[float], gain: float = 0.5, name: str = "all_features") -> FeatureTask:
    """Classical visual servoing: the six feature rows as one task."""
    return FeatureTask(name, range(6), s_star, gain)
