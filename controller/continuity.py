"""The continuity term at stack events (paper eq. 12-16, docs/method.md §2).

A push, a removal or a re-insertion at time τ changes the law, and q̇ would jump (an
infinite acceleration).  In joint space the paper's decaying term reads::

    q̇(t) = q̇_new(t) + e^{-μ(t-τ)} (q̇(τ⁻) - q̇_new(τ))

q̇(τ⁻) the velocity of the law just used and q̇_new the law of the new stack: exactly
continuous at τ, even when the stack is not full, and gone after a few 1/μ (μ > λ, the
paper uses μ ≈ 10 λ)::

    term = ContinuityTerm(rate=5.0)
    term.start(tau, qdot_before, qdot_new_at_tau)   # at the event
    qdot = term.apply(t, qdot_new)                  # every cycle after it
"""

from __future__ import annotations

import math

import numpy as np

from controller.exceptions import ConfigError

#: Below this factor e^{-μ(t-τ)} the term is dropped (it no longer changes a float64 q̇).
DECAY_FLOOR = 1e-12


class ContinuityTerm:
    """The decaying offset of the last stack event.

    ``rate`` μ [1/s] (> 0); ``enabled`` False makes :meth:`start` a no-op (to show the
    jumps the term removes).  ``offset`` (n,) is q̇(τ⁻) - q̇_new(τ) [rad/s or m/s] (None
    when no term is active) and ``tau`` [s] the stamp of the event.
    """

    def __init__(self, rate: float, enabled: bool = True) -> None:
        if not (rate > 0.0 and math.isfinite(rate)):
            raise ConfigError("continuity_rate", rate, "μ must be positive and finite [1/s]")
        self.rate = float(rate)
        self.enabled = bool(enabled)
        self.offset: np.ndarray | None = None
        self.tau = 0.0

    @property
    def active(self) -> bool:
        """True while a term is added to the law."""
        return self.offset is not None

    def clear(self) -> None:
        """Drop the current term (e.g. while the command ramps to zero)."""
        self.offset = None

    def start(self, tau: float, qdot_before: np.ndarray, qdot_new: np.ndarray) -> None:
        """A stack event at ``tau`` [s]: the law was ``qdot_before`` (n,), the new one gives
        ``qdot_new`` (n,) at ``tau``; the difference decays from now on."""
        if not self.enabled:
            self.offset = None
            return
        self.offset = np.asarray(qdot_before, dtype=float) - qdot_new
        self.tau = float(tau)

    def apply(self, t: float, qdot_new: np.ndarray) -> np.ndarray:
        """q̇_new(t) + e^{-μ(t-τ)} (q̇(τ⁻) - q̇_new(τ)) at ``t`` [s] (``qdot_new`` itself
        when no term is active; the term is dropped once below :data:`DECAY_FLOOR`)."""
        if self.offset is None:
            return qdot_new
        decay = math.exp(-self.rate * max(t - self.tau, 0.0))
        if decay < DECAY_FLOOR:
            self.offset = None
            return qdot_new
        return qdot_new + decay * self.offset
