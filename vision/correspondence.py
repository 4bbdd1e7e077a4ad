"""The dots' physical identities at the first sight of the target (docs/method.md §5).

α is the angle of the oriented diagonal from dot 0 to dot 2, so the labels must be the dots'
physical identities, fixed once when the target is acquired and then tracked frame to frame
(:class:`vision.labelling.PointLabeller`).  A four-dot rectangle looks the same after a half
turn: labels re-derived from the image alone make the servo head for the *twin* pose, turned
180° about the target normal, which gives the same image.  Two ways to fix them here:

- :func:`assign_to_reference`: each detected dot takes the identity of the nearest of
  reference pixels in physical order (in simulation: the model's dots projected by the known
  camera pose; on a cell: dots predicted from the robot's kinematics);
- :func:`pose_consistent_permutation`: on a real camera, from the target model and the dot
  order stored at teach time (``desired.json`` keeps the taught pixels in physical order): of
  the labellings that fit the model (PnP), the one whose target orientation is nearest the
  taught one.  Images alone cannot tell a rectangle from its half-turned twin, so this
  assumes the target turned by less than 90° about its normal between the taught view and
  the first frame; beyond that, give the labels from a model (:func:`assign_to_reference`).
"""

from __future__ import annotations

import itertools

import numpy as np

from vision.exceptions import InvalidPoints, PoseEstimationError
from vision.geometry import rotation_angle
from vision.labelling import initial_permutation, order_by_angle
from vision.pose import estimate_pose
from vision.target import TargetModel

#: a labelling fits the model when its reprojection rms is within this factor of the best one
#: (plus :data:`FIT_SLACK`): the twin fits as well as the truth, a quarter-turn does not
FIT_FACTOR = 3.0
FIT_SLACK = 1e-4  # [normalised image units] ≈ 0.05 px at f = 500 px
#: no labelling fits the model when the best reprojection rms exceeds this [normalised units]
#: (≈ 5 px at f = 500 px: not four dots of the target)
MAX_FIT_RMS = 0.01


class NoConsistentLabelling(InvalidPoints):
    """No labelling of the detected dots fits the target model: ``rms`` the best
    reprojection error reached [normalised units]."""

    def __init__(self, rms: float, shape: tuple) -> None:
        self.rms = rms
        super().__init__(f"no labelling of the dots fits the target model (best rms {rms:.3g})", shape)


def _check(uv, name: str = "points") -> np.ndarray:
    p = np.asarray(uv, dtype=float)
    if p.ndim != 2 or p.shape[1] != 2 or not np.all(np.isfinite(p)):
        raise InvalidPoints(f"{name} must be a finite (N, 2) array", tuple(p.shape))
    return p


def assign_to_reference(uv, reference_uv) -> np.ndarray:
    """Permutation ``perm`` with ``uv[perm][k]`` the detected dot nearest (least total squared
    distance [px²], over all assignments) to ``reference_uv[k]``, the physical dot k."""
    p, ref = _check(uv), _check(reference_uv, "reference points")
    if p.shape != ref.shape:
        raise InvalidPoints(f"{len(p)} detected dots for {len(ref)} reference dots", tuple(p.shape))
    if len(p) > 8:
        raise InvalidPoints("assignment by exhaustive search is for at most 8 dots", tuple(p.shape))
    d2 = ((p[None, :, :] - ref[:, None, :]) ** 2).sum(axis=2)  # d2[k, i]: reference k to detected i
    best, best_cost = None, np.inf
    for perm in itertools.permutations(range(len(p))):
        cost = d2[np.arange(len(p)), perm].sum()
        if cost < best_cost:
            best, best_cost = perm, cost
    return np.asarray(best, dtype=int)


def pose_consistent_permutation(xy, target: TargetModel, taught_xy) -> np.ndarray:
    """Permutation ``perm`` putting the detected normalised points ``xy`` in physical order,
    given the taught view's normalised points ``taught_xy`` in physical order (module doc).

    Candidates: the cyclic relabellings of the dots' angular order (a planar target seen from
    its front keeps its orientation).  Those whose PnP fit is within :data:`FIT_FACTOR` of the
    best are consistent with the model; of them, the one whose camera-from-target rotation is
    nearest the taught one wins.  Raises :class:`NoConsistentLabelling`."""
    p = _check(xy)
    taught = estimate_pose(_check(taught_xy, "taught points"), target)
    order = order_by_angle(p)
    fits = []
    for k in range(len(order)):
        candidate = np.roll(order, -k)
        try:
            pose = estimate_pose(p[candidate], target)
        except PoseEstimationError:
            continue
        if np.isfinite(pose.reprojection_rms) and pose.t[2] > 0:  # the target in front of the camera
            fits.append((pose.reprojection_rms, rotation_angle(pose.R, taught.R), candidate))
    best_rms = min((f[0] for f in fits), default=float("inf"))
    if best_rms > MAX_FIT_RMS:
        raise NoConsistentLabelling(best_rms, tuple(p.shape))
    consistent = [f for f in fits if f[0] <= FIT_FACTOR * best_rms + FIT_SLACK]
    return min(consistent, key=lambda f: f[1])[2]


def first_view_permutation(xy, target: TargetModel, depth_mode: str) -> np.ndarray:
    """Labels for a first view with nothing to match (no reference, no taught order): the image
    rule (:func:`vision.labelling.initial_permutation`, which defines the physical order at
    teach time).  The rule can take a short edge for a long one under strong perspective; with
    PnP available (``depth_mode`` "pnp"), the rule's labelling and the one shifted by one point
    are both fitted to the model and the better fit wins."""
    perm = initial_permutation(xy)
    if depth_mode != "pnp":
        return perm
    best, best_rms = perm, np.inf
    for candidate in (perm, np.roll(perm, -1)):
        try:
            rms = estimate_pose(xy[candidate], target).reprojection_rms
        except PoseEstimationError:
            continue
        if rms < best_rms * 0.5 or (candidate is perm and rms <= best_rms):
            best, best_rms = candidate, rms
    return best
