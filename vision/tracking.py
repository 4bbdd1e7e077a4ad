"""Tracked-dot fast path: each dot measured in a small window around its predicted position.

Once the dots are detected and labelled (:class:`vision.detect.DotDetector`, acquisition in
:class:`vision.pipeline.VisionPipeline`), :class:`DotTracker` follows them frame to frame
without any full-image step, and a tracked dot keeps its identity (its row), so labelling
is trivial on tracked frames.  Per frame and per dot k:

1. prediction: constant velocity from the two previous frames, p_k = c_k + (c_k - c_k^prev);
2. window: a (2h + 1)^2 square centred on the pixel nearest p_k, h = ceil(r_k + pad_px +
   margin_px + 2 |v_k|) [px] (r_k the dot's radius from its area, v_k its last displacement:
   a reversal of the motion at full speed still fits; on the first frame after a start
   without a known velocity, ``start_margin_px`` instead of 2 |v_k|);
3. background b: the mean grey level of the window's outer ring (one pixel wide); peak: its
   maximum; threshold t = b + threshold_fraction (max - b), rounded to a grey level;
4. centroid: grey-level weights w = max(I - t, 0) (background-subtracted; the small
   threshold keeps the background's noise out, so the window's size does not add noise), sub-
   pixel centroid (u, v) = window origin + (m10, m01) / m00 (pixel centres at integers).
   Measured on anti-aliased synthetic dots of radius 6-15 px at random sub-pixel centres
   with Gaussian noise sigma = 2 grey levels: worst error < 0.03 px (tests/test_tracking.py).

A dot is *lost* (:class:`TrackLost`, ``reason`` one of :data:`TRACK_LOSS_REASONS`) when:

- ``"image_border"``: its window leaves the image (full detection applies the border rules);
- ``"lost"``: contrast max - b below ``min_contrast`` (hidden, gone dark), or its area fell
  below 1 / ``area_jump`` of the previous frame's (partly hidden);
- ``"window_edge"``: weight on the window's outer ring over ``edge_fraction`` of the dot's (noise
  alone stays under it): the dot moved faster than predicted,
  or another blob (a neighbouring dot: a merge in the making, clutter) enters the window;
- ``"merged"``: its area grew by more than ``area_jump`` since the previous frame (two dots
  in one window).

The caller (the pipeline) then falls back to full detection.  Areas here are the weights'
sum over the peak weight, m00 / (max - t) [px], an estimate of the dot's area in pixels.
"""

from __future__ import annotations

import functools
import math
from dataclasses import dataclass

import cv2
import numpy as np

from vision.exceptions import VisionError

try:  # the per-window measurement in C (vision/_window_moments.c), built by the install when a compiler is there
    from vision._window_moments import window_moments as _compiled_window_moments
except ImportError:  # no compiler at install time: the same numbers from five OpenCV calls per dot
    _compiled_window_moments = None

#: whether the compiled per-window measurement is available (``vservo bench vision`` reports it)
COMPILED = _compiled_window_moments is not None

#: largest window side [px] the compiled measurement takes (its column sums are uint16)
_COMPILED_MAX_SIDE = 255

#: values of :attr:`TrackLost.reason`
TRACK_LOSS_REASONS = ("image_border", "lost", "window_edge", "merged")


class TrackLost(VisionError):
    """The tracker cannot measure dot ``dot`` (its label) this frame: ``reason`` one of
    :data:`TRACK_LOSS_REASONS`, ``detail`` the numbers behind it."""

    def __init__(self, reason: str, dot: int, detail: str):
        if reason not in TRACK_LOSS_REASONS:
            raise ValueError(f"unknown track loss reason {reason!r}; known: {TRACK_LOSS_REASONS}")
        self.reason = reason
        self.dot = dot
        self.detail = detail
        super().__init__(f"dot {dot} lost by the tracker ({reason}): {detail}")


@dataclass(frozen=True)
class TrackerConfig:
    """Tracker settings.  pad_px [px]: room for the dot's anti-aliased and blurred edge beyond
    its radius; margin_px [px]: room for the prediction's error (plus twice the last
    displacement); threshold_fraction: t = b + fraction (max - b), b the background (above the
    background's noise: 0.05 of a 210 grey-level contrast is 5 sigma of a sigma = 2 noise; small
    enough to keep the edge's linear weights); min_contrast [grey levels]: max - b of a window
    holding a dot; edge_fraction: largest weight on the window's outer ring, as a fraction of
    the dot's total weight; area_jump: a frame-to-frame area ratio above this (or below
    its inverse) loses the dot; max_half_px [px]: largest window half-size (faster dots are
    lost, reason "window_edge"); start_margin_px [px]: extra room on the first frame tracked
    after a start without a velocity."""

    pad_px: float = 3.0
    margin_px: float = 3.0
    threshold_fraction: float = 0.05
    min_contrast: float = 30.0
    edge_fraction: float = 0.003
    area_jump: float = 1.5
    max_half_px: int = 60
    start_margin_px: float = 12.0

    def __post_init__(self) -> None:
        if not (self.pad_px >= 0 and self.margin_px >= 0):
            raise VisionError(f"pad_px and margin_px must be >= 0 [px], got {self.pad_px}, {self.margin_px}")
        if not 0.0 < self.threshold_fraction < 0.5:
            raise VisionError(f"threshold_fraction must be in (0, 0.5), got {self.threshold_fraction}")
        if not self.area_jump > 1.0:
            raise VisionError(f"area_jump must be > 1, got {self.area_jump}")
        if self.max_half_px < 2:
            raise VisionError(f"max_half_px must be >= 2 [px], got {self.max_half_px}")


class DotTracker:
    """Follows labelled dots from frame to frame (see the module docstring).

    :meth:`start` with the dots' centres [px] in label order and their areas [px] (from a
    detection); then :meth:`track` on each new grey uint8 image returns the centres (n, 2)
    [px] in the same order, or raises :class:`TrackLost` (the tracker then stops: start it
    again from a detection).  ``active`` says whether it holds a track."""

    def __init__(self, config: TrackerConfig | None = None, *, compiled: bool | None = None):
        """``compiled``: measure the windows with the compiled :mod:`vision._window_moments`
        (True: required, VisionError if it was not built or the windows may pass its 255 px),
        with OpenCV calls (False), or the compiled one when it can (None, the default).  Both
        give the same numbers (tests/test_tracking.py).  The compiled one is the fast path of
        the figure it moves, the tracked frame (``vservo bench vision`` ``tracked_frame``,
        target 50 µs, and through it image -> command); ``tracked_frame_portable`` times the
        OpenCV calls with the other portable paths."""
        self.config = config or TrackerConfig()
        if compiled and not COMPILED:
            raise VisionError("the compiled window measurement (vision._window_moments) was not built at install time")
        too_large = 2 * self.config.max_half_px + 1 > _COMPILED_MAX_SIDE
        if compiled and too_large:
            raise VisionError(f"the compiled window measurement takes windows up to {_COMPILED_MAX_SIDE} px, "
                              f"max_half_px {self.config.max_half_px} allows {2 * self.config.max_half_px + 1}")
        self._compiled = None if compiled is False or too_large else _compiled_window_moments
        self._centres: list[tuple[float, float]] | None = None
        self._velocity: list[tuple[float, float]] = []
        self._areas: list[float] = []
        self._extra = 0.0  # extra window margin [px] for the next frame
        #: (u0, v0, side) [px] of each dot's window in the last measurement (tests, debugging)
        self.last_windows: list[tuple[int, int, int]] = []
        #: (centres (n, 2) [px], areas (n,) [px]) held when the last track was lost, or None
        self.lost_at: tuple[np.ndarray, np.ndarray] | None = None
        self._windows: dict[int, _Window] = {}  # window side [px] -> its weights (views of _weights_memory) and moment rows
        #: the memory every window's weights are written to (each window is done with it before the next)
        self._weights_memory = np.empty((2 * self.config.max_half_px + 1) ** 2, np.float32)

    @property
    def active(self) -> bool:
        return self._centres is not None

    @property
    def centres(self) -> np.ndarray | None:
        """(n, 2) last measured centres [px] in label order, or None."""
        return None if self._centres is None else np.array(self._centres)

    @property
    def areas(self) -> np.ndarray | None:
        """(n,) last area estimates [px], or None."""
        return None if self._centres is None else np.array(self._areas)

    def reset(self) -> None:
        self._centres = None
        self._velocity = []
        self._areas = []

    def start(self, grey: np.ndarray, uv, areas, velocity=None) -> np.ndarray:
        """Start tracking the dots at ``uv`` (n, 2) [px] (label order) of area ``areas`` (n,)
        [px] in ``grey`` (the image they were detected in): each is measured once here.
        ``velocity`` (n, 2) [px/frame]: their last displacement if known (the caller saw the
        previous frame), else the next frame gets ``start_margin_px``.  Returns the measured centres (n, 2) [px]; raises :class:`TrackLost`
        if a dot cannot be tracked (e.g. a neighbour inside its window), leaving the tracker
        inactive."""
        self.reset()
        uv = np.asarray(uv, dtype=float)
        areas = np.asarray(areas, dtype=float).reshape(-1)
        if uv.ndim != 2 or uv.shape[1] != 2 or areas.shape != (len(uv),):
            raise VisionError(f"start needs (n, 2) centres and (n,) areas, got {uv.shape} and {areas.shape}")
        still = [(0.0, 0.0)] * len(uv)
        centres, measured, _ = self._measure(grey, uv.tolist(), still, areas.tolist(), check_area=False, extra=0.0)
        self._centres = centres
        if velocity is None:
            self._velocity, self._extra = still, self.config.start_margin_px
        else:
            v = np.asarray(velocity, dtype=float)
            if v.shape != uv.shape or not np.all(np.isfinite(v)):
                raise VisionError(f"start needs a finite {uv.shape} velocity, got {v.shape}")
            self._velocity, self._extra = [tuple(row) for row in v.tolist()], 0.0
        self._areas = measured
        return np.array(centres)

    def track(self, grey: np.ndarray) -> np.ndarray:
        """Centres (n, 2) [px] of the tracked dots in ``grey`` (uint8, the image's size), in
        label order.  Raises :class:`TrackLost` (and stops tracking) when a dot is lost."""
        if self._centres is None:
            raise VisionError("DotTracker.track before start (no dots to track)")
        try:
            centres, areas, self._velocity = self._measure(grey, self._centres, self._velocity, self._areas,
                                                           check_area=True, extra=self._extra)
        except TrackLost:
            self.lost_at = (np.array(self._centres), np.array(self._areas))
            self.reset()
            raise
        self._centres = centres
        self._areas = areas
        self._extra = 0.0
        return np.array(centres)

    # ------------------------------------------------------------------ internals
    def _measure(self, grey, previous, velocity, ref_areas, *, check_area: bool, extra: float):
        """Measure each dot in its window around its prediction previous + velocity [px]; (centres,
        areas, displacements since ``previous``) as lists, or raise TrackLost.

        One call per dot to the compiled :mod:`vision._window_moments` when it was built (two
        passes over the window's pixels, integer sums: exact), else five library calls per dot
        on its (2h + 1)^2 window, no array allocated: the peak
        (cv2.norm, NORM_INF), the ring's sum (cv2.norm, NORM_L1, of the window minus that of its
        interior: integer sums, exact), the weights into float32 memory shared by the windows
        (cv2.LUT, row t of :data:`_WEIGHT_TABLES`), and (m00, m10, m01, ring weight) in one
        matrix-vector product with the window's moment rows (:class:`_Window`).  (cv2.norm
        returns one float where cv2.minMaxLoc and cv2.sumElems build tuples: 0.6-0.7 us a call
        against 0.9-1.1 us on a 47 px window.)  Exact: the weights are integers under
        256 and the coordinates integers under 2 max_half_px + 1, so each product is an integer
        under 2^24 (exact in float32), and so is every partial sum while the sums stay under
        2^24 (the terms are >= 0): the same numbers as cv2.moments on the weights, which costs
        more than the four other calls.  A sum at or over 2^24 (a large bright dot) is computed
        again in float64, exact up to 2^53."""
        cfg = self.config
        if grey.dtype != np.uint8 or grey.ndim != 2:
            raise VisionError(f"the tracker needs a grey uint8 image, got {grey.dtype} {grey.shape}")
        height, width = grey.shape
        compiled = self._compiled if grey.strides[1] == 1 else None
        base = cfg.pad_px + cfg.margin_px + extra
        frac, min_contrast, jump, edge = cfg.threshold_fraction, cfg.min_contrast, cfg.area_jump, cfg.edge_fraction
        max_half = cfg.max_half_px
        lut, norm, peak, grey_sum = cv2.LUT, cv2.norm, cv2.NORM_INF, cv2.NORM_L1
        tables, exact_below = _WEIGHT_ROWS, _FLOAT32_EXACT
        windows_of = self._windows
        sqrt, hypot, ceil, floor, inv_pi = math.sqrt, math.hypot, math.ceil, math.floor, 1.0 / math.pi
        centres, areas, displacements, windows = [], [], [], []
        for k, ((cu, cv), (du, dv), area) in enumerate(zip(previous, velocity, ref_areas)):
            h = ceil(sqrt(max(area, 1.0) * inv_pi) + base + 2.0 * hypot(du, dv))
            if h > max_half:
                raise TrackLost("window_edge", k, f"window half-size {h} px over max_half_px {max_half} (too fast)")
            x0, y0 = floor(cu + du + 0.5) - h, floor(cv + dv + 0.5) - h
            side = 2 * h + 1
            if x0 < 0 or y0 < 0 or x0 + side > width or y0 + side > height:
                raise TrackLost("image_border", k, f"window [{x0}, {x0 + side}) x [{y0}, {y0 + side}) leaves the "
                                                   f"{width}x{height} image")
            if compiled is not None:  # the same numbers in one call (vision/_window_moments.c)
                hi, bg, t, m00, m10, m01, ring_weight = compiled(grey, x0, y0, side, frac)
                if hi - bg < min_contrast:
                    raise TrackLost("lost", k, f"contrast {hi - bg:.0f} grey levels under {min_contrast:.0f}")
            else:
                patch = grey[y0:y0 + side, x0:x0 + side]
                hi = norm(patch, peak)  # the largest grey level (|I| = I)
                bg = (norm(patch, grey_sum) - norm(patch[1:-1, 1:-1], grey_sum)) / (8 * h)  # ring of 8h pixels
                if hi - bg < min_contrast:
                    raise TrackLost("lost", k, f"contrast {hi - bg:.0f} grey levels under {min_contrast:.0f}")
                t = floor(bg + frac * (hi - bg) + 0.5)
                window = windows_of.get(side)
                if window is None:
                    if side * side > len(self._weights_memory):  # a config swapped for one with larger windows
                        self._weights_memory = np.empty(side * side, np.float32)
                    window = windows_of[side] = _Window.of(side, self._weights_memory)
                lut(patch, tables[t], window.weights)  # max(I - t, 0), written to window.weights (dst)
                m00, m10, m01, ring_weight = window.moment_rows.dot(window.flat).tolist()
                if m10 >= exact_below or m01 >= exact_below or m00 >= exact_below:  # float32 may have rounded: float64
                    m00, m10, m01, ring_weight = window.moments_float64(patch, t)
            if not m00 > 0:
                raise TrackLost("lost", k, "no pixel above the threshold")
            if ring_weight > edge * m00:
                raise TrackLost("window_edge", k, f"weight {ring_weight:.0f} on the edge of the {side} px window "
                                                  f"(dot moved faster than predicted, or a neighbour is entering)")
            a = m00 / (hi - t)
            if check_area:
                if a > jump * area:
                    raise TrackLost("merged", k, f"area {a:.1f} px up from {area:.1f} px (two dots in one window?)")
                if a * jump < area:
                    raise TrackLost("lost", k, f"area {a:.1f} px down from {area:.1f} px (partly hidden?)")
            u, v = x0 + m10 / m00, y0 + m01 / m00
            centres.append((u, v))
            displacements.append((u - cu, v - cv))
            areas.append(a)
            windows.append((x0, y0, side))
        self.last_windows = windows
        return centres, areas, displacements


#: row t: the lookup table i -> max(i - t, 0) of grey levels i (float32: the weights of threshold t)
_WEIGHT_TABLES = np.maximum(np.arange(256)[None, :] - np.arange(256)[:, None], 0).astype(np.float32)
_WEIGHT_TABLES.setflags(write=False)

#: the rows of _WEIGHT_TABLES as a list (indexing a list costs less than making a row view)
_WEIGHT_ROWS = list(_WEIGHT_TABLES)

#: 2^24: float32 holds every integer up to it, so integer sums under it are exact
_FLOAT32_EXACT = float(2**24)


@dataclass(frozen=True, eq=False)
class _Window:
    """What measuring a (side, side) window needs besides its pixels: ``weights``, where the
    weights are written (float32, the start of the tracker's memory shared by all its window
    sizes: one buffer stays in cache), ``flat`` the same memory as a vector, ``moment_rows``
    (4, side^2) float32 with moment_rows @ flat = (m00, m10, m01, ring weight), the sums of the
    weights times (1, column, row, on the outer ring) [px]."""

    weights: np.ndarray
    flat: np.ndarray
    moment_rows: np.ndarray

    @classmethod
    def of(cls, side: int, memory: np.ndarray) -> _Window:
        """The window of ``side`` [px], its weights in the first side^2 floats of ``memory``
        (float32, at least side^2 long)."""
        flat = memory[:side * side]
        return cls(flat.reshape(side, side), flat, _moment_rows(side).astype(np.float32))

    def moments_float64(self, patch: np.ndarray, t: int) -> list[float]:
        """(m00, m10, m01, ring weight) of the weights max(I - t, 0) of ``patch`` in float64."""
        weights = cv2.LUT(patch, _WEIGHT_TABLES[t].astype(np.float64))
        return _moment_rows(len(patch)).dot(weights.reshape(-1)).tolist()


@functools.lru_cache(maxsize=16)
def _moment_rows(side: int) -> np.ndarray:
    """(4, side^2) rows (1, column, row, on the outer ring) of the pixels of a (side, side)
    window, flattened row by row, float64 (read-only, shared by the trackers)."""
    rows, cols = np.divmod(np.arange(side * side, dtype=float), side)
    on_ring = (rows == 0) | (rows == side - 1) | (cols == 0) | (cols == side - 1)
    matrix = np.stack([np.ones(side * side), cols, rows, on_ring.astype(float)])
    matrix.setflags(write=False)
    return matrix
