"""Consistent labels for the four dots, from frame to frame.

alpha depends on which two points form the diagonal, so the detector's arbitrary blob order
must be turned into the target model's order (vision/target.py: 0 -> 1 a long edge, clockwise as
seen by the camera, i.e. increasing atan2(v, u) in the image, diagonal (0, 2)):

1. sort the points by angle around their centroid (a planar target seen from its front keeps its
   orientation, so this gives the model's cyclic order up to a rotation of the labels);
2. first frame (or after a loss): start on a long edge.  Each pair of opposite edges is measured
   by the sum of its two lengths, which is less sensitive to perspective than one edge; of the
   two long-edge starts (a half turn apart: the same diagonal, alpha differing by pi, which the
   error wraps), take the one whose first edge points most along +u, so an upright view gets
   the model's labels;
3. next frames: the cyclic relabelling nearest (sum of squared pixel distances) to the previous
   labelled points.

The long-edge rule is ambiguous when perspective makes the short sides look as long as the long
ones (tilt of about 45 deg about the short-side axis for a 0.20 x 0.14 m target); tracking is
what keeps the labels right through such views.
"""

from __future__ import annotations

import numpy as np

from vision.exceptions import InvalidPoints


def order_by_angle(uv) -> np.ndarray:
    """Indices sorting the points by increasing atan2(v - v_c, u - u_c) around their centroid."""
    p = np.asarray(uv, dtype=float)
    d = p - p.mean(axis=0)
    return np.argsort(np.arctan2(d[:, 1], d[:, 0]), kind="stable")


def _check(uv) -> np.ndarray:
    p = np.asarray(uv, dtype=float)
    if p.ndim != 2 or p.shape[1] != 2 or p.shape[0] < 3 or not np.all(np.isfinite(p)):
        raise InvalidPoints("labelling needs an (N, 2) array of finite points, N >= 3", tuple(p.shape))
    return p


def initial_permutation(uv) -> np.ndarray:
    """Permutation ``perm`` such that ``uv[perm]`` is in the model order (no previous frame)."""
    p = _check(uv)
    order = order_by_angle(p)
    q = p[order]
    n = len(q)
    edges = np.roll(q, -1, axis=0) - q  # edge k goes from q[k] to q[k+1]
    lengths = np.hypot(edges[:, 0], edges[:, 1])
    if n == 4:
        starts = (0, 2) if lengths[0] + lengths[2] >= lengths[1] + lengths[3] else (1, 3)
    else:
        starts = tuple(np.flatnonzero(lengths >= lengths.max() * (1 - 1e-12)))
    along_u = [edges[k, 0] / max(lengths[k], 1e-300) for k in starts]
    start = starts[int(np.argmax(along_u))]
    return np.roll(order, -start)


def nearest_permutation(uv, previous) -> np.ndarray:
    """Cyclic relabelling of the angle order nearest to the previous labelled points."""
    p = _check(uv)
    prev = np.asarray(previous, dtype=float)
    if prev.shape != p.shape:
        raise InvalidPoints(f"previous labelled points have shape {prev.shape}, current {p.shape}", tuple(p.shape))
    order = order_by_angle(p)
    n = len(order)
    rotations = _cyclic_rotations(n)  # (n, n): row k = (k, k+1, ...) mod n
    candidates = order[rotations]  # candidate permutations
    costs = ((p[candidates] - prev) ** 2).sum(axis=(1, 2))
    return candidates[int(np.argmin(costs))]


_ROTATIONS: dict[int, np.ndarray] = {}


def _cyclic_rotations(n: int) -> np.ndarray:
    if n not in _ROTATIONS:
        _ROTATIONS[n] = (np.arange(n)[:, None] + np.arange(n)[None, :]) % n
    return _ROTATIONS[n]


class PointLabeller:
    """Labels points frame after frame: :func:`initial_permutation` first, then tracking."""

    def __init__(self) -> None:
        self.previous: np.ndarray | None = None

    def reset(self) -> None:
        """Forget the previous frame (after a loss of the target): the next frame is labelled afresh."""
        self.previous = None

    def label(self, uv) -> tuple[np.ndarray, np.ndarray]:
        """(labelled points, permutation) with labelled = uv[permutation]; remembers them."""
        p = _check(uv)
        if self.previous is None or self.previous.shape != p.shape:
            perm = initial_permutation(p)
        else:
            perm = nearest_permutation(p, self.previous)
        labelled = p[perm]
        self.previous = labelled
        return labelled, perm
