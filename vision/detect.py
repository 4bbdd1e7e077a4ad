"""Detection of the target's four white dots on a dark background.

Steps (:meth:`DotDetector.detect`):

1. grey image (BGR/RGB/BGRA colour is converted; float images are taken in [0, 1]);
2. threshold: Otsu's global threshold (default), a fixed level, or adaptive (local mean over a
   ``adaptive_block`` square plus ``adaptive_offset``) for uneven lighting;
3. blobs: outer contours of the thresholded image (cv2.findContours, RETR_CCOMP), each filled
   into a mask over its bounding box;
4. rejection by area ([min_area, max_area_fraction * image area] px) and by shape: the fill
   ratio area / (area of the ellipse with the blob's second moments) is ~1 for a disc seen in
   perspective (an ellipse) and lower for merged or ragged blobs; aspect ratio <= max_aspect;
5. sub-pixel centroids: intensity-weighted moments over each blob of (grey - threshold level),
   capped at ``weight_cap`` (0.85) of the blob's peak: the weights vanish at the edge (a
   blurred symmetric blob has an unbiased centroid) and are flat on the plateau (uneven lighting
   does not pull it).  Measured on drawn discs: < 0.06 px without noise, sharp or blurred,
   evenly or unevenly lit.

Failures are specific exceptions (vision.exceptions), never a silently wrong answer:
:class:`TooFewDots`, :class:`TooManyDots`, :class:`AmbiguousDots` (too few, and a blob looks
like merged dots: much larger than the median of the others or not elliptic),
:class:`DotsOutOfImage` (too few inside, and a blob touches the image border).

``roi=(x0, y0, x1, y1)`` restricts the search to a window (the pipeline passes one around the
previous dots): the window's edge then counts as the image border, so a dot cut by the window
fails and the caller retries on the full image.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import cv2
import numpy as np

from vision.exceptions import (
    AmbiguousDots,
    DotsOutOfImage,
    TooFewDots,
    TooManyDots,
    VisionError,
)

THRESHOLD_MODES = ("otsu", "adaptive")


@dataclass(frozen=True)
class DetectorConfig:
    """Detection settings.  threshold: "otsu", "adaptive" or a fixed grey level 0-255;
    adaptive_block [px] (odd) and adaptive_offset [grey levels] for "adaptive"; min_area [px];
    max_area_fraction of the image (or ROI) area; min_fill and max_aspect: shape tests;
    merge_ratio: a blob this many times larger than the median is a merge suspect;
    min_contrast [grey levels]: the image's maximum must exceed its median by this much;
    border_margin [px]: a blob within this distance of the border touches it;
    shape_test_min_area [px]: smaller blobs skip the shape tests (too few pixels to judge);
    weight_cap: centroid weights are capped at this fraction of the blob's peak (see step 5)."""

    threshold: str | int = "otsu"
    adaptive_block: int = 51
    adaptive_offset: int = 25
    min_area: float = 6.0
    max_area_fraction: float = 0.05
    min_fill: float = 0.8
    max_aspect: float = 4.0
    merge_ratio: float = 1.7
    min_contrast: int = 30
    border_margin: int = 1
    shape_test_min_area: float = 30.0
    weight_cap: float = 0.85

    def __post_init__(self) -> None:
        if isinstance(self.threshold, str):
            if self.threshold not in THRESHOLD_MODES:
                raise VisionError(f"threshold must be one of {THRESHOLD_MODES} or a grey level, got {self.threshold!r}")
        elif not 0 <= int(self.threshold) <= 255:
            raise VisionError(f"fixed threshold must be in [0, 255], got {self.threshold}")
        if self.adaptive_block < 3 or self.adaptive_block % 2 == 0:
            raise VisionError(f"adaptive_block must be odd and >= 3, got {self.adaptive_block}")


@dataclass(frozen=True, eq=False)
class Detection:
    """Detected dots: uv (n, 2) sub-pixel centroids [px] (detector order, not labelled);
    areas (n,) [px]; threshold: the global level used (None when adaptive)."""

    uv: np.ndarray
    areas: np.ndarray
    threshold: float | None
    rejected: int = 0
    extra: dict = field(default_factory=dict)


def to_grey(image) -> np.ndarray:
    """uint8 single-channel view/copy of an image (grey, BGR, RGB or BGRA; uint8, uint16 or float)."""
    img = np.asarray(image)
    if img.ndim == 3 and img.shape[2] == 1:
        img = img[:, :, 0]
    if img.dtype != np.uint8:
        if img.dtype == np.uint16:
            img = (img >> 8).astype(np.uint8)
        elif np.issubdtype(img.dtype, np.floating):
            scale = 255.0 if float(np.nanmax(img)) <= 1.0 else 1.0
            img = np.clip(np.nan_to_num(img) * scale, 0, 255).astype(np.uint8)
        else:
            img = np.clip(img, 0, 255).astype(np.uint8)
    if img.ndim == 2:
        return img
    if img.ndim == 3 and img.shape[2] == 3:
        return cv2.cvtColor(img, cv2.COLOR_BGR2GRAY)
    if img.ndim == 3 and img.shape[2] == 4:
        return cv2.cvtColor(img, cv2.COLOR_BGRA2GRAY)
    raise VisionError(f"unsupported image shape {img.shape}: need (H, W), (H, W, 3) or (H, W, 4)")


class DotDetector:
    """Finds ``expected`` bright dots in an image (see the module docstring)."""

    def __init__(self, config: DetectorConfig | None = None, expected: int = 4):
        self.config = config or DetectorConfig()
        self.expected = int(expected)

    def detect(self, image, roi: tuple[int, int, int, int] | None = None) -> Detection:
        cfg = self.config
        grey = to_grey(image)
        x_off = y_off = 0
        if roi is not None:
            x0, y0, x1, y1 = (int(v) for v in roi)
            x0, y0 = max(x0, 0), max(y0, 0)
            x1, y1 = min(x1, grey.shape[1]), min(y1, grey.shape[0])
            if x1 - x0 < 3 or y1 - y0 < 3:
                raise TooFewDots(expected=self.expected, found=0)
            grey = grey[y0:y1, x0:x1]
            x_off, y_off = x0, y0
        height, width = grey.shape

        level_image = None
        if cfg.threshold == "otsu":
            level, binary = cv2.threshold(grey, 0, 255, cv2.THRESH_BINARY | cv2.THRESH_OTSU)
            if float(grey.max()) - level < cfg.min_contrast / 2 or float(grey.max()) - float(np.median(grey[::8, ::8])) < cfg.min_contrast:
                raise TooFewDots(expected=self.expected, found=0)
        elif cfg.threshold == "adaptive":
            mean = cv2.blur(grey, (cfg.adaptive_block, cfg.adaptive_block))
            level_image = cv2.add(mean, np.full_like(mean, cfg.adaptive_offset))
            binary = cv2.compare(grey, level_image, cv2.CMP_GT)
            level = None
        else:
            level = float(cfg.threshold)
            _, binary = cv2.threshold(grey, level, 255, cv2.THRESH_BINARY)

        # Outer boundaries of the bright blobs (RETR_CCOMP: a blob inside a hole of a larger
        # bright region is still top level).  Much cheaper here than connectedComponentsWithStats.
        contours, hierarchy = cv2.findContours(binary, cv2.RETR_CCOMP, cv2.CHAIN_APPROX_SIMPLE)
        max_area = cfg.max_area_fraction * width * height
        rejected = 0
        round_uv, round_areas, border_areas, odd_areas = [], [], [], []
        margin = cfg.border_margin
        parents = hierarchy[0, :, 3] if hierarchy is not None else ()
        for contour, parent in zip(contours, parents):
            if parent != -1:
                continue
            bx, by, bw, bh = cv2.boundingRect(contour)
            if bw * bh < cfg.min_area or bw * bh > 4.0 * max_area:
                rejected += 1
                continue
            ys, ye = max(by - 1, 0), min(by + bh + 1, height)
            xs, xe = max(bx - 1, 0), min(bx + bw + 1, width)
            mask = np.zeros((ye - ys, xe - xs), np.uint8)
            cv2.drawContours(mask, [contour], -1, 1, thickness=-1, offset=(-xs, -ys))
            area = float(cv2.countNonZero(mask))
            if area < cfg.min_area or area > max_area:
                rejected += 1
                continue
            if bx < margin or by < margin or bx + bw > width - margin or by + bh > height - margin:
                border_areas.append(area)
                continue
            sub = grey[ys:ye, xs:xe].astype(np.float32)
            if level_image is None:
                weights = sub - np.float32(level)
            else:
                weights = sub - level_image[ys:ye, xs:xe].astype(np.float32)
            weights *= mask
            # cap near the blob's peak: the plateau weighs uniformly, so a lighting gradient across
            # the dot does not pull the centroid, while the edge ramp keeps linear weights
            peak = float(weights.max())
            if peak <= 0:
                rejected += 1
                continue
            np.clip(weights, 0.0, cfg.weight_cap * peak, out=weights)
            m = cv2.moments(weights)
            u = xs + m["m10"] / m["m00"]
            v = ys + m["m01"] / m["m00"]
            fill, aspect = 1.0, 1.0
            if area >= cfg.shape_test_min_area:
                mb = cv2.moments(mask, binaryImage=True)
                c20, c02, c11 = mb["mu20"] / mb["m00"], mb["mu02"] / mb["m00"], mb["mu11"] / mb["m00"]
                half_tr, det = 0.5 * (c20 + c02), c20 * c02 - c11 * c11
                disc = np.sqrt(max(half_tr * half_tr - det, 0.0))
                lam1, lam2 = half_tr + disc, max(half_tr - disc, 1e-12)
                fill = area / (4.0 * np.pi * np.sqrt(lam1 * lam2))
                aspect = float(np.sqrt(lam1 / lam2))
            if fill < cfg.min_fill or aspect > cfg.max_aspect:
                odd_areas.append(area)
                continue
            round_uv.append((u + x_off, v + y_off))
            round_areas.append(area)

        found = len(round_uv)
        all_areas = round_areas + border_areas + odd_areas
        if found == self.expected:
            return Detection(uv=np.array(round_uv, dtype=float), areas=np.array(round_areas), threshold=level,
                             rejected=rejected + len(border_areas) + len(odd_areas))
        if found > self.expected:
            raise TooManyDots(expected=self.expected, found=found, areas=round_areas)
        if border_areas:
            raise DotsOutOfImage(expected=self.expected, found=found, on_border=len(border_areas), areas=all_areas)
        suspects = list(odd_areas)
        if found >= 2:
            median = float(np.median(round_areas))
            suspects += [a for a in round_areas if a > cfg.merge_ratio * median]
        if suspects:
            raise AmbiguousDots(expected=self.expected, found=found, areas=all_areas, suspects=suspects)
        raise TooFewDots(expected=self.expected, found=found, areas=all_areas, rejected=rejected)


def detect_dots(image, expected: int = 4, config: DetectorConfig | None = None, roi=None) -> np.ndarray:
    """(expected, 2) sub-pixel dot centres (u, v) [px], in detector order (not labelled).

    Raises TooFewDots, TooManyDots, AmbiguousDots or DotsOutOfImage (all DetectionError)."""
    return DotDetector(config, expected).detect(image, roi=roi).uv
