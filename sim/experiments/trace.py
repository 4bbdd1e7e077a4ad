"""The trace of one run, shared by every experiment (``vservo reproduce``, ``vservo demo``):
its time series (:class:`RunRecord`) and its outcome (:class:`RunResult`), which the figures
(:mod:`sim.experiments.figures`) draw."""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import asdict, dataclass, field

import numpy as np

from controller.tasks import CLASSICAL_TASK
from vision.features import TASK_NAMES

#: the paper's tasks in push order (:data:`vision.features.TASK_NAMES`) are the columns of the
#: per-task series of :class:`RunRecord`
__all__ = [
    "LEVEL_NAMES", "OUTCOMES", "TASK_NAMES", "CameraView", "RunRecord", "RunResult", "pose_error",
    "velocity_continuity",
]  # fmt: skip
#: how a run ends
OUTCOMES = ("converged", "joint_limit", "wrong_pose", "target_lost", "timeout", "diverged")
#: the columns of :attr:`RunRecord.sigma_min`: the paper's four tasks, then classical servoing's one
LEVEL_NAMES = (*TASK_NAMES, CLASSICAL_TASK)


@dataclass(frozen=True)
class CameraView:
    """What the camera sees at one configuration (the paper's Fig. 4): ``uv`` (N, 2) the dots'
    pixels [px] in their physical order (from the camera model), the image size ``width`` x
    ``height`` [px] and ``image`` (height, width, 3) BGR uint8 when the camera renders, else None."""

    uv: np.ndarray
    width: int
    height: int
    image: np.ndarray | None = None


@dataclass
class RunRecord:
    """Time series of one run, one row per control cycle.

    ``t`` (N,) [s]; ``q`` (N, n); ``qdot`` (N, n) the velocity sent (jerk-limited);
    ``qdot_law`` (N, n) the law before smoothing; ``error`` (N, 6) e = s - s* (NaN when the
    target is lost); ``cost`` (N,) V(q); ``c1``, ``c2``, ``score`` (N, 4): the removal
    criteria of each paper task (columns in :data:`TASK_NAMES`, NaN when not in the stack
    or when the gradient is zero).

    Avoidance (:attr:`controller.servo.ServoController.avoidance`, NaN while the controller
    holds): ``gradient_norm`` (N,) ‖g‖ of the gradient the law used (eq. 38, dimensionless);
    ``projected_gradient_norm`` (N,) ‖P_k g‖, P_k the projector onto the null space of the
    whole stack (eq. 19), never above ‖g‖; ``band`` (N, n) the per-joint ρ of the law's
    avoidance band (fraction of each range; the fixed ρ unless ``band_growth`` widens it).
    ``sigma_min`` (N, 5): the smallest singular value of J̃_i = J_i P_{i-1} of each task's
    level in the stack (columns in :data:`LEVEL_NAMES`, NaN when not in the stack).
    """

    t: list = field(default_factory=list)
    q: list = field(default_factory=list)
    qdot: list = field(default_factory=list)
    qdot_law: list = field(default_factory=list)
    error: list = field(default_factory=list)
    cost: list = field(default_factory=list)
    c1: list = field(default_factory=list)
    c2: list = field(default_factory=list)
    score: list = field(default_factory=list)
    gradient_norm: list = field(default_factory=list)
    projected_gradient_norm: list = field(default_factory=list)
    band: list = field(default_factory=list)
    sigma_min: list = field(default_factory=list)

    def arrays(self) -> dict[str, np.ndarray]:
        return {k: np.asarray(v, dtype=float) for k, v in asdict(self).items()}


@dataclass
class RunResult:
    """One run: which robot and controller, its time series (``record``) and how it ended.

    ``outcome`` is one of :data:`OUTCOMES` (``vservo reproduce``'s module doc says when);
    ``events`` the stack events as records (:meth:`controller.servo.StackEvent` records);
    ``continuity`` the velocity jumps at the events (:func:`velocity_continuity`).
    ``features`` the interaction matrices the vision pipeline computed ("exact", or "paper":
    the paper's approximations with an a-priori depth, :func:`vision.features.moment_features`);
    ``damping_threshold`` σ_d of the law's pseudo-inverse; ``start_view`` and ``goal_view``
    the camera's view at the start and at the goal (:class:`CameraView`, the paper's Fig. 4);
    ``limit_crossings`` (a run with the joint limits ignored) each time a joint crossed one of
    the real limits: time, joint, side and the stack then.
    The figures (:mod:`sim.experiments.figures`) draw it; :meth:`summary` is its JSON form.
    A run that does not measure something (the demo measures no limit margins) leaves the
    default."""

    robot: str
    variant: str
    joint_names: tuple[str, ...]
    q_min: np.ndarray
    q_max: np.ndarray
    rho: float
    record: RunRecord
    outcome: str = "timeout"
    events: list[dict] = field(default_factory=list)
    failed_task: str | None = None
    final_error: float = math.nan
    converge_time_s: float | None = None
    min_limit_margin: dict[str, float] = field(default_factory=dict)
    min_limit_margin_normalised: dict[str, float] = field(default_factory=dict)
    limit_joint: str | None = None
    limit_time_s: float | None = None
    detail: str = ""
    duration_s: float = 0.0
    wall_time_s: float = 0.0
    continuity: dict[str, float | None] = field(default_factory=dict)
    depth_fallbacks: int = 0
    pose_error_m: float = math.nan
    pose_error_rad: float = math.nan
    features: str = "exact"
    damping_threshold: float | None = None
    start_view: CameraView | None = None
    goal_view: CameraView | None = None
    limit_crossings: list[dict] = field(default_factory=list)

    @property
    def label(self) -> str:
        """The variant, and the feature mode when it is not the default: "full (paper features)"."""
        return self.variant if self.features == "exact" else f"{self.variant} ({self.features} features)"

    def summary(self) -> dict:
        return {
            "robot": self.robot,
            "variant": self.variant,
            "features": self.features,
            "outcome": self.outcome,
            "failed_task": self.failed_task,
            "events": self.events,
            "final_error": self.final_error,
            "converge_time_s": self.converge_time_s,
            "min_limit_margin": self.min_limit_margin,
            "min_limit_margin_normalised": self.min_limit_margin_normalised,
            "limit_joint": self.limit_joint,
            "limit_time_s": self.limit_time_s,
            "detail": self.detail,
            "simulated_s": self.duration_s,
            "wall_time_s": self.wall_time_s,
            "velocity_continuity": self.continuity,
            "depth_prior_fallback_frames": self.depth_fallbacks,
            "pose_error_m": self.pose_error_m,
            "pose_error_rad": self.pose_error_rad,
            "limit_crossings": self.limit_crossings,
        }


def pose_error(pose, reference) -> tuple[float, float]:
    """(distance [m], rotation angle [rad]) between two poses given as (R (3, 3), p (3,))."""
    (R, p), (R_ref, p_ref) = pose, reference
    cos = (np.trace(np.asarray(R_ref).T @ np.asarray(R)) - 1.0) / 2.0
    return float(np.linalg.norm(np.asarray(p) - np.asarray(p_ref))), float(np.arccos(np.clip(cos, -1.0, 1.0)))


def velocity_continuity(record: RunRecord, events: Sequence[dict]) -> dict[str, float | None]:
    """Continuity of the joint velocity at the stack events (docs/method.md §2).

    For the law (``qdot_law``, stack + gradient + continuity term, before smoothing) and the
    velocity sent (``qdot``, after the jerk-limited smoother): the largest change over one
    control cycle around a stack event (an event decided at cycle k takes effect from cycle
    k + 1; the initial pushes at t = 0 start from rest and are skipped), and the 99th
    percentile of the per-cycle change over the whole run, both the max over joints
    [rad/s or m/s]."""
    out: dict[str, float | None] = {}
    t = np.asarray(record.t)
    for key in ("qdot_law", "qdot"):
        v = np.asarray(getattr(record, key))
        if len(v) < 2:
            out[f"{key}_jump_at_events"], out[f"{key}_change_p99"] = None, 0.0
            continue
        change = np.max(np.abs(np.diff(v, axis=0)), axis=1)  # change[k] = |v[k+1] - v[k]|
        jumps = []
        for ev in events:
            if ev["time_s"] <= t[0] + 1e-9:
                continue
            k = int(np.searchsorted(t, ev["time_s"] - 1e-9))
            window = change[max(k - 1, 0) : min(k + 2, len(change))]
            if window.size:
                jumps.append(float(window.max()))
        out[f"{key}_jump_at_events"] = max(jumps) if jumps else None
        out[f"{key}_change_p99"] = float(np.percentile(change, 99))
    return out
