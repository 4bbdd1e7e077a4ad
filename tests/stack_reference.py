"""Reference implementations for the tests only: the eq. 6-8 recursion and the criteria of
eq. 21-23 written plainly, with ``numpy.linalg.svd`` at every level and the same bounded
inverse as controller.law (1/σ above σ_d, σ/σ_d² below; exact projectors)."""

from __future__ import annotations

import numpy as np

SIGMA_D = 1e-3
RANK_TOL = 1e-9


def bounded_pinv(a: np.ndarray, sigma_d: float = SIGMA_D, tol: float = RANK_TOL) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(A⁺ bounded (n, m), the right singular vectors of the σ > tol (n, r), all σ)."""
    u, s, vt = np.linalg.svd(a, full_matrices=False)
    keep = s > tol
    f = np.where(s >= sigma_d, 1.0 / np.maximum(s, sigma_d), s / sigma_d**2)
    return (vt[keep].T * f[keep]) @ u[:, keep].T, vt[keep].T, s


def recursion(jacobians, rates, n=None):
    """Eq. 6-8 level by level: (q̇ (n,), P (n, n), σ_min per level, rank per level)."""
    n = jacobians[0].shape[1] if n is None else n
    qdot = np.zeros(n)
    proj = np.eye(n)
    smin, ranks = [], []
    for j, r in zip(jacobians, rates):
        jt = j @ proj
        pinv, v, s = bounded_pinv(jt)
        smin.append(float(s[-1]))
        ranks.append(v.shape[1])
        qdot = qdot + pinv @ (r - j @ qdot)
        proj = proj - v @ v.T
    return qdot, proj, tuple(smin), tuple(ranks)


def criteria(jacobians, errors, g, gains=None, speed_scale=1e-2):
    """(c1, c2, score, motion) of eq. 22-23 and the "sum" rule, task by task."""
    gains = [1.0] * len(jacobians) if gains is None else gains
    gn = float(np.linalg.norm(g))
    out = []
    for j, e, lam in zip(jacobians, errors, gains):
        pinv, v, _ = bounded_pinv(j)
        step = pinv @ e
        c1 = -float(step @ g) / np.linalg.norm(e) if np.linalg.norm(e) > 0 else 0.0
        c2 = float(np.linalg.norm(g - v @ (v.T @ g)))
        motion = abs(lam) * float(np.linalg.norm(step))
        score = (-lam * float(step @ g)) / (gn * (motion + speed_scale)) + 1.0 - c2 / gn if gn > 0 else 0.0
        out.append((c1, c2, score, motion))
    return tuple(np.array(x) for x in zip(*out))
