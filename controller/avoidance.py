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

import math

import numpy as np

from controller.exceptions import ConfigError, ShapeError


class JointLimitCost:
    """V(q) and its gradient for fixed limits; precomputes the thresholds (fast path).

    ``q_min``, ``q_max`` (n,) [rad or m], ``rho`` ∈ [0, ½].  The one implementation of
    eq. 37-38 in vservo: the controller's law, its prediction (eq. 20), the widened band
    of the stack controller (:meth:`gradient` with a per-joint ρ) and the re-insertion
    look-ahead (:meth:`directed_value`) all call it.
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
        # the same thresholds as floats, for the per-cycle calls (n is small)
        self._lo, self._up = self.lower.tolist(), self.upper.tolist()
        self._iw, self._w = self.inv_width.tolist(), width.tolist()
        self._zeros = [0.0] * q_min.shape[0]

    @property
    def n(self) -> int:
        return self.q_min.shape[0]

    @staticmethod
    def _offsets(q: np.ndarray, lower: np.ndarray, upper: np.ndarray) -> np.ndarray:
        """δ of eq. 37 for the thresholds ``lower``/``upper`` (n,)."""
        return np.minimum(q - lower, 0.0) + np.maximum(q - upper, 0.0)

    def offsets(self, q: np.ndarray) -> np.ndarray:
        """δ (n,): how far each joint is beyond its avoidance threshold (0 inside) [rad or m]."""
        return self._offsets(q, self.lower, self.upper)

    def value(self, q) -> float:
        """V(q), eq. 37 (``q`` (n,): an array or a list of floats)."""
        return self.value_ahead(q, self._zeros, 0.0)

    def value_ahead(self, q, qdot, horizon: float) -> float:
        """V(q + Δt q̇) of eq. 37 at the prediction of eq. 20 (``q``, ``qdot`` (n,) arrays or
        lists of floats, ``horizon`` Δt [s])."""
        if isinstance(q, np.ndarray):
            q = q.tolist()
        if isinstance(qdot, np.ndarray):
            qdot = qdot.tolist()
        total = 0.0
        for x, v, lo, up, iw in zip(q, qdot, self._lo, self._up, self._iw):
            x = x + horizon * v
            if lo <= x <= up:  # inside both thresholds
                continue
            d = x - lo if x < lo else x - up if x > up else x  # (a NaN propagates)
            total += d * (d * iw)
        return 0.5 * total

    def depth_ahead(self, q, qdot, horizon: float) -> tuple[float, int]:
        """How deep the prediction q + Δt q̇ of eq. 20 goes into the avoidance band, as a
        fraction of the band: (the largest d_i = |δ_i(q_i + Δt q̇_i)| / (ρ Δq_i), its joint).
        0 inside both thresholds, 1 at the joint limit itself, above 1 beyond it
        (``q``, ``qdot`` (n,) arrays or lists of floats, ``horizon`` Δt [s]; joint -1 when
        every d_i is 0; with ρ = 0 the band is empty and any δ_i != 0 counts as beyond)."""
        if isinstance(q, np.ndarray):
            q = q.tolist()
        if isinstance(qdot, np.ndarray):
            qdot = qdot.tolist()
        rho = self.rho
        deepest, joint = 0.0, -1
        for i, (x, v, lo, up, w) in enumerate(zip(q, qdot, self._lo, self._up, self._w)):
            x = x + horizon * v
            if lo <= x <= up:
                continue
            d = (lo - x if x < lo else x - up) / (rho * w) if rho > 0.0 else math.inf
            if d > deepest or d != d:  # (a NaN counts as the deepest)
                deepest, joint = d, i
        return deepest, joint

    def __call__(self, q) -> tuple[float, np.ndarray]:
        """(V(q), g(q)), eq. 37-38 (``q`` (n,): an array or a list of floats)."""
        total = 0.0
        g = []
        for x, lo, up, iw, w in zip(q.tolist() if isinstance(q, np.ndarray) else q, self._lo, self._up, self._iw, self._w):
            if lo <= x <= up:  # inside both thresholds
                g.append(0.0)
                continue
            gi = (x - lo) * iw if x < lo else (x - up) * iw if x > up else x  # (a NaN propagates)
            g.append(gi)
            total += gi * (gi * w)
        return 0.5 * total, np.array(g)

    def gradient(self, q: np.ndarray, rho: np.ndarray) -> np.ndarray:
        """g(q) of eq. 38 with a per-joint band ``rho`` (n,) instead of the fixed ρ (the
        stack controller widens the band of a joint while a task is out)."""
        rho = np.asarray(rho, dtype=float)
        lower = self.q_min + rho * self.width
        upper = self.q_max - rho * self.width
        return self._offsets(q, lower, upper) * self.inv_width

    def directed_value(self, q: np.ndarray, direction: np.ndarray) -> float:
        """V(q) of eq. 37 counted only on the joints and sides that ``direction`` (n,)
        points to: the upper threshold where direction_i > 0, the lower one where
        direction_i < 0, nothing where it is 0 [units of V]."""
        over = np.where(direction > 0.0, np.maximum(q - self.upper, 0.0), 0.0) + np.where(
            direction < 0.0, np.minimum(q - self.lower, 0.0), 0.0
        )
        return 0.5 * float(over.dot(over * self.inv_width))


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


#: the rules of the avoidance gain κ of eq. 19 (``ServoConfig.avoidance_rule``)
AVOIDANCE_RULES: tuple[str, ...] = ("fixed", "cancel")


def cancelling_gain(
    task_velocity, projected_gradient, gradient, rho: float, *, base: float, tune: float, ramp: float, ceiling: float
) -> float:
    """The avoidance gain κ of q̇ = q̇_k - κ P_k g (eq. 19) that cancels the approach of a limit
    when the projected gradient can (the "cancel" rule; Chaumette & Marchand 2001, as ViSP's
    ``vpServo::secondaryTaskJointLimitAvoidance`` after Marey & Chaumette 2010).

    For each joint i inside its avoidance band whose task velocity v_i = q̇_k,i heads for its
    limit (v_i g_i > 0) while the projected gradient p = P_k g can act on it (p_i g_i > 0), the
    gain that turns it back is κ_i = (1 + ``tune``) v_i / p_i: joint i then moves at
    -``tune`` v_i, away from the limit.  κ_i is weighted by a smooth ramp s(d_i) of the
    joint's depth d_i = |g_i| / ρ in its band (3x² - 2x³ of d/``ramp``, 1 beyond), so that κ
    grows continuously from ``base`` at the band's edge.  Returns max(``base``, s_i κ_i over
    the joints), at most ``ceiling``.  ``task_velocity``, ``projected_gradient``, ``gradient``
    (n,) lists or arrays; ``rho`` the band (fraction of each range)."""
    kappa = base
    if rho <= 0.0:
        return kappa
    for v, p, g in zip(task_velocity, projected_gradient, gradient):
        if g == 0.0 or v * g <= 0.0 or p * g <= 0.0:
            continue
        x = min(abs(g) / (rho * ramp), 1.0) if ramp > 0.0 else 1.0
        k = (3.0 - 2.0 * x) * x * x * (1.0 + tune) * v / p
        if k > kappa:
            kappa = k
    return min(kappa, ceiling)
