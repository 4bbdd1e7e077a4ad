"""The emulated arm's eye-in-hand camera over Zenoh (``vservo emulate-arm --camera ...``).

The emulator process owns the simulated world (the MuJoCo joints behind the emulated
drives), so it is the one that can see it: :class:`EmulatorCamera` publishes the
camera of that world as the camera program would, as the HAL's sim backend does
(:class:`sim.camera_publisher.SimCameraPublisher`): ``analytic`` dot pixels
(:class:`hal.messages.DotPixelsMsg` on ``vservo/<robot>/camera/dots``) or ``rendered``
images (:class:`hal.messages.ImageMsg` on ``vservo/<robot>/camera/image``), from a thread
at ``rate`` [Hz]. The Zenoh program name is ``camera`` (liveliness ``alive/camera``,
health ``camera/health``; with ``--tls`` the ``camera`` identity, which may publish
``camera/**``).
"""

from __future__ import annotations

import logging

log = logging.getLogger(__name__)

#: camera modes of ``vservo emulate-arm --camera`` (none: no Zenoh session at all)
CAMERA_MODES = ("none", "auto", "analytic", "rendered")
#: the Zenoh program name of the emulator's camera
PROGRAM = "camera"


class CameraUnavailable(RuntimeError):
    """The emulated arm has no world to look at (``reason`` says why)."""

    def __init__(self, reason: str) -> None:
        self.reason = reason
        super().__init__(reason)


def world_of(joints):
    """The :class:`sim.world.SimWorld` behind ``joints`` (a MujocoJoints), or raise
    :class:`CameraUnavailable` (ideal joints have no world)."""
    arm = getattr(joints, "arm", None)
    world = getattr(arm, "world", None)
    if world is None:
        raise CameraUnavailable(f"the camera needs the MuJoCo joints (got {type(joints).__name__}: drop --kinematic)")
    return world


class EmulatorCamera:
    """Publishes the camera of ``world`` over Zenoh until :meth:`close`.

    ``keys``: :class:`hal.runtime.keys.Keys` of the robot; ``conf``: the Zenoh
    configuration (:func:`hal.runtime.config.config_from_args`); ``mode``: "analytic" or
    "rendered" (resolve "auto" with :func:`sim.camera_publisher.choose_camera_mode` first; a rendered
    camera whose offscreen GL fails falls back to analytic, and says so in its health);
    ``rate`` [Hz]; ``encoding``: "raw", "jpeg" or "png" (rendered images).
    """

    def __init__(self, world, keys, conf, mode: str, rate: float = 30.0, encoding: str = "raw") -> None:
        if mode not in ("analytic", "rendered"):
            raise ValueError(f"camera mode must be analytic or rendered, got {mode!r}")
        if not rate > 0:
            raise ValueError(f"camera rate must be > 0 Hz, got {rate}")
        from hal.errors import VservoError
        from sim.camera_publisher import SimCameraPublisher
        from hal.runtime.node import NodeRuntime

        self.node = NodeRuntime(PROGRAM, keys, conf, target_rate_hz=rate, recoverable=(VservoError,))
        self.node.__enter__()
        try:
            self.publisher = SimCameraPublisher(self.node, world, mode, rate, encoding)
            self.publisher.start()
            self.publisher.ready.wait(30.0)
        except BaseException:
            self.node.close()
            raise
        self.node.state = "running"

    @property
    def mode(self) -> str:
        """The mode in use ("analytic", "rendered"; "" if the camera could not start)."""
        return self.publisher.mode

    @property
    def frames(self) -> int:
        return self.publisher.seq

    def tick(self) -> None:
        """Publish the health message when one is due (about once a second)."""
        self.node.publish_health()

    def close(self) -> None:
        """Stop the thread (its renderer released), then close the session (idempotent)."""
        self.node.stop.set("emulator stopping")
        self.publisher.join(5.0)
        self.node.close()


__all__ = ["CAMERA_MODES", "CameraUnavailable", "EmulatorCamera", "PROGRAM", "world_of"]
