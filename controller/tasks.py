"""Tasks of the stack: an error e (m,) and its Jacobian J = ∂e/∂q (m, n).

A task is a small object with a ``name``, a gain λ [1/s] (its desired rate is
ė* = -λ e, so e decays as e^{-λt} once the task has the freedom it needs) and
``evaluate(inputs) -> (e, J)`` on a :class:`controller.inputs.ControlInputs`.

- :class:`FeatureTask`: rows of the visual features, e = s[rows] - s*[rows] and
  J = L[rows] · camera_jacobian (the paper's L · cVe · eJe); the error of α is wrapped by
  :func:`vision.features.wrap_alpha` (the one α wrapping; its interval is
  :data:`vision.features.ALPHA_WRAP_PERIOD`).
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
from vision.features import ALPHA_INDEX, FEATURE_NAMES, TASK_ROWS, wrap_alpha

__all__ = [
    "ALPHA_INDEX",
    "CLASSICAL_TASK",
    "FEATURE_NAMES",
    "N_FEATURES",
    "FeatureTask",
    "FeaturesUnavailable",
    "PostureTask",
    "StackedTasks",
    "Task",
    "classical_task",
    "feature_arrays",
    "paper_tasks",
]


#: Number of visual features (:data:`vision.features.FEATURE_NAMES`).
N_FEATURES = len(FEATURE_NAMES)
_S_SHAPE, _L_SHAPE = (N_FEATURES,), (N_FEATURES, N_FEATURES)
#: Name of the one task of classical servoing (:func:`classical_task`): the six feature rows.
CLASSICAL_TASK = "all_features"


class FeaturesUnavailable(ControllerError):
    """The visual features cannot be used this cycle (target lost, invalid, missing)."""

    def __init__(self, reason: str) -> None:
        self.reason = str(reason)
        super().__init__(f"visual features unavailable: {self.reason}")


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


def feature_arrays(inputs: ControlInputs) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(s (6,), L (6, 6), camera_jacobian (6, n)) of ``inputs`` as float arrays; raises
    :class:`FeaturesUnavailable` (with the reason) when they cannot be used."""
    feats = inputs.features
    if feats is None:
        raise FeaturesUnavailable("no feature set")
    if not getattr(feats, "valid", True):
        raise FeaturesUnavailable(getattr(feats, "lost_reason", None) or "feature set marked invalid")
    jc = inputs.camera_jacobian
    if jc is None:
        raise FeaturesUnavailable("no camera Jacobian")
    s = np.asarray(feats.s, float)
    lmat = np.asarray(feats.L, float)
    jc = np.asarray(jc, float)
    if s.shape != _S_SHAPE or lmat.shape != _L_SHAPE or jc.ndim != 2 or jc.shape[0] != 6:
        k = N_FEATURES
        raise FeaturesUnavailable(
            f"bad shapes: s {s.shape} (want ({k},)), L {lmat.shape} (want ({k}, {k})), "
            f"camera_jacobian {jc.shape} (want (6, n))"
        )
    return s, lmat, jc


class FeatureTask(Task):
    """Rows ``rows`` of the visual features (:data:`FEATURE_NAMES`) towards ``s_star`` (6,).

    e = s[rows] - s*[rows] (α wrapped, :func:`vision.features.wrap_alpha`);
    J = L[rows] @ camera_jacobian (m, n).  Units: those of the features (normalised image
    coordinates, [rad] for α, [m] for a_n).
    """

    def __init__(self, name: str, rows: Sequence[int], s_star: Sequence[float], gain: float = 0.5) -> None:
        super().__init__(name, gain)
        rows = tuple(int(r) for r in rows)
        if not rows or any(r < 0 or r >= N_FEATURES for r in rows) or len(set(rows)) != len(rows):
            raise ConfigError(f"{name}.rows", rows, f"rows must be distinct indices in 0..{N_FEATURES - 1}")
        s_star = np.asarray(s_star, dtype=float).reshape(-1)
        if s_star.shape != (N_FEATURES,):
            raise ShapeError(f"{name}.s_star", f"({N_FEATURES},)", s_star.shape)
        self.rows = rows
        self.s_star = s_star
        contiguous = rows == tuple(range(rows[0], rows[0] + len(rows)))
        self._index = slice(rows[0], rows[0] + len(rows)) if contiguous else list(rows)
        self._alpha_pos = rows.index(ALPHA_INDEX) if ALPHA_INDEX in rows else None

    @property
    def dim(self) -> int:
        return len(self.rows)

    def evaluate(self, inputs: ControlInputs) -> tuple[np.ndarray, np.ndarray]:
        s, lmat, jc = feature_arrays(inputs)
        return self.error_and_jacobian(s, lmat.dot(jc))

    def error_and_jacobian(
        self, s: np.ndarray, feature_jacobian: np.ndarray, alpha_error: float | None = None
    ) -> tuple[np.ndarray, np.ndarray]:
        """(e, J) from the features ``s`` (6,) and ``feature_jacobian`` = L @ camera_jacobian
        (6, n); ``alpha_error`` [rad], when given, is α's error (on the branch the controller
        chose, :mod:`controller.alpha_branch`) instead of the wrapped s - s*."""
        idx = self._index
        e = s[idx] - self.s_star[idx]
        if self._alpha_pos is not None:
            e[self._alpha_pos] = wrap_alpha(float(e[self._alpha_pos])) if alpha_error is None else alpha_error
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
    """The paper's four visual tasks in push order (:data:`vision.features.TASK_ROWS`):
    centre (x_g, y_g), alpha, area (a_n), third_order (s_x, s_y); ``gains`` overrides λ
    [1/s] per task name."""
    gains = gains or {}
    return [FeatureTask(name, rows, s_star, gains.get(name, gain)) for name, rows in TASK_ROWS.items()]


def classical_task(s_star: Sequence[float], gain: float = 0.5, name: str = CLASSICAL_TASK) -> FeatureTask:
    """Classical visual servoing: the six feature rows as one task."""
    return FeatureTask(name, range(N_FEATURES), s_star, gain)


def row_slices(sizes: Sequence[int]) -> tuple[slice, ...]:
    """The rows of each task in a stack of tasks of ``sizes`` rows (priority order)."""
    out, start = [], 0
    for m in sizes:
        out.append(slice(start, start + m))
        start += m
    return tuple(out)


class StackedTasks:
    """The layout of a stack of tasks (priority order): ``names``, ``sizes`` m_i,
    ``bounds`` (the rows of each task in the stacked e and J), ``gains`` λ_i [1/s] and
    ``neg_row_gains`` (M,) -λ of each row (ė* = -λ e, stacked).

    When every task is a :class:`FeatureTask`, :meth:`gather` makes the stacked e and J
    at once from the features (one index of s and of L @ camera_jacobian, α wrapped):
    the same values as the tasks' own :meth:`FeatureTask.error_and_jacobian`."""

    def __init__(self, tasks: Sequence[Task]) -> None:
        self.names = tuple(t.name for t in tasks)
        self.sizes = tuple(t.dim for t in tasks)
        self.bounds = row_slices(self.sizes)
        self.gains = tuple(t.gain for t in tasks)
        self.neg_row_gains = -np.repeat(self.gains, self.sizes) if tasks else np.zeros(0)
        self._starts = np.cumsum((0, *self.sizes[:-1])) if tasks else np.zeros(0, dtype=int)
        self.features = bool(tasks) and all(isinstance(t, FeatureTask) for t in tasks)
        if self.features:
            rows = [r for t in tasks for r in t.rows]
            contiguous = rows == list(range(rows[0], rows[0] + len(rows)))
            whole = contiguous and rows[0] == 0 and len(rows) == N_FEATURES  # every row, in order
            self._index = None if whole else slice(rows[0], rows[0] + len(rows)) if contiguous else np.array(rows)
            self._s_star = np.concatenate([t.s_star[list(t.rows)] for t in tasks])
            self._alpha = tuple(k for k, r in enumerate(rows) if r == ALPHA_INDEX)

    def adaptive_rates(self, err: np.ndarray, ratio: float, scale: float) -> np.ndarray:
        """ė* = -λ_i(x_i) e (M,) with the adaptive gain λ_i(x) = λ_i (1 + (ratio - 1)
        e^{-x / scale}), x_i = max |e_i| of each task (``ServoConfig.gain_rule``, ViSP's
        vpAdaptiveGain)."""
        x = np.maximum.reduceat(np.abs(err), self._starts) if err.size else err
        boost = 1.0 + (ratio - 1.0) * np.exp(-x / scale)
        return self.neg_row_gains * np.repeat(boost, self.sizes) * err

    def gather(
        self, s: np.ndarray, feature_jacobian: np.ndarray, alpha_error: float | None = None
    ) -> tuple[np.ndarray, np.ndarray]:
        """(e (M,), J (M, n)) of a stack of FeatureTasks from the features ``s`` (6,) and
        ``feature_jacobian`` = L @ camera_jacobian (6, n); ``alpha_error`` as in
        :meth:`FeatureTask.error_and_jacobian`."""
        idx = self._index
        if idx is None:
            err, jac = s - self._s_star, feature_jacobian
        else:
            err, jac = s[idx] - self._s_star, feature_jacobian[idx]
        for k in self._alpha:
            err[k] = wrap_alpha(float(err[k])) if alpha_error is None else alpha_error
        return err, jac
