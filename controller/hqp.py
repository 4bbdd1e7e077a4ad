"""A hierarchical quadratic program (HQP) with the joint limits as hard inequalities: the
``hqp`` and ``hqp+stack`` variants' law (docs/controller.md, "The HQP variants").

Level 0 is hard: per joint the velocity bounds and a velocity damper on the limits
(Faverjon & Tournassoud; Kanoun et al. 2011), written on the velocity for the horizon T::

    q_min + m <= q + T q̇ <= q_max - m,     -v_max <= q̇ <= v_max

that is ``lower <= q̇ <= upper`` (:func:`damper_bounds`).  The tasks follow in strict
priority (level 1 = the first task of the stack), each one the least-squares best of its
desired rate ė_i* (eq. 6: -λ_i e_i) among the velocities that keep level 0 and every
level above at what they achieved::

    q̇_i = argmin ‖J_i q̇ - ė_i*‖² + ε‖q̇ - q̇_{i-1}‖²
          s.t.  lower <= q̇ <= upper,   J_j q̇ = J_j q̇_{i-1} for j < i

The equalities are kept exactly by a basis Z_i of the null space of [J_1; ...; J_{i-1}]
(q̇ = q̇_{i-1} + Z_i z): each level is a small dense QP in z with 2n inequalities and no
equality, always feasible (z = 0 is).  Without active bounds the result is that of the
stack law of eq. 6-8 (:func:`controller.law.solve_stack`) up to the regularisation ε: the
tests check it.  An optional last level (``posture``) is a desired joint velocity solved in
what the tasks leave free (the avoidance of ``hqp+stack`` while a task is out).

The QP solver is quadprog (Goldfarb-Idnani dual active set, dense; docs/controller.md has
the benchmark of quadprog, proxsuite and the qpsolvers back-ends on these problems,
``vservo bench hqp``): on QPs of at most 6 variables and 12 inequalities it is the fastest
and exact, and it needs no warm start or tolerance settings.
"""

from __future__ import annotations

import functools
import math
from collections.abc import Callable, Sequence
from typing import NamedTuple

import numpy as np
from scipy.linalg.lapack import dgeqrf, dorgqr, dposv

from controller.exceptions import ConfigError
from controller.tasks import row_slices

#: ε of the levels' regularisation [units of J²]: it makes each level's Hessian definite
#: (a task of fewer rows than the free directions) and selects the smallest change
DEFAULT_REGULARISATION = 1e-8
#: a bound counts as active when the velocity is within this of it [rad/s or m/s]
ACTIVE_TOLERANCE = 1e-6
#: the bounds of a level's QP are relaxed by this [rad/s or m/s] (the result is clipped back):
#: where the level above ends on several bounds at once, dual active-set solvers meet a
#: degenerate vertex and can report the constraints inconsistent
BOUND_SLACK = 1e-9
#: singular values at or below this (relative to the largest) span no direction of a level
NULL_SPACE_TOLERANCE = 1e-9


class DamperBounds(NamedTuple):
    """``lower``/``upper`` (n,) the velocity bounds of level 0 [rad/s or m/s]; ``damped_lower``
    /``damped_upper`` (n,) bool: the damper (not the velocity limit) sets that bound."""

    lower: np.ndarray
    upper: np.ndarray
    damped_lower: np.ndarray
    damped_upper: np.ndarray


def damper_bounds(q, q_min, q_max, v_max, horizon: float, margin=0.0) -> DamperBounds:
    """Level 0's bounds at ``q`` (module doc): ``horizon`` T [s], ``margin`` m (n,) or scalar
    [rad or m] (or 0 with ``q_min``/``q_max`` already moved in by it).  Where q is already past
    q_min + m (or q_max - m) the damper asks for the velocity that brings it back within T;
    the bounds never cross (lower <= upper)."""
    q = np.asarray(q, dtype=float)
    rate = 1.0 / horizon
    to_low = (q_min + margin - q) * rate
    to_high = (q_max - margin - q) * rate
    v = np.asarray(v_max, dtype=float)
    damped_lower, damped_upper = to_low > -v, to_high < v
    lower = np.where(damped_lower, to_low, -v)
    upper = np.where(damped_upper, to_high, v)
    crossed = lower > upper  # past both, or faster than v_max needed: the nearest bound wins
    if crossed.any():
        mid = np.where(crossed, np.clip(0.5 * (to_low + to_high), -v, v), 0.0)
        lower = np.where(crossed, mid, lower)
        upper = np.where(crossed, mid, upper)
    return DamperBounds(lower, upper, damped_lower, damped_upper)


class HQPSolution(NamedTuple):
    """``qdot`` (n,) [rad/s or m/s]; ``active`` (n,) int: +1 where q̇ sits on a damped upper
    bound, -1 on a damped lower one, 0 elsewhere."""

    qdot: np.ndarray
    active: np.ndarray

    @property
    def bound_normal(self) -> np.ndarray:
        """The outward normal of the active damper bounds (n,): +1 towards an upper limit,
        -1 towards a lower one (zero without an active bound)."""
        return self.active.astype(float)


# ----------------------------------------------------------------------------- solvers
#: a dense QP solver: (H (r, r), f (r,), C (2n, r), b (2n,)) -> x minimising ½xᵀHx + fᵀx s.t. C x <= b
QPSolver = Callable[[np.ndarray, np.ndarray, np.ndarray, np.ndarray], np.ndarray]


def _quadprog(h, f, c, b):
    return _import("quadprog").solve_qp(h, -f, -c.T, -b, 0)[0]


def _import(name: str):
    """A solver's module, imported on first use (a solver not used need not be installed)."""
    module = _MODULES.get(name)
    if module is None:
        import importlib

        module = _MODULES[name] = importlib.import_module(name)
    return module


_MODULES: dict = {}


def _inside(x: np.ndarray, lower: np.ndarray, upper: np.ndarray) -> bool:
    """lower <= x <= upper everywhere (lower <= upper): one product, one reduction."""
    return float(((x - lower) * (upper - x)).min()) >= 0.0


def _qpsolvers(name: str) -> QPSolver:
    def solve(h, f, c, b):
        x = _import("qpsolvers").solve_qp(h, f, c, b, solver=name)
        if x is None:
            raise HQPFailure(name, "no solution returned")
        return x

    solve.__name__ = f"qpsolvers_{name}"
    return solve


def _proxsuite(h, f, c, b):
    result = _import("proxsuite").proxqp.dense.solve(h, f, None, None, c, np.full(b.shape[0], -1e20), b, eps_abs=1e-9)
    return result.x


#: the solvers :class:`HierarchicalQP` can use, by name (``vservo bench hqp`` compares them)
SOLVERS: dict[str, QPSolver] = {
    "quadprog": _quadprog,
    "proxsuite": _proxsuite,
    "qpsolvers-daqp": _qpsolvers("daqp"),
    "qpsolvers-quadprog": _qpsolvers("quadprog"),
    "qpsolvers-proxqp": _qpsolvers("proxqp"),
}


class HQPFailure(RuntimeError):
    """A level's QP could not be solved: ``solver``, ``detail``."""

    def __init__(self, solver: str, detail: str) -> None:
        super().__init__(f"HQP solver {solver}: {detail}")
        self.solver, self.detail = solver, detail


def _null_bases(jacobian: np.ndarray, sizes: Sequence[int]) -> list[np.ndarray]:
    """Orthonormal bases (n, r_i) of the null spaces of [J_1; ...; J_i], i = 1..k.

    One QR factorisation of Jᵀ does it when J has full row rank (Gram-Schmidt in priority
    order: the first M_i columns of Q span the rows of the first i tasks, the others their
    null space); a rank-deficient J (a level that conflicts with those above) falls back
    to one SVD per level."""
    n = jacobian.shape[1]
    rows = np.cumsum(sizes).tolist()
    if 0 < jacobian.shape[0] <= n:
        m = jacobian.shape[0]
        square = jacobian.T if m == n else np.concatenate((jacobian.T, np.zeros((n, n - m))), axis=1)
        qr, tau, _, info = dgeqrf(square)  # Jᵀ, padded square
        d = np.abs(np.diagonal(qr)[:m])
        if info == 0 and d.min() > NULL_SPACE_TOLERANCE * max(d.max(), 1.0):
            q = dorgqr(qr, tau)[0]
            return [q[:, k:] for k in rows]
    bases = []
    for m in rows:
        _, s, vt = np.linalg.svd(jacobian[:m], full_matrices=True)
        rank = int(np.sum(s > NULL_SPACE_TOLERANCE * max(s[0], 1.0))) if s.size else 0
        bases.append(vt[rank:].T)
    return bases


class HierarchicalQP:
    """The cascade of the module doc with ``solver`` (a name of :data:`SOLVERS`) and the
    regularisation ε (``regularisation`` [units of J²])."""

    def __init__(self, solver: str = "quadprog", regularisation: float = DEFAULT_REGULARISATION) -> None:
        if solver not in SOLVERS:
            raise ConfigError("hqp_solver", solver, f"one of {sorted(SOLVERS)}")
        if not (regularisation > 0.0 and math.isfinite(regularisation)):
            raise ConfigError("hqp_regularisation", regularisation, "must be positive and finite")
        self.solver_name = solver
        self._solve_qp = SOLVERS[solver]
        self.regularisation = float(regularisation)

    def solve(
        self,
        jacobian: np.ndarray,
        sizes: Sequence[int],
        rates: np.ndarray,
        bounds: DamperBounds,
        posture: np.ndarray | None = None,
        stack_qdot: np.ndarray | None = None,
    ) -> HQPSolution:
        """The levels' velocity: stacked ``jacobian`` J (M, n) of tasks of ``sizes`` rows in
        priority order, desired ``rates`` ė* (M,), level 0's ``bounds``
        (:func:`damper_bounds`), and an optional last level: the desired velocity
        ``posture`` (n,) in what the tasks leave free.

        ``stack_qdot`` (n,), optional: the velocity of the stack law of eq. 6-8 for the same
        tasks (:func:`controller.law.solve_stack`, every level well conditioned).  When it
        lies within the bounds it is the cascade's own solution (each level's optimum set
        then meets the bounds at the same point) and is returned without a QP: the fast path
        of the control period (``vservo bench control``), checked against the cascade by
        tests/test_hqp.py."""
        lower, upper = bounds.lower, bounds.upper
        n = lower.shape[0]
        if stack_qdot is not None and posture is None and _inside(stack_qdot, lower, upper):
            return HQPSolution(stack_qdot, np.zeros(n, dtype=int))
        qdot = np.clip(np.zeros(n), lower, upper)  # level 0 alone
        bases = _null_bases(jacobian, sizes)
        levels = [(jacobian[rows], rates[rows]) for rows in row_slices(sizes)]
        if posture is not None:
            levels.append((_scaled_eye(n, 1.0), np.asarray(posture, dtype=float)))
            bases.append(bases[-1] if len(sizes) else _scaled_eye(n, 1.0))
        for k, ((j, rate), basis) in enumerate(zip(levels, [_scaled_eye(n, 1.0), *bases])):
            r = basis.shape[1]
            if r == 0:
                continue
            a = j.dot(basis)
            h = a.T.dot(a) + _scaled_eye(r, self.regularisation)
            f = a.T.dot(j.dot(qdot) - rate)
            _, z, info = dposv(h, -f)  # the level without the bounds (Cholesky, one LAPACK call)
            if info == 0:
                trial = qdot + basis.dot(z)
                if _inside(trial, lower, upper):
                    qdot = trial
                    continue
            c = np.concatenate((basis, -basis))
            # z = 0 feasible despite round-off, and a vertex of level 0 not degenerate for the solver
            b = np.maximum(np.concatenate((upper - qdot, qdot - lower)), 0.0) + BOUND_SLACK
            try:
                z = np.asarray(self._solve_qp(h, f, c, b), dtype=float)
            except ValueError as exc:  # quadprog: "constraints are inconsistent"
                raise HQPFailure(self.solver_name, f"level {k + 1}: {exc}") from None
            if z.shape != (r,) or not math.isfinite(float(z.sum())):
                raise HQPFailure(self.solver_name, f"level {k + 1}: no finite solution")
            qdot = qdot + basis.dot(z)
        qdot = np.clip(qdot, lower, upper)  # the slack and round-off
        tol = ACTIVE_TOLERANCE
        active = np.where(bounds.damped_upper & (qdot >= upper - tol), 1, 0) + np.where(
            bounds.damped_lower & (qdot <= lower + tol), -1, 0
        )
        return HQPSolution(qdot, active)


@functools.lru_cache(maxsize=64)
def _scaled_eye(n: int, scale: float) -> np.ndarray:
    """scale · I_n, made once and read-only (level 1's basis I, each level's ε I_r)."""
    out = scale * np.eye(n)
    out.flags.writeable = False
    return out
