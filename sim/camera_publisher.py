"""The simulated eye-in-hand camera over Zenoh (:class:`SimCameraPublisher`), published by the
programs that own a MuJoCo world: ``vservo hal --backend sim`` and ``vservo emulate-arm``
(:mod:`sim.can_emulator.camera`); and the camera mode ``auto`` resolved
(:func:`choose_camera_mode`).
"""

from __future__ import annotations

import threading
import time

import numpy as np

from hal.messages import DotPixelsMsg, ImageMsg
from hal.runtime.health import now_stamp
from hal.runtime.node import NodeRuntime


def choose_camera_mode(requested: str) -> str:
    """``auto`` -> ``rendered`` when offscreen GL works in this process, else ``analytic``
    (:func:`sim.camera.camera_mode_report`); any other mode as it is."""
    if requested != "auto":
        return requested
    from sim.camera import camera_mode_report

    return camera_mode_report(requested)[0]


#: how many of the latest rendered frames' dot projections the camera keeps for queries
PROJECTIONS_KEPT = 64


class SimCameraPublisher:
    """Thread publishing the simulated eye-in-hand camera of ``world`` at ``rate_hz``.

    The :class:`sim.camera.SimCamera` is built inside the thread: an offscreen GL context
    belongs to the thread that made it. Rendered frames go out as BGR images (OpenCV's
    order, :class:`hal.messages.ImageMsg`), analytic frames as dot pixels; each is stamped
    when its scene is taken, before the render. For the last :data:`PROJECTIONS_KEPT`
    rendered frames it answers queries on :attr:`hal.runtime.keys.Keys.camera_reference` (``?seq=N``) with the
    model's projection of the dots of image ``N`` (:class:`hal.messages.DotPixelsMsg`, dots
    0..3 in physical order): what vision asks for when it acquires the target in that image.
    A query is not a publication, so a recording of the robot's keys does not hold them.
    """

    def __init__(self, node: NodeRuntime, world, mode: str, rate_hz: float, encoding: str = "raw", size: tuple[int, int] = (640, 480)) -> None:
        self.node = node
        self.world = world
        self.requested_mode = mode
        self.encoding = encoding
        self.rate_hz = rate_hz
        self.size = size
        self.period = 1.0 / rate_hz
        self.seq = 0
        self.mode = ""
        self.ready = threading.Event()
        self._projections: dict[int, bytes] = {}  # image seq -> encoded DotPixelsMsg, insertion order
        self._projections_lock = threading.Lock()
        self._queryable = None
        self._thread = threading.Thread(target=self._loop, name="sim-camera", daemon=True)

    def start(self) -> None:
        if self.requested_mode == "rendered":
            self._queryable = self.node.session.declare_queryable(self.node.keys.camera_reference, self._answer)
        self._thread.start()

    def join(self, timeout: float = 2.0) -> None:
        """Wait for the thread to release its renderer (after ``node.stop`` is set).

        The GL context and the MuJoCo world must outlive the last frame: tearing them
        down under a thread that is still rendering crashes the process.
        """
        if self._thread.is_alive():
            self._thread.join(timeout)
        if self._queryable is not None:
            self._queryable.undeclare()
            self._queryable = None

    def _loop(self) -> None:
        from sim.camera import SimCamera

        try:
            camera = SimCamera(self.world, self.requested_mode, self.size[0], self.size[1], self.rate_hz)
        except Exception as exc:
            self.node.record_error(f"camera: {exc!r}")
            self.ready.set()
            return
        self.mode = camera.mode
        if camera.fallback_reason:
            self.node.record_error(f"camera: rendering unavailable ({camera.fallback_reason}), analytic camera")
        self.ready.set()
        stop = self.node.stop
        next_t = time.monotonic()
        try:
            while not stop.is_set():
                try:
                    self.publish_one(camera)
                except Exception as exc:  # the camera failing must not kill the arm's loop
                    self.node.record_error(f"camera: {exc!r}")
                next_t += self.period
                delay = next_t - time.monotonic()
                if delay < 0:
                    next_t = time.monotonic()
                elif stop.wait(delay):
                    break
        finally:
            camera.close()

    def publish_one(self, camera) -> None:
        self.seq += 1
        stamp = now_stamp()
        frame = camera.capture()
        dots = frame.dots
        visible = dots.all_visible
        uv = dots.uv if visible else dots.uv[dots.visible]
        projection = DotPixelsMsg(self.seq, stamp, camera.width, camera.height, bool(visible), np.asarray(uv, dtype=float).reshape(-1, 2))
        if frame.image is None:
            self.node.publish(self.node.keys.dots, projection)
            return
        with self._projections_lock:
            self._projections[self.seq] = projection.encode()
            while len(self._projections) > PROJECTIONS_KEPT:
                del self._projections[next(iter(self._projections))]
        self.node.publish(self.node.keys.image, ImageMsg.from_array(self.seq, stamp, frame.image, self.encoding))

    def _answer(self, query) -> None:
        """A query ``camera/reference?seq=N`` (Zenoh's thread): the projection of image N, if kept."""
        try:
            seq = int(query.parameters.get("seq") or "")
        except ValueError:
            return
        with self._projections_lock:
            payload = self._projections.get(seq)
        if payload is not None:
            query.reply(query.key_expr, payload)
