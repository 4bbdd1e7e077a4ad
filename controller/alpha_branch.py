"""Which way round α turns: the branch of its error (docs/method.md §5.2, docs/controller.md).

α is the angle of an oriented segment, so its error e = α - α* is known only up to 2π:
wrapped to (-π, π] it asks for the shorter image rotation.  The joints may be unable to turn
the camera that way about its optical axis (a joint limit in the way) while they could turn
it the other way, e - 2π·sign(e), the longer rotation.

:class:`AlphaBranch` follows the error continuously from cycle to cycle (the unwrapped
error: it never jumps by 2π when the image rotation passes ±π) and, with the rule
"joint_ranges", chooses the branch once, when α enters the stack:

- the rotation about the optical axis that joint i makes per unit of its velocity is
  a_i = J_c[5, i] (the camera Jacobian's ω_z row, camera frame; α̇ = -ω_z plus terms that
  vanish for a fronto-parallel target), so moving joint i by Δq_i turns α by -a_i Δq_i;
- the travel joint i has left towards the side that turns α the way a branch b needs
  (α must change by -b) is its distance to its avoidance threshold on that side (0 inside
  the band), r_i; the rotation available that way is A(b) = Σ_i |a_i| r_i;
- the branch is the shorter one when A(short) >= |short|, else the longer one when it has
  the larger ratio A/|b|, else the shorter one.

This is a first-order estimate (a_i is taken at the configuration where α enters the stack).
"shortest" is the paper's reading: the error wrapped to (-π, π] every cycle, no memory.
"""

from __future__ import annotations

import math

import numpy as np

from controller.exceptions import ConfigError
from vision.features import wrap_alpha as wrap

#: the rules of :class:`AlphaBranch`: "shortest" (wrapped to (-π, π], the paper's) or
#: "joint_ranges" (the way the joints can turn, module doc)
BRANCH_RULES: tuple[str, ...] = ("shortest", "joint_ranges")
_TWO_PI = 2.0 * math.pi


def available_rotation(turn: float, optical_axis_rates, q, lower, upper) -> float:
    """A(b) of the module doc [rad]: how far the joints can turn α by ``-turn`` [rad] before
    a joint reaches its avoidance threshold, to first order.  ``optical_axis_rates`` a_i (n,)
    [rad/rad or rad/m], ``q`` (n,) and the thresholds ``lower``/``upper`` (n,)."""
    want = -math.copysign(1.0, turn)  # the sign of the change of α
    total = 0.0
    for a, x, lo, up in zip(optical_axis_rates, q, lower, upper):
        if a == 0.0:
            continue
        # α changes by -a Δq: the joint moves up when -a·want > 0
        room = up - x if -a * want > 0.0 else x - lo
        total += abs(a) * max(room, 0.0)
    return total


class AlphaBranch:
    """The α error on a chosen branch, continuous over cycles (module doc).

    ``rule`` one of :data:`BRANCH_RULES`; ``lower``/``upper`` (n,) the avoidance thresholds
    of the joints [rad or m] (the joint-limit cost's).  Per cycle, :meth:`error` from the
    wrapped error; :meth:`choose` once α is in the stack (``chosen`` says which branch and why).
    """

    def __init__(self, rule: str, lower, upper) -> None:
        if rule not in BRANCH_RULES:
            raise ConfigError("alpha_branch", rule, f"one of {BRANCH_RULES}")
        self.rule = rule
        self.lower = np.asarray(lower, dtype=float).tolist()
        self.upper = np.asarray(upper, dtype=float).tolist()
        self.reset()

    def reset(self) -> None:
        self._unwrapped: float | None = None
        self._offset = 0.0
        #: None before the choice, else (branch error at the choice [rad], reason)
        self.chosen: tuple[float, str] | None = None

    def error(self, wrapped: float) -> float:
        """The error [rad] on the branch for this cycle's ``wrapped`` one (-π, π]: the
        wrapped error itself for "shortest", else the one continuous with the last cycle's,
        plus the chosen turn."""
        if self.rule == "shortest":
            return wrapped
        if self._unwrapped is None:
            self._unwrapped = wrapped
        else:
            self._unwrapped += wrap(wrapped - self._unwrapped)
        return self.current

    @property
    def current(self) -> float | None:
        """The last error on the branch [rad] (None before the first :meth:`error`)."""
        return None if self._unwrapped is None else self._unwrapped + self._offset

    def choose(self, camera_jacobian: np.ndarray, q) -> tuple[float, str] | None:
        """Choose the branch (rule "joint_ranges", once, after a first :meth:`error`) from the
        camera Jacobian (6, n) and the joints ``q`` (n,); returns :attr:`chosen`."""
        if self.rule == "shortest" or self.chosen is not None or self._unwrapped is None:
            return self.chosen
        rates = np.asarray(camera_jacobian, dtype=float)[5].tolist()
        q = np.asarray(q, dtype=float).tolist()
        short = wrap(self._unwrapped)
        long = short - math.copysign(_TWO_PI, short) if short != 0.0 else 0.0
        a_short = available_rotation(short, rates, q, self.lower, self.upper)
        a_long = available_rotation(long, rates, q, self.lower, self.upper)
        r_short = a_short / abs(short) if short != 0.0 else math.inf
        r_long = a_long / abs(long) if long != 0.0 else math.inf
        pick_long = r_short < 1.0 and r_long > r_short
        branch = long if pick_long else short
        self._offset = branch - self._unwrapped
        reason = (
            f"α error {math.degrees(branch):+.1f} deg ({'the longer' if pick_long else 'the shorter'} way round): "
            f"the joints can turn α {math.degrees(a_short):.0f} deg the short way "
            f"({math.degrees(short):+.1f} deg needed) and {math.degrees(a_long):.0f} deg the long way "
            f"({math.degrees(long):+.1f} deg)"
        )
        self.chosen = (branch, reason)
        return self.chosen
