"""Joint-limit avoidance by projected gradient (paper eq. 17-19, 37-38).

Joint i has the range [q_i^min, q_i^max] of width Δq_i.  Avoidance starts at the
thresholds q̄_i^min = q_i^min + ρ Δq_i and q̄_i^max = q_i^max - ρ Δq_i::

    V(q) = ½ Σ_i δ_i² / Δq_i        (eq. 37)
    g_i  = ∂V/∂q_i = δ_i / Δq_i      (eq. 38)

with δ_i = q_i - q̄_i^min below the lower threshold, q_i - q̄_i^max above the upper one
and 0 in between.  V has the units of q ([rad] or [m]); g is dimensionless.  The
controller adds -κ P_k g to the stack's velocity (eq. 19), P_k the projector onto the
null space of the stack.
"""

from __future__ import annotations

import numpy as np

from controller.exceptions import ConfigError, ShapeError


class JointLimitCost:
    """V(q) and its gradient for fixed limits; precomputes the thresholds (fast path).

    ``q_min``, ``q_max`` (n,) [rad or m], ``rho`` ∈ [0, ½].
    """

    def __init__(self, q_min: np.ndarray, q_max: np.ndarray, rho: float = 0.1) -> None:
        q_min = np.asarray(q_min, dtype=float).reshape(-1)
        q_max = np.asarray(q_max, dtype=float).reshape(-1)
        if q_min.shape != q_max.shape:
            raise ShapeError("q_max", str(q_min.shape), q_max.shape, "q_min and q_max must match")
        if not 0.0 <= rho <= 0.5:
            raise ConfigError("rho", rho, "must lie in [0, 0.5]")
        width = q_max - q_min
        bad = np.flatnonzero(~(width > 0.0))
        if bad.size:
            raise ConfigError("q_max", q_max.tolist(), f"q_max must exceed q_min for joints {bad.tolist()}")
        self.q_min = q_min
        self.q_max = q_max
        self.rho = float(rho)
        self.width = width
        self.inv_width = 1.0 / width
        self.lower = q_min + rho * width
        self.upper = q_max - rho * width

    @property
    def n(self) -> int:
        return self.q_min.shape[0]

    def offsets(self, q: np.ndarray) -> np.ndarray:
        """δ (n,): how far each joint is beyond its avoidance threshold (0 inside) [rad or m]."""
        return np.minimum(q - self.lower, 0.0) + np.maximum(q - self.upper, 0.0)

    def value(self, q: np.ndarray) -> float:
        """V(q), eq. 37."""
        d = self.offsets(q)
        return 0.5 * float(d @ (d * self.inv_width))

    def __call__(self, q: np.ndarray) -> tuple[float, np.ndarray]:
        """(V(q), g(q)), eq. 37-38."""
        g = self.offsets(q) * self.inv_width
        return 0.5 * float(g @ (g * self.width)), g


def joint_limit_cost(q, q_min, q_max, rho: float = 0.1) -> tuple[float, np.ndarray]:
    """Joint-limit cost and gradient, eq. 37-38: returns ``(V, g (n,))``.

    ``q``, ``q_min``, ``q_max`` (n,) [rad or m]; ``rho`` ∈ [0, ½] the fraction of each
    range, at both ends, where avoidance acts.  V = ½ Σ δ_i²/Δq_i and g_i = δ_i/Δq_i,
    both zero while every joint is inside its thresholds (module doc).
    """
    cost = JointLimitCost(q_min, q_max, rho)
    q = np.asarray(q, dtype=float).reshape(-1)
    if q.shape != cost.q_min.shape:
        raise ShapeError("q", str(cost.q_min.shape), q.shape)
    return cost(q)
