"""``vservo bench vision``: time per 640x480 frame from image to features and interaction matrix.

Frames are rendered once (the target seen from 24 poses along a path, with blur and noise) and
cycled.  Reported, median and p99 [µs]: detection (full image and in the window around the
previous dots), labelling, pose (``pose_pnp``: :func:`vision.pose.pnp_depths`, the closed-form
IPPE; ``pose_opencv_ippe``, its baseline in the same run: ``cv2.solvePnP`` with IPPE and the
same depths), features (exact and paper), the whole pipeline on grey and BGR frames with and
without the window search, and the pipeline's own per-stage split.
Also the detection accuracy on these frames and the singular values of the stacked 6x6 at
the reference desired pose.

The tracked-dot fast path (issue 16), beside the window-detection pipeline of the same run:

- ``tracked_frame``: one tracked frame, image to features and L (the pipeline with
  ``tracking=True``; the same 24 frames played forth and back, so the motion stays smooth;
  only the frames the tracker measured count, ``tracking_counts`` says how many fell back);
  ``tracked_frame_split`` its stages (``other``: the rest of the frame, the total minus the
  stages); the window pipeline (``pipeline_grey_window``, tracking
  off: detection in the window around the previous dots on every frame) is its baseline;
  ``tracked_frame_portable`` the same frames as an install without a C compiler runs them: the
  tracker's windows by its five OpenCV calls per dot, the pose by ``cv2.solvePnP`` and the
  features by their numpy formula (the portable paths), instead of the compiled
  :mod:`vision._window_moments` and :mod:`vision._frame_math` (the same numbers; ``compiled``
  says which the install built: without them ``tracked_frame`` is that path too);
- ``centroid_error_px``: worst tracked centroid error [px] on anti-aliased discs of radius
  6-15 px at random sub-pixel centres, noise sigma = 2 grey levels
  (:func:`vision.synthetic.random_dot_sequence`, seeds 0..39, 3 tracked frames of 4 dots
  each), ``detector_centroid_error_px`` the detector's on the same frames.
"""

from __future__ import annotations

import contextlib

import numpy as np

from hal.tools.bench import time_calls, timing_summary
from hal.tools.doctor import compiled_vision
from vision.camera import CameraIntrinsics
from vision.detect import DotDetector
from vision.features import moment_features
from vision.geometry import rotation_about, transform, viewing_pose
from vision.labelling import PointLabeller
from vision.desired import DesiredFeatures
from vision.pipeline import VisionPipeline
from vision.pose import estimate_pose, pnp_depths
from vision.synthetic import random_dot_sequence, render_target
from vision.target import TargetModel
from vision.tracking import DotTracker

#: the reference desired pose used in tests and docs: centred at 0.6 m, tilted 20 deg about the
#: target's long-side axis (about the short-side axis the stacked 6x6 is singular near 20.8 deg)
DESIRED_POSE = viewing_pose(0.6, (1, 0, 0), 20.0)


def _frames(K, target, count):
    poses, images = [], []
    for k in range(count):
        s = k / count
        R = rotation_about((0, 0, 1), 0.6 * s) @ rotation_about((1, 0.4, 0), 0.3 + 0.2 * s)
        t = np.array([0.03 * np.sin(6 * s), 0.02 * s, 0.75 - 0.1 * s])
        poses.append((R, t))
        images.append(render_target(K, target, R, t, supersample=2, blur_sigma=0.8, noise_sigma=2.0, rng=k))
    return poses, images


def _cycle(items):
    state = {"i": 0}

    def nxt():
        state["i"] = (state["i"] + 1) % len(items)
        return items[state["i"]]

    return nxt


def centroid_errors(seeds) -> tuple[float, float]:
    """(tracker's, detector's) worst centroid error [px] on the random dot sequences of ``seeds``."""
    detector = DotDetector()
    worst_track = worst_detect = 0.0
    for seed in seeds:
        images, centres, radii = random_dot_sequence(seed)
        tracker = DotTracker()
        tracker.start(images[0], centres[0], np.pi * radii**2)
        for img, truth in zip(images[1:], centres[1:]):
            worst_track = max(worst_track, float(np.linalg.norm(tracker.track(img) - truth, axis=1).max()))
            uv = detector.detect(img).uv
            worst_detect = max(worst_detect, float(np.linalg.norm(uv[:, None] - truth[None], axis=2).min(axis=0).max()))
    return worst_track, worst_detect


@contextlib.contextmanager
def portable_paths():
    """The pose and the features by their portable paths (``cv2.solvePnP``, numpy) while inside
    (what an install without a compiler runs; the tracker's own switch is
    ``DotTracker(compiled=False)``)."""
    import vision.features
    import vision.pose

    saved = vision.pose._compiled_ippe, vision.features._compiled_moment_terms
    vision.pose._compiled_ippe = vision.features._compiled_moment_terms = None
    try:
        yield
    finally:
        vision.pose._compiled_ippe, vision.features._compiled_moment_terms = saved


def tracked_case(K, target, desired, frames, n: int, compiled: bool | None = None) -> dict:
    """Time the tracking pipeline frame by frame over ``frames`` (cycled); only tracked frames
    count in ``total`` and ``split``; ``counts`` are the pipeline's track counts over the run;
    ``compiled``: the tracker's window measurement (:class:`vision.tracking.DotTracker`)."""
    import time

    pipe = VisionPipeline(K, target, desired)
    pipe.tracker = DotTracker(pipe.tracker.config, compiled=compiled)
    nxt_img = _cycle(frames)
    clock = time.perf_counter
    totals, stages = [], {"detect": [], "label": [], "pose": [], "features": [], "other": []}
    for i in range(n + 100):
        image = nxt_img()
        t0 = clock()
        fs = pipe.process_image(image, 0.0)
        dt = clock() - t0
        if not fs.valid:
            raise RuntimeError(f"benchmark frame lost: {fs.lost_reason}: {fs.lost_detail}")
        if i >= 100 and fs.tracked:
            totals.append(dt)
            timings = fs.timings
            for key in ("detect", "label", "pose", "features"):
                stages[key].append(timings[key])
            stages["other"].append(dt - timings["detect"] - timings["label"] - timings["pose"] - timings["features"])
    if not totals:
        raise RuntimeError(f"no frame was tracked: {pipe.track_counts}, last loss {pipe.last_track_loss}")
    return {"total": timing_summary(totals), "split": {key: timing_summary(v) for key, v in stages.items()},
            "counts": dict(pipe.track_counts)}


def run(quick: bool = False) -> dict:
    n = 300 if quick else 3000
    K = CameraIntrinsics.from_fovy(640, 480, 50.0)
    target = TargetModel()
    desired = DesiredFeatures.from_pose(*DESIRED_POSE, K, target)
    poses, images = _frames(K, target, 24)
    bgr = [np.repeat(img[:, :, None], 3, axis=2) for img in images]
    detector = DotDetector()
    truths = [K.project(transform(R, t, target.points)) for R, t in poses]

    # accuracy of the detector on these frames
    errors = []
    for img, truth in zip(images, truths):
        uv = detector.detect(img).uv
        d = np.linalg.norm(uv[:, None] - truth[None], axis=2)
        errors.append(d.min(axis=0).max())

    out: dict = {"frame": "640x480 grey, 4 dots, blur 0.8 px, noise 2 grey levels", "iterations": n}
    nxt = _cycle(images)
    out["detect_full_image"] = timing_summary(time_calls(lambda: detector.detect(nxt()), n))
    pipe_probe = VisionPipeline(K, target, desired)
    rois = []
    for img in images:
        pipe_probe.reset()
        pipe_probe.process_image(img, 0.0)
        pipe_probe.process_image(img, 0.0)
        rois.append(pipe_probe._roi)
    pairs = list(zip(images, rois))
    nxt_pair = _cycle(pairs)

    def detect_window():
        img, roi = nxt_pair()
        return detector.detect(img, roi=roi)

    out["detect_window"] = timing_summary(time_calls(detect_window, n))

    uvs = [detector.detect(img).uv for img in images]
    labeller = PointLabeller()
    nxt_uv = _cycle(uvs)
    out["label_tracking"] = timing_summary(time_calls(lambda: labeller.label(nxt_uv()), n))
    xys = [K.pixel_to_normalized(truth) for truth in truths]
    nxt_xy = _cycle(xys)
    out["pose_pnp"] = timing_summary(time_calls(lambda: pnp_depths(nxt_xy(), target), n))

    def opencv_depths():
        xy = nxt_xy()
        return estimate_pose(xy, target).depths_along_rays(xy)

    out["pose_opencv_ippe"] = timing_summary(time_calls(opencv_depths, n))
    depths = [transform(R, t, target.points)[:, 2] for R, t in poses]
    xz = list(zip(xys, depths))
    nxt_xz = _cycle(xz)
    for method in ("exact", "paper"):
        def feats(method=method):
            xy, z = nxt_xz()
            return moment_features(xy, z, area_ref=desired.area_ref, depth_ref=desired.depth_ref, method=method)
        out[f"features_{method}"] = timing_summary(time_calls(feats, n))

    def pipeline_case(frames, **options):
        pipe = VisionPipeline(K, target, desired, tracking=False, **options)
        nxt_img = _cycle(frames)
        stages = {"detect": [], "label": [], "pose": [], "features": []}

        def step():
            fs = pipe.process_image(nxt_img(), 0.0)
            if not fs.valid:
                raise RuntimeError(f"benchmark frame lost: {fs.lost_reason}: {fs.lost_detail}")
            for key, values in stages.items():
                values.append(fs.timings[key])

        total = timing_summary(time_calls(step, n))
        split = {key: timing_summary(v[-n:]) for key, v in stages.items()}
        return {"total": total, "split": split}

    forth_and_back = images + images[-2:0:-1]
    tracked = tracked_case(K, target, desired, forth_and_back, n)
    out["tracked_frame"] = tracked["total"]
    out["tracked_frame_split"] = tracked["split"]
    out["tracking_counts"] = tracked["counts"]
    out["compiled"] = compiled_vision()
    with portable_paths():
        out["tracked_frame_portable"] = tracked_case(K, target, desired, forth_and_back, n, compiled=False)["total"]
    out["pipeline_grey_window"] = pipeline_case(images)
    out["pipeline_grey_full_image"] = pipeline_case(images, roi_search=False)
    out["pipeline_bgr_window"] = pipeline_case(bgr)
    pixel_pipe = VisionPipeline(K, target, desired)
    nxt_truth = _cycle(truths)
    out["pipeline_pixels"] = timing_summary(time_calls(lambda: pixel_pipe.process_pixels(nxt_truth(), 0.0), n))

    median = out["pipeline_grey_window"]["total"]["median_us"]
    out["summary"] = {
        "image_to_features_median_us": median,
        "image_to_features_p99_us": out["pipeline_grey_window"]["total"]["p99_us"],
        "full_image_search_median_us": out["pipeline_grey_full_image"]["total"]["median_us"],
        "window_speedup": out["pipeline_grey_full_image"]["total"]["median_us"] / median,
        "paper_over_exact_features": out["features_paper"]["median_us"] / out["features_exact"]["median_us"],
        "max_centroid_error_px": float(max(errors)),
    }
    worst_track, worst_detect = centroid_errors(range(10 if quick else 40))
    out["centroid_error_px"] = worst_track
    out["detector_centroid_error_px"] = worst_detect
    out["summary"]["tracked_frame_median_us"] = out["tracked_frame"]["median_us"]
    out["ratios"] = {
        "window_over_tracked_frame": median / out["tracked_frame"]["median_us"],
        "portable_over_tracked_frame": out["tracked_frame_portable"]["median_us"] / out["tracked_frame"]["median_us"],
        "tracked_over_detector_centroid_error": worst_track / worst_detect,
        "window_speedup": out["summary"]["window_speedup"],
        "paper_over_exact_features": out["summary"]["paper_over_exact_features"],
        "opencv_over_closed_form_pose": out["pose_opencv_ippe"]["median_us"] / out["pose_pnp"]["median_us"],
    }
    out["targets"] = {"pipeline_grey_window.total": 2000.0, "tracked_frame": 100.0, "features_exact": 30.0}
    sv = moment_features(K.pixel_to_normalized(desired.uv), transform(*DESIRED_POSE, target.points)[:, 2],
                         area_ref=desired.area_ref, depth_ref=desired.depth_ref).singular_values()
    out["desired_pose"] = {"pose": "centred, 0.6 m, tilted 20 deg about the long-side axis",
                           "singular_values": [float(v) for v in sv], "condition_number": float(sv[0] / sv[-1])}
    return out
