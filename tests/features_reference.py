"""The numpy implementation of vision.features.moment_features before issue 16 (vectorised
over the points, one array operation per quantity), kept as the reference the faster scalar
implementation must reproduce to rounding (tests/test_features.py)."""

import math

import numpy as np

from vision.exceptions import DegenerateFeatures
from vision.features import (
    METHODS,
    MomentFeatures,
    _checked,
    _paper_rows,
    _stacked_point_matrices,
)


def moment_features_reference(xy, depths, *, area_ref: float, depth_ref: float, diagonal=(0, 2),
                    method: str = "exact") -> MomentFeatures:
    """Features s (6,) and interaction matrix L (6, 6) of N coplanar points (docs/method.md §5).

    xy: (N, 2) normalised image coordinates, in the labelled order; depths: (N,) depths Z_k [m]
    (or one value for all); area_ref: a* = mu20 + mu02 at the desired pose; depth_ref: Z* [m];
    diagonal: the two point indices whose segment defines alpha; method: "exact" or "paper".
    Raises InvalidPoints on bad input and DegenerateFeatures when a feature is undefined.
    """
    if method not in METHODS:
        raise ValueError(f"method must be one of {METHODS}, got {method!r}")
    if not (area_ref > 0 and depth_ref > 0):
        raise ValueError(f"area_ref and depth_ref must be > 0, got {area_ref}, {depth_ref}")
    p, z, _, _, _, i, j = _checked(xy, depths, diagonal)
    n = p.shape[0]
    x, y = p[:, 0], p[:, 1]

    # ---- moments (centred, not normalised by N); scalars as Python floats (N is small)
    xg, yg = float(x.mean()), float(y.mean())
    xt, yt = x - xg, y - yg
    xt2, yt2, xtyt = xt * xt, yt * yt, xt * yt
    mu20, mu02, mu11, mu30, mu03, mu21, mu12 = np.stack(
        (xt2, yt2, xtyt, xt2 * xt, yt2 * yt, xt2 * yt, xt * yt2)).sum(axis=1).tolist()
    a = mu20 + mu02
    scale2 = max(float(np.max(np.abs(p))) ** 2, 1e-300)
    if not a > 1e-18 * scale2:
        raise DegenerateFeatures("area mu20 + mu02", float(a))

    dx, dy = float(x[j] - x[i]), float(y[j] - y[i])
    l2 = dx * dx + dy * dy
    if not l2 > 0:
        raise DegenerateFeatures("diagonal length", math.sqrt(l2))
    alpha = math.atan2(dy, dx)
    a_n = depth_ref * math.sqrt(area_ref / a)

    c1, s1 = mu20 - mu02, 2.0 * mu11
    c2, s2 = mu03 - 3.0 * mu21, mu30 - 3.0 * mu12
    c3, s3 = c1 * c1 - s1 * s1, 2.0 * c1 * s1
    I1, I3 = c1 * c1 + s1 * s1, a
    if not I1 > 1e-12 * a * a:
        raise DegenerateFeatures("I1 = (mu20 - mu02)^2 + 4 mu11^2 (isotropic point set)", float(I1))
    K = I1 * I3 ** 1.5
    sx = (c2 * c3 + s2 * s3) / K
    sy = (s2 * c3 - c2 * s3) / K
    s = np.array([xg, yg, alpha, a_n, sx, sy])

    # ---- gradient G = [ds/dx_1..N, ds/dy_1..N], shape (6, 2N)
    G = np.zeros((6, 2 * n))
    inv_n = 1.0 / n
    G[0, :n] = inv_n
    G[1, n:] = inv_n
    G[2, j], G[2, i] = -dy / l2, dy / l2
    G[2, n + j], G[2, n + i] = dx / l2, -dx / l2
    k_an = -a_n / a  # d a_n = -(a_n / 2a) d a, d a / d x_k = 2 x~_k
    G[3, :n] = k_an * xt
    G[3, n:] = k_an * yt
    # third order: partials of (c1, s1, c2, s2, I3) w.r.t. every x_k then y_k (sum x~ = sum y~ = 0)
    px2 = xt2 - mu20 * inv_n
    py2 = yt2 - mu02 * inv_n
    pxy = xtyt - mu11 * inv_n
    basis = np.empty((5, 2 * n))
    basis[0, :n], basis[0, n:] = 2.0 * xt, -2.0 * yt          # c1 = mu20 - mu02
    basis[1, :n], basis[1, n:] = 2.0 * yt, 2.0 * xt           # s1 = 2 mu11
    basis[2, :n], basis[2, n:] = -6.0 * pxy, 3.0 * (py2 - px2)  # c2 = mu03 - 3 mu21
    basis[3, :n], basis[3, n:] = 3.0 * (px2 - py2), -6.0 * pxy  # s2 = mu30 - 3 mu12
    basis[4, :n], basis[4, n:] = 2.0 * xt, 2.0 * yt           # I3 = mu20 + mu02
    inv_k = 1.0 / K
    # partial derivatives of s_x, s_y w.r.t. (c1, s1, c2, s2, I3)
    D = np.array((
        ((2 * c1 * c2 + 2 * s1 * s2) * inv_k - sx * 2 * c1 / I1,
         (-2 * s1 * c2 + 2 * c1 * s2) * inv_k - sx * 2 * s1 / I1,
         c3 * inv_k, s3 * inv_k, -1.5 * sx / I3),
        ((2 * c1 * s2 - 2 * s1 * c2) * inv_k - sy * 2 * c1 / I1,
         (-2 * s1 * s2 - 2 * c1 * c2) * inv_k - sy * 2 * s1 / I1,
         -s3 * inv_k, c3 * inv_k, -1.5 * sy / I3)))
    G[4:6] = D @ basis

    inv_z_bar = float(np.mean(1.0 / z))
    z_bar = 1.0 / inv_z_bar
    if method == "exact":
        L = G @ _stacked_point_matrices(p, 1.0 / z)
    else:
        L = G @ _stacked_point_matrices(p, np.full(n, inv_z_bar))
        _paper_rows(L, s, inv_z_bar, a, (mu20, mu02, mu11, mu30, mu03, mu21, mu12), p[i], p[j])
    return MomentFeatures(s=s, L=L, area=float(a), depth=z_bar, method=method)
