"""Synthetic images of dot targets drawn with OpenCV, for tests, benchmarks and demos.

Dots are drawn on a supersampled canvas (anti-aliased, sub-pixel positions) and averaged down
with INTER_AREA, so each pixel holds the area fraction it sees: the centroid of a drawn disc is
its true centre to a few thousandths of a pixel.  Pixel centres are at integers: low-resolution
coordinate c is S (c + 0.5) - 0.5 on a canvas S times larger.
"""

from __future__ import annotations

import cv2
import numpy as np

from vision.camera import CameraIntrinsics
from vision.geometry import transform
from vision.target import TargetModel

_SHIFT = 8  # fixed-point bits for cv2 drawing


def _finish(canvas: np.ndarray, size: tuple[int, int], supersample: int, *, background: float, foreground: float,
            blur_sigma: float, noise_sigma: float, lighting: tuple[float, float], rng) -> np.ndarray:
    width, height = size
    cover = cv2.resize(canvas, (width, height), interpolation=cv2.INTER_AREA).astype(np.float32) / 255.0
    img = background + (foreground - background) * cover
    if lighting != (1.0, 1.0):
        gain = np.linspace(lighting[0], lighting[1], width, dtype=np.float32)[None, :]
        img = img * gain
    if blur_sigma > 0:
        img = cv2.GaussianBlur(img, (0, 0), blur_sigma)
    if noise_sigma > 0:
        rng = np.random.default_rng(rng)
        img = img + rng.normal(0.0, noise_sigma, img.shape).astype(np.float32)
    return np.clip(np.rint(img), 0, 255).astype(np.uint8)


def render_discs(centres, radii, size=(640, 480), *, supersample: int = 8, background: float = 20.0,
                 foreground: float = 230.0, blur_sigma: float = 0.0, noise_sigma: float = 0.0,
                 lighting: tuple[float, float] = (1.0, 1.0), rng=None) -> np.ndarray:
    """Grey uint8 image (height, width) of bright discs centred at ``centres`` (N, 2) [px] with
    ``radii`` [px] (scalar or (N,)); lighting: gain at the left and right edges (uneven light)."""
    width, height = size
    S = supersample
    canvas = np.zeros((height * S, width * S), np.uint8)
    c = np.asarray(centres, dtype=float).reshape(-1, 2)
    r = np.broadcast_to(np.asarray(radii, dtype=float), (len(c),))
    for (u, v), rad in zip(c, r):
        cu, cv_ = S * (u + 0.5) - 0.5, S * (v + 0.5) - 0.5
        cv2.circle(canvas, (int(round(cu * 2**_SHIFT)), int(round(cv_ * 2**_SHIFT))), int(round(rad * S * 2**_SHIFT)),
                   255, -1, cv2.LINE_AA, _SHIFT)
    return _finish(canvas, size, S, background=background, foreground=foreground, blur_sigma=blur_sigma,
                   noise_sigma=noise_sigma, lighting=lighting, rng=rng)


def render_target(intrinsics: CameraIntrinsics, target: TargetModel, R, t, *, supersample: int = 4,
                  background: float = 20.0, foreground: float = 230.0, blur_sigma: float = 0.0,
                  noise_sigma: float = 0.0, lighting: tuple[float, float] = (1.0, 1.0), rng=None,
                  edge_points: int = 48) -> np.ndarray:
    """Grey image of the target's dots seen from the camera-from-target pose (R, t): each dot's
    circular outline is projected (perspective ellipse) and filled."""
    S = supersample
    width, height = intrinsics.width, intrinsics.height
    canvas = np.zeros((height * S, width * S), np.uint8)
    angles = np.linspace(0.0, 2 * np.pi, edge_points, endpoint=False)
    ring = np.column_stack((np.cos(angles), np.sin(angles), np.zeros_like(angles))) * target.dot_radius
    for centre in target.points:
        uv = intrinsics.project(transform(R, t, centre + ring))
        hi = S * (uv + 0.5) - 0.5
        cv2.fillPoly(canvas, [np.rint(hi * 2**_SHIFT).astype(np.int32)], 255, cv2.LINE_AA, _SHIFT)
    return _finish(canvas, (width, height), S, background=background, foreground=foreground,
                   blur_sigma=blur_sigma, noise_sigma=noise_sigma, lighting=lighting, rng=rng)


def random_dot_sequence(seed: int, *, frames: int = 4, count: int = 4, radius_px=(6.0, 15.0), max_step_px: float = 3.0,
                        noise_sigma: float = 2.0, size=(640, 480)):
    """A seeded sequence of ``frames`` images of ``count`` anti-aliased discs (radii uniform in
    ``radius_px`` [px], fixed over the sequence) at random sub-pixel centres, moved by up to
    ``max_step_px`` [px] along each axis from one frame to the next, with Gaussian noise of
    ``noise_sigma`` grey levels: the tracker's accuracy case (tests, ``vservo bench vision``).

    Returns (images, centres (frames, count, 2) [px], radii (count,) [px]); the dots sit near
    the corners of a rectangle, well apart and inside the image."""
    rng = np.random.default_rng(seed)
    width, height = size
    radii = rng.uniform(*radius_px, size=count)
    angles = 2 * np.pi * (np.arange(count) + 0.5) / count
    base = np.column_stack((width / 2 + 0.3 * width * np.cos(angles), height / 2 + 0.3 * height * np.sin(angles)))
    centres = [base + rng.uniform(-20.0, 20.0, size=(count, 2))]
    for _ in range(frames - 1):
        centres.append(centres[-1] + rng.uniform(-max_step_px, max_step_px, size=(count, 2)))
    images = [render_discs(c, radii, size, noise_sigma=noise_sigma, rng=rng) for c in centres]
    return images, np.array(centres), radii
