"""SimCamera: the eye-in-hand camera of a SimWorld, rendered or analytic.

- ``mode="analytic"``: no image; the four target dots (sites ``target_dot0..3``) are
  projected through the optical frame (site ``camera_optical``) with the pinhole model
  ``u = fx X/Z + cx, v = fy Y/Z + cy``. No GL needed, microseconds per frame. The dots are
  printed on the plate's face: a camera behind the plate's plane sees none of them (as the
  rendered camera would not); other occlusions are ignored (nothing in the scenes occludes
  the target from the camera in practice).
- ``mode="rendered"``: MuJoCo's offscreen ``Renderer`` draws the ``eye_in_hand`` camera
  (``height x width x 3`` uint8 in OpenCV's BGR order, row 0 at the top, like every
  vision.sources image source); software Mesa takes ~10-30 ms a
  frame, so ``width``, ``height`` and ``rate`` are settings. When offscreen GL is not
  available the camera falls back to analytic (``fallback_reason`` says why) unless
  ``fallback=False``, which raises :class:`hal.exceptions.RenderingUnavailable`.

Both modes give the analytic projection of every frame (ground truth for tests).
SimCamera follows vision.sources' ImageSource protocol (``read() -> (stamp, image)``,
iteration, ``close()``, context manager); in analytic mode ``read()`` raises
``vision.exceptions.SourceError`` (there is no image: use :meth:`SimCamera.project`). The
intrinsics are ``vision.camera.CameraIntrinsics.from_fovy(width, height, fovy)`` with the
model camera's ``fovy``: MuJoCo renders a centred, square-pixel pinhole, consistent with it.
"""

from __future__ import annotations

import logging
import math
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np

from sim.gl import RenderingUnavailable, rendering_available
from sim.world import SimWorld
from vision.camera import CameraIntrinsics
from vision.exceptions import SourceError
from vision.sources import ImageSource

log = logging.getLogger(__name__)

MODES = ("analytic", "rendered")
#: points closer than this along the optical axis [m] count as not in front of the camera
MIN_DEPTH = 1e-3
#: multisamples of the offscreen buffer (MuJoCo's default is 4): with software Mesa a frame
#: of 640x480 takes 1.6-2.8x less time without them (16-28 ms against 37-45 ms measured
#: side by side on a loaded 2-core machine), and the detected dot centres stay within 0.09 px
#: of the projection (0.07 px with 4)
RENDER_SAMPLES = 0


@dataclass(frozen=True)
class DotProjection:
    """The four target dots seen from the camera at time ``stamp`` [s].

    uv (4, 2) [px] (NaN where not in front), depths (4,) = Z in the optical frame [m],
    points_camera (4, 3) [m], in_front (4,) Z > MIN_DEPTH and the camera on the printed side
    of the plate, in_image (4,) inside the image."""

    stamp: float
    uv: np.ndarray
    depths: np.ndarray
    points_camera: np.ndarray
    in_front: np.ndarray
    in_image: np.ndarray

    @property
    def visible(self) -> np.ndarray:
        return self.in_front & self.in_image

    @property
    def all_visible(self) -> bool:
        return bool(np.all(self.visible))


@dataclass(frozen=True)
class CameraFrame:
    """One camera frame: ``stamp`` [s], the analytic ``dots``, and ``image`` (BGR uint8,
    height x width x 3) in rendered mode or None in analytic mode."""

    stamp: float
    dots: DotProjection
    image: np.ndarray | None


def camera_mode_report(requested: str = "rendered") -> tuple[str, str]:
    """(mode the sim camera will use, reason) for a ``requested`` mode: ``rendered`` or
    ``auto`` give ``rendered`` when offscreen GL works in this process, else ``analytic``
    (reason ``fallback: <why>``). The one answer of ``vservo doctor``, of ``auto`` in the
    programs (:func:`sim.camera_publisher.choose_camera_mode`) and of the demo."""
    if requested == "analytic":
        return "analytic", "requested"
    ok, reason = rendering_available()
    return ("rendered", reason) if ok else ("analytic", f"fallback: {reason}")


class SimCamera(ImageSource):
    """Eye-in-hand camera of ``world`` (see the module docstring).

    ``rate`` [Hz]: frame rate used by :meth:`poll`; ``clock``: returns the stamp of a
    frame (default the simulated time; pass ``arm.now`` to stamp like a real-time arm)."""

    def __init__(
        self,
        world: SimWorld,
        mode: str = "analytic",
        width: int = 640,
        height: int = 480,
        rate: float = 30.0,
        *,
        fallback: bool = True,
        clock: Callable[[], float] | None = None,
    ) -> None:
        if mode not in MODES:
            raise ValueError(f"camera mode must be one of {MODES}, got {mode!r}")
        if rate <= 0:
            raise ValueError(f"rate must be > 0 Hz, got {rate}")
        self.world = world
        self.requested_mode = mode
        self.rate = float(rate)
        self.intrinsics = CameraIntrinsics.from_fovy(width, height, world.camera_fovy())
        self._clock = clock if clock is not None else (lambda: world.time)
        self._next_frame_time = -math.inf
        self.fallback_reason = ""
        self._renderer = None
        self._scene_option = None
        if mode == "rendered":
            ok, reason = rendering_available()
            if not ok:
                if not fallback:
                    raise RenderingUnavailable(reason)
                self.fallback_reason = reason
                log.warning("sim camera: rendering unavailable (%s), using the analytic camera", reason)
            else:
                self._make_renderer(width, height)
        self.mode = "rendered" if self._renderer is not None else "analytic"
        self.name = f"sim:{world.robot_name}:{self.mode}:{width}x{height}"

    def _make_renderer(self, width: int, height: int) -> None:
        mujoco = self.world.mujoco
        vis = self.world.model.vis.global_
        vis.offwidth = max(int(vis.offwidth), width)
        vis.offheight = max(int(vis.offheight), height)
        quality = self.world.model.vis.quality
        model_samples = int(quality.offsamples)
        quality.offsamples = RENDER_SAMPLES  # read when the GL context is made, then given back
        try:
            self._renderer = mujoco.Renderer(self.world.model, height, width)
        finally:
            quality.offsamples = model_samples
        option = mujoco.MjvOption()
        option.sitegroup[:] = 0  # sites are markers for code, not things a camera sees
        self._scene_option = option

    @property
    def width(self) -> int:
        return self.intrinsics.width

    @property
    def height(self) -> int:
        return self.intrinsics.height

    @property
    def period(self) -> float:
        """Frame period [s]."""
        return 1.0 / self.rate

    # ------------------------------------------------------------------ frames
    def _project_locked(self) -> DotProjection:
        self.world.sync_kinematics()
        R, p = self.world.camera_pose()
        points = (self.world.dot_positions() - p) @ R  # rows: R^T (x - p)
        depths = points[:, 2].copy()
        R_t, p_t = self.world.target_pose()
        faces_camera = float((p - p_t).dot(R_t[:, 2])) < 0.0  # the camera on the printed side
        in_front = (depths > MIN_DEPTH) & faces_camera
        uv = np.full((len(points), 2), np.nan)
        if np.any(in_front):
            uv[in_front] = self.intrinsics.project(points[in_front])
        in_image = in_front & self.intrinsics.contains(np.nan_to_num(uv, nan=-1e9))
        return DotProjection(self._clock(), uv, depths, points, in_front, in_image)

    def project(self) -> DotProjection:
        """Analytic projection of the four dots at the current simulated state."""
        with self.world.lock:
            return self._project_locked()

    def capture(self) -> CameraFrame:
        """A frame now: analytic dots, plus the rendered image in rendered mode."""
        with self.world.lock:
            dots = self._project_locked()
            if self._renderer is not None:
                self._renderer.update_scene(
                    self.world.data, camera=self.world.camera_id, scene_option=self._scene_option
                )
        image = None
        if self._renderer is not None:
            image = np.ascontiguousarray(self._renderer.render()[:, :, ::-1])  # RGB -> BGR
        return CameraFrame(dots.stamp, dots, image)

    def poll(self, t: float | None = None) -> CameraFrame | None:
        """A frame if one is due at time ``t`` (default the clock) at ``rate``, else None."""
        t = self._clock() if t is None else t
        if t + 1e-9 < self._next_frame_time:
            return None
        self._next_frame_time = max(self._next_frame_time + self.period, t) if math.isfinite(
            self._next_frame_time
        ) else t + self.period
        return self.capture()

    def read(self) -> tuple[float, np.ndarray]:
        """Image source protocol: (stamp [s], BGR image). Rendered mode only."""
        if self._renderer is None:
            reason = "analytic camera: no image (use project())"
            raise SourceError(self.name, f"{reason}; {self.fallback_reason}" if self.fallback_reason else reason)
        frame = self.capture()
        return frame.stamp, frame.image

    def close(self) -> None:
        """Release the renderer (idempotent)."""
        if self._renderer is not None:
            self._renderer.close()
            self._renderer = None

    def __enter__(self) -> SimCamera:
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    def __repr__(self) -> str:
        return f"SimCamera({self.mode}, {self.width}x{self.height} @ {self.rate:g} Hz)"
