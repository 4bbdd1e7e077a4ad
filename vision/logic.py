"""The vision program's transport-free core (:class:`VisionLogic`): a frame message in, a
feature-set message out; and when a frame is processed in its callback (:class:`FramePacing`).

The program around them (subscriptions, the simulated camera's reference queries, teaching,
Zenoh) is :mod:`vision.node`.
"""

from __future__ import annotations

from collections.abc import Callable

import numpy as np

from hal.messages import DotPixelsMsg, ImageMsg
from hal.runtime.health import now_stamp
from vision.messages import N_FEATURES, FeatureSetMsg
from vision.pipeline import lost_feature_set


def feature_message(seq: int, fs, image_seq: int, image_stamp: float) -> FeatureSetMsg:
    """The wire form of a :class:`vision.pipeline.FeatureSet`."""
    if fs.valid:
        return FeatureSetMsg(seq, now_stamp(), image_seq, image_stamp, True, "", fs.s, fs.L, fs.uv, fs.depths)
    reason = fs.lost_reason or "lost"
    if fs.lost_detail:
        reason = f"{reason}: {fs.lost_detail}"
    return FeatureSetMsg(seq, now_stamp(), image_seq, image_stamp, False, reason, np.zeros(N_FEATURES), np.zeros((N_FEATURES, N_FEATURES)), np.zeros((0, 2)), np.zeros(0))


class FramePacing:
    """Whether a frame is processed in its Zenoh callback (at once) or handed to the
    program's loop, which takes only the latest frame.

    In the callback, frames that arrive during the processing wait in the transport and are
    all processed in turn; so it is done only while a frame's processing [s] (last one) takes
    under ``fraction`` of the interval [s] between the last two frames.  Slower than that
    (a fast camera, a slow frame), frames go to the loop, and those that arrive while one is
    processed are skipped, never queued.  Times on one monotonic clock [s]."""

    def __init__(self, fraction: float = 0.5) -> None:
        self.fraction = fraction
        self.processing_s = 0.0
        self.interval_s = float("inf")
        self._last_rx: float | None = None

    def inline(self, rx: float) -> bool:
        """A frame arrived at ``rx`` [s]: process it in the callback?"""
        if self._last_rx is not None:
            self.interval_s = rx - self._last_rx
        self._last_rx = rx
        return self.processing_s < self.fraction * self.interval_s

    def processed(self, duration_s: float) -> None:
        """A frame's processing took ``duration_s`` [s]."""
        self.processing_s = duration_s


class VisionLogic:
    """Transport-free core: a frame message in, a feature-set message out.

    ``reference_source(image_seq)``, optional: the model's projection [px] of the dots 0..3
    in that image, or None (a simulated camera answers it, :func:`query_reference`). It is
    asked only when the pipeline is about to acquire the target (the first image, or after
    a loss), which then labels the detected dots by the nearest assignment to it instead of
    by the image alone; ``reference_acquisitions`` counts those acquisitions."""

    def __init__(self, pipeline, reference_source: Callable[[int], np.ndarray | None] | None = None) -> None:
        self.pipeline = pipeline
        self.seq = 0
        self.reference_source = reference_source
        self.reference_acquisitions = 0

    def _acquiring(self) -> bool:
        """True when the pipeline's next image acquires the target (no track, no labels held)."""
        tracker = self.pipeline.tracker
        return self.pipeline.labeller.previous is None and (tracker is None or not tracker.active)

    def _will_ask(self) -> bool:
        """Would the next image's processing ask ``reference_source``?"""
        return self.reference_source is not None and self._acquiring()

    def reference_for(self, image_seq: int) -> np.ndarray | None:
        """The dots' projection [px] in image ``image_seq`` from ``reference_source`` when the
        pipeline is about to acquire the target, else None (no question asked)."""
        if not self._will_ask():
            return None
        uv = self.reference_source(image_seq)
        if uv is None or np.shape(uv) != (self.pipeline.target.count, 2) or not np.all(np.isfinite(uv)):
            return None
        self.reference_acquisitions += 1
        return np.asarray(uv, dtype=float)

    def will_ask_reference(self, frame) -> bool:
        """Would processing ``frame`` ask ``reference_source`` (an image frame while the
        pipeline is about to acquire the target)?  The program then processes it in its own
        loop rather than in a Zenoh callback, which must not wait for a query's answer."""
        return isinstance(frame, ImageMsg) and self._will_ask()

    def _check_size(self, width: int, height: int) -> str:
        intr = self.pipeline.intrinsics
        if (width, height) != (intr.width, intr.height):
            return f"frame is {width}x{height}, the camera intrinsics are {intr.width}x{intr.height}"
        return ""

    def process(self, frame: ImageMsg | DotPixelsMsg):
        """Feature set (pipeline's :class:`FeatureSet`) of one frame message."""
        mismatch = self._check_size(frame.width, frame.height)
        if mismatch:
            return lost_feature_set(frame.stamp, "invalid_pixels", mismatch)
        if isinstance(frame, DotPixelsMsg):
            uv = np.asarray(frame.uv, dtype=float)
            if uv.size and (not np.all(np.isfinite(uv)) or (uv < -0.5).any() or (uv[:, 0] > frame.width - 0.5).any() or (uv[:, 1] > frame.height - 0.5).any()):
                self.pipeline.reset()
                return lost_feature_set(frame.stamp, "invalid_pixels", f"dot pixels outside the {frame.width}x{frame.height} image or not finite")
            if not frame.visible:
                self.pipeline.reset()
                return lost_feature_set(frame.stamp, "out_of_image", f"only {frame.uv.shape[0]} dot(s) in front of the camera and inside the image")
            # the simulator's dots come in the target's physical order: no labelling from the image
            return self.pipeline.process_pixels(frame.uv, frame.stamp, labelled=True)
        try:
            image = frame.to_array()
        except ValueError as exc:
            return lost_feature_set(frame.stamp, "detection_failed", str(exc))
        return self.pipeline.process_image(image, frame.stamp, reference_uv=self.reference_for(frame.seq))

    def step(self, frame: ImageMsg | DotPixelsMsg) -> FeatureSetMsg:
        fs = self.process(frame)
        self.seq += 1
        return feature_message(self.seq, fs, frame.seq, frame.stamp)
