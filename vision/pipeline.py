"""From an image (or the dots' pixels) to the feature set the controller's visual tasks need.

Transport-free: :class:`VisionPipeline` runs in-process for the simulation and the tests, and
inside the vision node over Zenoh.  Per frame::

    image --detect--> uv (4, 2) --label--> uv in physical order --intrinsics--> xy (normalised)
          --depths (PnP or prior)--> Z (4,) --moment_features--> s (6,), L (6, 6), e = s - s*

Labels are the dots' physical identities: fixed once when the target is acquired
(:meth:`VisionPipeline._acquire`, :mod:`vision.correspondence`) and then tracked frame to frame
(:class:`vision.labelling.PointLabeller`), never re-derived from one image; α's error is
wrapped to (-π, π] (:func:`vision.features.wrap_alpha`).

Tracked frames (:meth:`VisionPipeline.process_image`): once the dots are detected and
labelled, each next frame measures each dot in a small window around its predicted position
(:class:`vision.tracking.DotTracker`); a tracked dot keeps its label, so labelling is trivial.
Full-image detection runs only at the start and when the tracker loses a dot (it left the
image, faded, moved faster than predicted, merged with another): that frame falls back to the
detector (window around the previous dots, then the full image) and the labels are kept by
the labeller from the previous frame, as without tracking.  ``FeatureSet.tracked`` and
``FeatureSet.track_lost`` (one of :data:`vision.tracking.TRACK_LOSS_REASONS`) say which path
a frame took and why; :attr:`VisionPipeline.track_counts` counts them.  Tracked frames keep
the PnP depths (:func:`vision.pose.pnp_depths`, IPPE in closed form) and the exact L: the
fast path is cheaper measurement, pose and features, not an approximation (docs/vision.md).

A lost target (dots missing, too many, merged, out of the image, degenerate) is *reported*:
``FeatureSet.valid`` is False, ``lost_reason`` one of :data:`LOST_REASONS` and ``lost_detail``
the explanation; nothing is raised, so a control loop never crashes on a bad frame.

:class:`vision.desired.DesiredFeatures` (s*, a*, Z*, the labelled pixels) is the goal, stored
as a small JSON file; it comes from a taught view (:meth:`VisionPipeline.teach`, image or
pixels) or from a desired camera-from-target pose (:meth:`DesiredFeatures.from_pose`).
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field

import numpy as np

from vision.camera import CameraIntrinsics
from vision.correspondence import (
    NoConsistentLabelling,
    assign_to_reference,
    first_view_permutation,
    pose_consistent_permutation,
)
from vision.detect import DetectorConfig, DotDetector, to_grey
from vision.exceptions import (
    DegenerateFeatures,
    DetectionError,
    InvalidPoints,
    PoseEstimationError,
    VisionError,
)
from vision.features import (
    METHODS,
    feature_error,
    moment_features,
    task_rows,
)
from vision.labelling import PointLabeller
from vision.desired import DesiredFeatures
from vision.pose import DEPTH_MODES, TargetPose, pnp_depths
from vision.target import TargetModel
from vision.tracking import TRACK_LOSS_REASONS, DotTracker, TrackerConfig, TrackLost

#: values of FeatureSet.lost_reason
LOST_REASONS = (
    "too_few_dots", "too_many_dots", "ambiguous_dots", "out_of_image", "detection_failed",
    "invalid_pixels", "degenerate", "pose_failed",
)


class TargetLost(VisionError):
    """Raised by :meth:`FeatureSet.task` when the feature set is not valid."""

    def __init__(self, reason: str | None, detail: str | None):
        self.reason = reason
        self.detail = detail
        super().__init__(f"target lost ({reason}): {detail}")


@dataclass(frozen=True, eq=False)
class FeatureSet:
    """The vision output of one frame.

    stamp [s]; valid; lost_reason (None or one of LOST_REASONS) and lost_detail (message);
    s (6,) features (x_g, y_g, alpha [rad], a_n [m], s_x, s_y); L (6, 6) interaction matrix
    (camera twist in the camera frame); error = s - s* with alpha wrapped (vision.features.wrap_alpha)
    (None when no desired features are set); uv (4, 2) labelled pixels [px]; xy (4, 2)
    normalised coordinates; depths (4,) [m]; depth_source "pnp", "prior" or "prior_fallback"
    (PnP failed); target_pose camera-from-target (TargetPose) or None; timings [s] per stage
    ("detect" (on tracked frames: the tracker's measurement), "label", "pose", "features",
    "total"); tracked: the dots were measured by the tracker (no detection); track_lost: why
    the tracker gave up on this frame (one of vision.tracking.TRACK_LOSS_REASONS; the frame
    then went through detection), else None.  When not valid, s, L, error, xy, depths
    are None (uv holds the raw pixels if there were any).
    """

    stamp: float
    valid: bool
    lost_reason: str | None = None
    lost_detail: str | None = None
    s: np.ndarray | None = None
    L: np.ndarray | None = None
    error: np.ndarray | None = None
    uv: np.ndarray | None = None
    xy: np.ndarray | None = None
    depths: np.ndarray | None = None
    depth_source: str | None = None
    target_pose: TargetPose | None = None
    timings: dict = field(default_factory=dict)
    tracked: bool = False
    track_lost: str | None = None

    def task(self, name: str) -> tuple[np.ndarray, np.ndarray]:
        """(error[rows], L[rows]) of a visual task (vision.features.TASK_NAMES: "centre", "alpha",
        "area", "third_order").

        Raises TargetLost when the set is not valid or has no desired features."""
        if not self.valid or self.error is None:
            raise TargetLost(self.lost_reason or "no_desired", self.lost_detail or "no desired features set")
        rows = list(task_rows(name))
        return self.error[rows], self.L[rows]


def lost_feature_set(stamp, reason: str, detail: str, uv=None, timings=None, *, track_lost: str | None = None) -> FeatureSet:
    """A FeatureSet reporting a lost target (reason: one of LOST_REASONS; track_lost: why the
    tracker gave up first, if it was tracking)."""
    return FeatureSet(stamp=float(stamp), valid=False, lost_reason=reason, lost_detail=detail,
                      uv=None if uv is None else np.asarray(uv, dtype=float), timings=timings or {},
                      track_lost=track_lost)


# ---------------------------------------------------------------------------- pipeline
class VisionPipeline:
    """Image or pixels -> FeatureSet (see the module docstring).

    intrinsics: the camera; target: the dot rectangle (default 0.20 x 0.14 m); desired: goal
    features (may be set later with :meth:`set_desired` or :meth:`teach`); depth_mode: "pnp"
    (target pose by IPPE, falling back to the prior depth if PnP fails) or "prior" (one depth
    for every point); depth_prior [m]: defaults to the desired depth Z*; feature_method:
    "exact" (chain rule) or "paper" (approximations, for comparison); detector_config:
    detection settings; roi_search: look for the dots in a window around the previous ones
    first (full image on failure); border_margin_px: pixels closer than this to the image edge
    (process_pixels) count as out of the image; tracking: measure the dots of the next frames
    in small windows around their predicted positions (:class:`vision.tracking.DotTracker`,
    settings ``tracker_config``), detection only at the start and after a loss.
    """

    def __init__(self, intrinsics: CameraIntrinsics, target: TargetModel | None = None,
                 desired: DesiredFeatures | None = None, *, depth_mode: str = "pnp",
                 depth_prior: float | None = None, feature_method: str = "exact",
                 detector_config: DetectorConfig | None = None, roi_search: bool = True,
                 roi_margin_px: float = 40.0, border_margin_px: float = 0.0, tracking: bool = True,
                 tracker_config: TrackerConfig | None = None):
        if depth_mode not in DEPTH_MODES:
            raise VisionError(f"depth_mode must be one of {DEPTH_MODES}, got {depth_mode!r}")
        if feature_method not in METHODS:
            raise VisionError(f"feature_method must be one of {METHODS}, got {feature_method!r}")
        self.intrinsics = intrinsics
        # the goal's own target when it says which (a desired-features file stores it)
        self.target = target or (desired.target if desired is not None and desired.target is not None else TargetModel())
        self.depth_mode = depth_mode
        self.feature_method = feature_method
        self._depth_prior = depth_prior
        self.detector = DotDetector(detector_config, expected=self.target.count)
        self.roi_search = roi_search
        self.roi_margin_px = float(roi_margin_px)
        self.border_margin_px = float(border_margin_px)
        self.labeller = PointLabeller()
        #: how the labels of the last acquisition were fixed: "reference", "pose" or "image"
        self.last_acquisition: str | None = None
        self._roi: tuple[int, int, int, int] | None = None
        #: the tracked-dot fast path of process_image (None: detection on every frame)
        self.tracker: DotTracker | None = DotTracker(tracker_config) if tracking else None
        #: frames by path since construction: "tracked", "detected" (detection ran), and per
        #: tracker loss reason (vision.tracking.TRACK_LOSS_REASONS) the frames that fell back;
        #: "not_trackable": detected frames whose dots the tracker could not start on
        self.track_counts: dict[str, int] = dict.fromkeys(("tracked", "detected", *TRACK_LOSS_REASONS, "not_trackable"), 0)
        #: why the tracker last gave up or could not start (TrackLost), for logs
        self.last_track_loss: TrackLost | None = None
        self._last_perm: np.ndarray | None = None
        if intrinsics.distortion is None:  # pixel_to_normalized's arithmetic, without its checks
            self._principal = np.array([intrinsics.cx, intrinsics.cy])
            self._focal = np.array([intrinsics.fx, intrinsics.fy])
        else:
            self._principal = self._focal = None
        self.desired: DesiredFeatures | None = None
        if desired is not None:
            self.set_desired(desired)
        if depth_mode == "prior" and self.depth_prior is None:
            raise VisionError("depth_mode='prior' needs depth_prior [m] or desired features (their Z*)")

    @property
    def depth_prior(self) -> float | None:
        """A-priori depth [m]: the given one, else the desired depth Z*."""
        if self._depth_prior is not None:
            return float(self._depth_prior)
        return None if self.desired is None else float(self.desired.depth_ref)

    def set_desired(self, desired: DesiredFeatures | None) -> None:
        """Set the goal; one taught with another target than this pipeline's is refused (its
        depths, hence its features, would be wrong)."""
        if desired is not None and desired.target is not None and desired.target != self.target:
            raise VisionError(f"the goal was taught with another target ({desired.target.describe()}) than this pipeline's ({self.target.describe()})")
        self.desired = desired

    def reset(self) -> None:
        """Forget the previous frame: next labels are assigned afresh, the search is full-image."""
        self.labeller.reset()
        self._roi = None
        if self.tracker is not None:
            self.tracker.reset()

    # ------------------------------------------------------------------ frames
    def process_image(self, image, stamp: float, *, reference_uv=None) -> FeatureSet:
        """Detect (or track) the dots in ``image`` (grey or colour) and compute the feature set.

        With tracking on and a track held, the dots are measured around their predicted
        positions (:class:`vision.tracking.DotTracker`) and keep their labels; when the tracker
        loses a dot, the frame falls back to detection (``FeatureSet.track_lost`` says why).
        ``reference_uv`` (4, 2) [px], optional: where the physical dots 0..3 are expected (a
        model's projection); used only when the target is acquired (:meth:`_acquire`)."""
        clock = time.perf_counter
        t0 = clock()
        tracker = self.tracker
        track_lost = None
        try:
            grey = to_grey(image)
        except VisionError as exc:
            self.reset()
            return lost_feature_set(stamp, "detection_failed", str(exc), timings={"detect": clock() - t0})
        if tracker is not None and tracker.active:
            try:
                centres = tracker.track(grey)
            except TrackLost as exc:
                track_lost = exc.reason
                self.track_counts[track_lost] += 1
                self.last_track_loss = exc
                if self.roi_search and tracker.lost_at is not None:  # search around the last tracked dots
                    self._roi = self._search_window(*tracker.lost_at)
            else:
                self.track_counts["tracked"] += 1
                return self._features(centres, stamp, labelled=True, check_bounds=False, t_start=t0,
                                      timings={"detect": clock() - t0}, tracked=True)
        self.track_counts["detected"] += 1
        try:
            detection = None
            if self.roi_search and self._roi is not None:
                try:
                    detection = self.detector.detect(grey, roi=self._roi)
                except DetectionError:
                    detection = None
            if detection is None:
                detection = self.detector.detect(grey)
        except DetectionError as exc:
            self.reset()
            return lost_feature_set(stamp, exc.reason, str(exc), timings={"detect": clock() - t0}, track_lost=track_lost)
        except VisionError as exc:
            self.reset()
            return lost_feature_set(stamp, "detection_failed", str(exc), timings={"detect": clock() - t0},
                                    track_lost=track_lost)
        t_detect = clock() - t0
        previous = self.labeller.previous  # labelled dots of the previous frame, if it was valid
        result = self._features(detection.uv, stamp, labelled=False, check_bounds=False, t_start=t0,
                                timings={"detect": t_detect}, reference_uv=reference_uv, track_lost=track_lost)
        if result.valid:
            if self.roi_search:
                self._roi = self._search_window(result.uv, detection.areas)
            if tracker is not None:
                try:
                    velocity = None if previous is None or previous.shape != result.uv.shape else result.uv - previous
                    tracker.start(grey, result.uv, detection.areas[self._last_perm], velocity)
                except TrackLost as exc:
                    self.track_counts["not_trackable"] += 1
                    self.last_track_loss = exc
        return result

    def process_pixels(self, uv, stamp: float, *, labelled: bool = False, reference_uv=None) -> FeatureSet:
        """Feature set from the dots' pixels (u, v) [px] (e.g. the simulator's analytic camera).

        ``uv`` (4, 2) in any order (labelled at acquisition, then tracked) or, with
        ``labelled=True``, in physical order (the simulator's model gives each dot's identity).
        ``reference_uv``: as for :meth:`process_image`.  Non-finite values (a dot behind the
        camera) or pixels outside the image give a lost feature set, not an exception."""
        return self._features(uv, stamp, labelled=labelled, check_bounds=True, t_start=time.perf_counter(),
                              timings={"detect": 0.0}, reference_uv=reference_uv)

    def teach(self, image=None, uv=None, *, labelled: bool = False, reference_uv=None) -> DesiredFeatures:
        """Record the current view (an image, or the dots' pixels) as the goal, set it, return it.

        The taught pixels are stored in physical order: ``uv`` as given with ``labelled``, the
        nearest assignment to ``reference_uv`` (a model's projection of the dots 0..3), or
        else the image rule (:func:`vision.labelling.initial_permutation`), which then defines
        the physical order.  Raises the detection error (or VisionError) if the view cannot
        serve as a goal."""
        if (image is None) == (uv is None):
            raise VisionError("teach needs exactly one of image or uv")
        if image is not None:
            uv = self.detector.detect(image).uv
        if reference_uv is not None:
            uv = np.asarray(uv, dtype=float)[assign_to_reference(uv, reference_uv)]
            labelled = True
        desired = DesiredFeatures.from_pixels(uv, self.intrinsics, self.target, depth_mode=self.depth_mode,
                                              depth_prior=self.depth_prior, labelled=labelled)
        self.set_desired(desired)
        self.reset()
        return desired

    # ------------------------------------------------------------------ internals
    def _search_window(self, uv: np.ndarray, areas: np.ndarray) -> tuple[int, int, int, int] | None:
        radius = float(np.sqrt(np.max(areas) / np.pi)) if len(areas) else 0.0
        margin = self.roi_margin_px + 4.0 * radius
        x0, y0 = np.floor(uv.min(axis=0) - margin).astype(int)
        x1, y1 = np.ceil(uv.max(axis=0) + margin).astype(int) + 1
        w, h = self.intrinsics.width, self.intrinsics.height
        x0, y0, x1, y1 = max(x0, 0), max(y0, 0), min(x1, w), min(y1, h)
        if (x1 - x0) * (y1 - y0) > 0.6 * w * h:
            return None
        return int(x0), int(y0), int(x1), int(y1)

    def _acquire(self, uv: np.ndarray, xy: np.ndarray, reference_uv) -> np.ndarray:
        """The dots' physical identities when the target is first seen (or seen again after a
        loss): the permutation putting ``uv`` in physical order (:mod:`vision.correspondence`).

        - ``reference_uv`` given (a model's projection): the nearest assignment to it;
        - else, with desired features taught (their pixels are in physical order) and PnP: the
          pose-consistent labelling nearest the taught orientation;
        - else the image rule (:func:`vision.labelling.initial_permutation`), which is what
          defines the physical order at teach time.
        ``last_acquisition`` says which was used."""
        if reference_uv is not None:
            self.last_acquisition = "reference"
            return assign_to_reference(uv, reference_uv)
        if self.desired is not None and self.depth_mode == "pnp" and len(self.desired.uv) == len(uv):
            self.last_acquisition = "pose"
            taught = self.intrinsics.pixel_to_normalized(self.desired.uv)
            return pose_consistent_permutation(xy, self.target, taught)
        self.last_acquisition = "image"
        return first_view_permutation(xy, self.target, self.depth_mode)

    def _normalized(self, uv: np.ndarray) -> np.ndarray:
        """(N, 2) normalised coordinates of checked (finite, (N, 2)) pixels [px]."""
        if self._focal is None:
            return self.intrinsics.pixel_to_normalized(uv)
        return (uv - self._principal) / self._focal

    def _features(self, uv, stamp, *, labelled: bool, check_bounds: bool, t_start: float, timings: dict,
                  reference_uv=None, tracked: bool = False, track_lost: str | None = None) -> FeatureSet:
        """Labels, depths and features of the dots' pixels ``uv``; ``tracked``: they come from
        the tracker (finite, (N, 2), in label order already)."""
        clock = time.perf_counter
        uv = np.asarray(uv, dtype=float)
        expected = self.target.count
        if not tracked:
            if uv.shape != (expected, 2) or not np.all(np.isfinite(uv)):
                self.reset()
                timings["total"] = clock() - t_start
                reason = "invalid_pixels" if uv.shape == (expected, 2) else "detection_failed"
                return lost_feature_set(stamp, reason, f"need {expected} finite pixels, got shape {uv.shape}", timings=timings,
                                        track_lost=track_lost)
            if check_bounds:
                inside = self.intrinsics.contains(uv, self.border_margin_px)
                if not np.all(inside):
                    self.reset()
                    timings["total"] = clock() - t_start
                    return lost_feature_set(stamp, "out_of_image", f"dot(s) {np.flatnonzero(~inside).tolist()} outside the image",
                                            uv=uv, timings=timings, track_lost=track_lost)
        t0 = clock()
        xy_raw = self._normalized(uv)
        if tracked:  # a tracked dot keeps its label
            uv_l, xy, perm = uv, xy_raw, None
            self.labeller.previous = uv
        else:
            try:
                if labelled:
                    perm = np.arange(expected)
                elif self.labeller.previous is None:
                    perm = self._acquire(uv, xy_raw, reference_uv)
                else:
                    perm = None
                if perm is None:
                    uv_l, perm = self.labeller.label(uv)
                else:
                    uv_l = uv[perm]
                    self.labeller.previous = uv_l
            except NoConsistentLabelling as exc:  # no labelling fits the model: a degenerate view
                self.reset()
                return lost_feature_set(stamp, "degenerate", str(exc), uv=uv, timings=timings, track_lost=track_lost)
            except InvalidPoints as exc:
                self.reset()
                return lost_feature_set(stamp, "invalid_pixels", str(exc), uv=uv, timings=timings, track_lost=track_lost)
            xy = xy_raw[perm]
        self._last_perm = perm
        t1 = clock()
        timings["label"] = t1 - t0

        pose, source = None, self.depth_mode
        depths = None
        if source == "pnp":
            try:
                depths, pose = pnp_depths(xy, self.target)
            except PoseEstimationError as exc:
                if self.depth_prior is None:
                    self.reset()
                    timings["pose"] = clock() - t1
                    return lost_feature_set(stamp, "pose_failed", str(exc), uv=uv_l, timings=timings, track_lost=track_lost)
                source = "prior_fallback"
        if depths is None:
            depths = np.full(expected, self.depth_prior)
        t2 = clock()
        timings["pose"] = t2 - t1

        desired = self.desired
        try:
            if desired is not None:
                f = moment_features(xy, depths, area_ref=desired.area_ref, depth_ref=desired.depth_ref,
                                    diagonal=desired.diagonal, method=self.feature_method)
                error = feature_error(f.s, desired.s_star)
            else:
                xt = xy - xy.mean(axis=0)
                f = moment_features(xy, depths, area_ref=float(np.sum(xt * xt)),
                                    depth_ref=float(1.0 / np.mean(1.0 / depths)), method=self.feature_method)
                error = None
        except (DegenerateFeatures, InvalidPoints) as exc:
            self.reset()
            timings["features"] = clock() - t2
            return lost_feature_set(stamp, "degenerate", str(exc), uv=uv_l, timings=timings, track_lost=track_lost)
        t3 = clock()
        timings["features"] = t3 - t2
        timings["total"] = t3 - t_start
        return FeatureSet(stamp=float(stamp), valid=True, s=f.s, L=f.L, error=error, uv=uv_l, xy=xy,
                          depths=depths, depth_source=source, target_pose=pose, timings=timings,
                          tracked=tracked, track_lost=track_lost)

