"""The four visual tasks of the paper, for N coplanar points (docs/method.md §5).

Features, in this order (:data:`FEATURE_NAMES`):

- ``x_g, y_g``: centre of gravity of the normalised points, x_g = m10 / N, y_g = m01 / N;
- ``alpha``: angle of the diagonal (i, j) = ``diagonal``, alpha = atan2(y_j - y_i, x_j - x_i) [rad];
- ``a_n``: normalised area a_n = Z* sqrt(a* / a), a = mu20 + mu02 (discrete centred moments,
  a* and Z* = ``area_ref`` and ``depth_ref`` measured at the desired pose), so a_n -> Z* [m];
- ``s_x, s_y``: third-order features of Tahri & Chaumette (2005) with
  c1 = mu20 - mu02, s1 = 2 mu11, c2 = mu03 - 3 mu21, s2 = mu30 - 3 mu12,
  c3 = c1^2 - s1^2, s3 = 2 c1 s1, I1 = c1^2 + s1^2, I3 = mu20 + mu02, K = I1 I3^(3/2),
  s_x = (c2 c3 + s2 s3) / K, s_y = (s2 c3 - c2 s3) / K.

Interaction matrices (``s_dot = L v``, v the camera twist in the camera frame):

- ``method="exact"`` (default): the chain rule L_s = sum_k (ds/dx_k L_xk + ds/dy_k L_yk) with
  the per-point matrices L_x = [-1/Z, 0, x/Z, x y, -(1 + x^2), y],
  L_y = [0, -1/Z, y/Z, 1 + y^2, -x y, -x] and the per-point depths Z_k.  This is exact at any
  pose (given exact depths) and reproduces docs/method.md's closed forms for x_g, y_g, alpha and a_n.
- ``method="paper"``: the paper's approximations, exact only for a target parallel to the
  image plane: its eq. (31) for (x_g, y_g) (without the n_ij terms), eq. (32) for alpha (no
  translational part), eq. (35) for a_n (with the factor a_n and the third-order terms that
  docs/method.md restores), and the chain rule with a single depth for (s_x, s_y).  The single depth
  Z_bar is the depth of the plane on the ray of the image centroid, 1/Z_bar = mean(1/Z_k).

Invariances (tested): s_x, s_y are invariant to image translation and scale, and to the order
of the points; x_g, y_g, a_n too.  Under an image *rotation* by theta the vector (s_x, s_y)
keeps its norm and turns by -theta (the formula above is not rotation-invariant: docs/method.md's claim
is wrong on that point, as ViSP's vpMomentCInvariant shows with the same formula).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from vision.exceptions import DegenerateFeatures, InvalidPoints

try:  # the moments and L compiled (vision/_frame_math.c), built by the install when a compiler is there
    from vision._frame_math import moment_terms as _compiled_moment_terms
except ImportError:
    _compiled_moment_terms = None

#: The features, in the order of s and of the rows of L (the one definition: the controller
#: imports it).
FEATURE_NAMES: tuple[str, ...] = ("x_g", "y_g", "alpha", "a_n", "s_x", "s_y")

#: The paper's four visual tasks: name -> rows of s / L, in push (= priority) order
#: (centre, alpha, area, third_order); the controller's tasks are built from it.
TASK_ROWS: dict[str, tuple[int, ...]] = {"centre": (0, 1), "alpha": (2,), "area": (3,), "third_order": (4, 5)}

#: The task names in push order.
TASK_NAMES: tuple[str, ...] = tuple(TASK_ROWS)

#: index of alpha in s
ALPHA_INDEX = 2

#: Period P [rad] of the alpha error: :func:`wrap_alpha` wraps it to (-P/2, P/2].  2π: alpha is
#: the angle of the *oriented* diagonal from dot 0 to dot 2 (physical identities, fixed at
#: acquisition and tracked: :mod:`vision.correspondence`), so its error lives on (-π, π]
#: (docs/method.md §5).  A period of π would read a half turn as no error and servo to the twin
#: pose turned 180° about the target normal, which gives the same image.
ALPHA_WRAP_PERIOD = 2.0 * math.pi

METHODS = ("exact", "paper")


@dataclass(frozen=True, eq=False)
class MomentFeatures:
    """Features and interaction matrix at one image.

    s: (6,) features (x_g, y_g, alpha [rad], a_n [m], s_x, s_y); L: (6, 6) interaction matrix;
    area: a = mu20 + mu02 of the normalised points; depth: Z_bar [m] with 1/Z_bar = mean(1/Z_k);
    method: "exact" or "paper".
    """

    s: np.ndarray
    L: np.ndarray
    area: float
    depth: float
    method: str

    def rows(self, task: str) -> tuple[np.ndarray, np.ndarray]:
        """(s[rows], L[rows]) of a task named in :data:`TASK_ROWS`."""
        idx = list(task_rows(task))
        return self.s[idx], self.L[idx]

    def singular_values(self) -> np.ndarray:
        return np.linalg.svd(self.L, compute_uv=False)


def task_rows(task: str) -> tuple[int, ...]:
    try:
        return TASK_ROWS[task]
    except KeyError:
        raise KeyError(f"unknown visual task {task!r}; known: {sorted(TASK_ROWS)}") from None


def wrap_alpha(angle):
    """An alpha error [rad] (float or array) wrapped to (-P/2, P/2], P = :data:`ALPHA_WRAP_PERIOD`:
    the one alpha wrapping of vservo (features, controller tasks, controller node).

    angle - P ceil(angle / P - 1/2); a float gives a float (plain ``math``: the control loop)."""
    period = ALPHA_WRAP_PERIOD
    if isinstance(angle, (float, int)):
        return angle - period * math.ceil(angle / period - 0.5)
    return angle - period * np.ceil(np.asarray(angle) / period - 0.5)


def feature_error(s, s_star) -> np.ndarray:
    """e = s - s*, with the alpha component wrapped by :func:`wrap_alpha`.  Works on (..., 6) arrays."""
    e = np.asarray(s, dtype=float) - np.asarray(s_star, dtype=float)
    if e.shape == (6,):  # one vector (the control loop): the scalar wrap, same values
        e[ALPHA_INDEX] = wrap_alpha(float(e[ALPHA_INDEX]))
        return e
    if e.shape[-1] != len(FEATURE_NAMES):
        raise ValueError(f"feature vectors must have {len(FEATURE_NAMES)} components, got shape {e.shape}")
    e = np.array(e, copy=True)
    e[..., ALPHA_INDEX] = wrap_alpha(e[..., ALPHA_INDEX])
    return e


def point_interaction_matrices(xy: np.ndarray, depths: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Per-point interaction matrices (L_x (N, 6), L_y (N, 6)) of normalised points with depths [m]."""
    xy = np.asarray(xy, dtype=float)
    stacked = _stacked_point_matrices(xy, 1.0 / np.asarray(depths, dtype=float))
    return stacked[: len(xy)], stacked[len(xy):]


def _stacked_point_matrices(xy: np.ndarray, inv_z: np.ndarray) -> np.ndarray:
    """(2N, 6): the N rows L_x then the N rows L_y (docs/method.md §5)."""
    x, y = xy[:, 0], xy[:, 1]
    n = len(x)
    stacked = np.empty((2 * n, 6))
    Lx, Ly = stacked[:n], stacked[n:]
    xy_prod = x * y
    Lx[:, 0] = -inv_z
    Lx[:, 1] = 0.0
    Lx[:, 2] = x * inv_z
    Lx[:, 3] = xy_prod
    Lx[:, 4] = -(1.0 + x * x)
    Lx[:, 5] = y
    Ly[:, 0] = 0.0
    Ly[:, 1] = -inv_z
    Ly[:, 2] = y * inv_z
    Ly[:, 3] = 1.0 + y * y
    Ly[:, 4] = -xy_prod
    Ly[:, 5] = -x
    return stacked


def _checked(xy, depths, diagonal):
    """(points (N, 2), depths (N,), xs, ys, zs as lists of floats, i, j) of checked input.

    Raises InvalidPoints: not (N, 2) with N >= 3, not one depth per point (or one for all),
    non-finite values, a depth <= 0 [m], or a diagonal that does not name two points."""
    p = np.asarray(xy, dtype=float)
    if p.ndim != 2 or p.shape[1] != 2 or p.shape[0] < 3:
        raise InvalidPoints("xy must be an (N, 2) array with N >= 3", tuple(p.shape))
    n = p.shape[0]
    z = np.asarray(depths, dtype=float).reshape(-1)
    if z.shape[0] == 1:
        z = np.full(n, z[0])
    if z.shape[0] != n:
        raise InvalidPoints(f"{z.shape[0]} depths for {n} points", tuple(p.shape))
    xs, ys = p.T.tolist()
    zs = z.tolist()
    # one sum: finite iff every term is (barring overflow, re-checked term by term)
    if not math.isfinite(sum(xs) + sum(ys) + sum(zs)) and not all(map(math.isfinite, xs + ys + zs)):
        raise InvalidPoints("non-finite coordinates or depths", tuple(p.shape))
    if not min(zs) > 0:
        raise InvalidPoints(f"depths must be > 0 [m], got {zs}", tuple(p.shape))
    i, j = int(diagonal[0]), int(diagonal[1])
    if not (0 <= i < n and 0 <= j < n and i != j):
        raise InvalidPoints(f"diagonal {diagonal} does not name two distinct points", tuple(p.shape))
    return p, z, xs, ys, zs, i, j


def moment_features(xy, depths, *, area_ref: float, depth_ref: float, diagonal=(0, 2),
                    method: str = "exact") -> MomentFeatures:
    """Features s (6,) and interaction matrix L (6, 6) of N coplanar points (docs/method.md §5).

    xy: (N, 2) normalised image coordinates, in the labelled order; depths: (N,) depths Z_k [m]
    (or one value for all); area_ref: a* = mu20 + mu02 at the desired pose; depth_ref: Z* [m];
    diagonal: the two point indices whose segment defines alpha; method: "exact" or "paper".
    Raises InvalidPoints on bad input and DegenerateFeatures when a feature is undefined.

    Two paths, the same numbers to rounding (tests/test_frame_math.py compares them):

    - the fast path, compiled (``vision/_frame_math.c`` ``moment_terms``, built by the install
      when a compiler is there), kept for the figure it moves: the tracked frame (image -> s,
      L, ``vservo bench vision`` ``tracked_frame``, target 50 µs) and through it image ->
      command: on four points the numpy formula's two dozen array operations cost more in
      calls than in arithmetic;
    - the portable path, :func:`_moment_features_numpy`: the formula in numpy, one array
      operation per quantity; it also runs where the compiled code has no answer (a degenerate
      point set, whose error it raises with its data; more than 64 points).
    """
    if method not in METHODS:
        raise ValueError(f"method must be one of {METHODS}, got {method!r}")
    if not (area_ref > 0 and depth_ref > 0):
        raise ValueError(f"area_ref and depth_ref must be > 0, got {area_ref}, {depth_ref}")
    p, z, xs, ys, zs, i, j = _checked(xy, depths, diagonal)
    if _compiled_moment_terms is not None:
        out = _compiled_moment_terms(xs, ys, zs, i, j, area_ref, depth_ref, method == "exact")
        if out is not None:  # s (6), L (36), a, Z_bar, 1 / Z_bar, the seven centred moments
            numbers = np.fromiter(out, float, 52)  # s and L views of one array
            L = numbers[6:42].reshape(6, 6)
            if method != "exact":
                _paper_rows(L, out, out[44], out[42], out[45:], (xs[i], ys[i]), (xs[j], ys[j]))
            return MomentFeatures(s=numbers[:6], L=L, area=out[42], depth=out[43], method=method)
    return _moment_features_numpy(p, z, i, j, area_ref=area_ref, depth_ref=depth_ref, method=method)


def _moment_features_numpy(p: np.ndarray, z: np.ndarray, i: int, j: int, *, area_ref: float, depth_ref: float,
                           method: str) -> MomentFeatures:
    """:func:`moment_features` in numpy on checked input (:func:`_checked`: points (N, 2),
    depths (N,) [m], the diagonal's ends i, j): the moments, s, the gradient G = ds/d(x_1..N,
    y_1..N) (6, 2N) and L = G @ [L_x; L_y] (with the one depth Z_bar for the paper's method,
    whose rows 0..3 :func:`_paper_rows` then replaces).  Raises DegenerateFeatures."""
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


def _paper_rows(L, s, inv_z, a, mu, p_i, p_j) -> None:
    """Overwrite rows 0..3 of L with the paper's parallel-target approximations (in place);
    s: (x_g, y_g, alpha, a_n, ...), mu: the seven centred moments, p_i, p_j: the diagonal's ends."""
    xg, yg, alpha, a_n = s[0], s[1], s[2], s[3]
    mu20, mu02, mu11, mu30, mu03, mu21, mu12 = mu
    L[0] = (-inv_z, 0.0, xg * inv_z, xg * yg, -(1.0 + xg * xg), yg)            # eq. (31)
    L[1] = (0.0, -inv_z, yg * inv_z, 1.0 + yg * yg, -xg * yg, -xg)
    xc, yc = 0.5 * (p_i[0] + p_j[0]), 0.5 * (p_i[1] + p_j[1])
    sa, ca = math.sin(alpha), math.cos(alpha)
    rho = xc * sa - yc * ca
    L[2] = (0.0, 0.0, 0.0, -rho * sa, rho * ca, -1.0)                          # eq. (32)
    e1 = yg + (yg * mu02 + xg * mu11 + mu21 + mu03) / a
    e2 = xg + (xg * mu20 + yg * mu11 + mu30 + mu12) / a
    L[3] = (0.0, 0.0, -a_n * inv_z, -a_n * e1, a_n * e2, 0.0)                  # eq. (35), corrected
