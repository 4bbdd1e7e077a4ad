"""The simulated camera: analytic projection consistent with the robot kinematics and the
vision intrinsics; rendered dots (detected in the image) agree with the analytic projection
to about a pixel; frame rate; fallback to analytic when rendering is unavailable."""

from __future__ import annotations

import numpy as np
import pytest

import sim.camera as sim_camera
from hal.robot import available_robots
from sim.camera import SimCamera
from sim.gl import RenderingUnavailable, rendering_available
from sim.world import SimWorld
from vision.exceptions import SourceError

pytestmark = pytest.mark.sim
ROBOTS = available_robots()

needs_rendering = pytest.mark.skipif(not rendering_available()[0], reason=f"no offscreen GL: {rendering_available()[1]}")


def detect_dot_centres(image: np.ndarray) -> np.ndarray:
    """(N, 2) pixel centroids of the bright blobs: vision.detect.detect_dots when it exists,
    else a threshold + connected-components centroid (pixel centres at integers)."""
    try:
        from vision.detect import detect_dots
    except ImportError:
        import cv2

        gray = cv2.cvtColor(image, cv2.COLOR_BGR2GRAY)
        count, _, stats, centroids = cv2.connectedComponentsWithStats((gray > 128).astype(np.uint8))
        return centroids[1:][stats[1:, cv2.CC_STAT_AREA] >= 10]
    return np.asarray(detect_dots(image, expected=4), dtype=float)


def match(detected: np.ndarray, expected: np.ndarray) -> np.ndarray:
    """For each expected pixel, the distance to the nearest detection [px]."""
    d = np.linalg.norm(expected[:, None, :] - detected[None, :, :], axis=2)
    return d.min(axis=1)


@pytest.fixture(params=ROBOTS, scope="module")
def world(request) -> SimWorld:
    return SimWorld(request.param, rendering=True)


def test_analytic_projection_matches_robot_kinematics(world):
    """u = K [R^T (X - p)] with (R, p) from Pinocchio and K from vision.camera."""
    world.reset()
    cam = SimCamera(world, "analytic", 320, 240)
    rng = np.random.default_rng(7)
    robot = world.robot
    home = robot.q_home
    for _ in range(5):
        q = np.clip(home + rng.normal(0, 0.05, robot.n), robot.q_min, robot.q_max)
        world.data.qpos[world.qpos_adr] = q
        dots = cam.project()
        R, p = robot.camera_pose(q)
        pc = (world.dot_positions() - p) @ R
        np.testing.assert_allclose(dots.points_camera, pc, atol=1e-9)
        np.testing.assert_allclose(dots.uv, cam.intrinsics.project(pc), atol=1e-9)
    world.reset()
    assert cam.mode == "analytic" and cam.capture().image is None
    with pytest.raises(SourceError, match="analytic"):
        cam.read()


def test_points_behind_or_outside_are_flagged(world):
    world.reset()
    cam = SimCamera(world, "analytic", 320, 240)
    world.sync_kinematics()
    R, p = world.camera_pose()
    sites = world.dot_site_ids
    body = world.model.site_bodyid[sites[0]]
    Rb, pb = world.data.xmat[body].reshape(3, 3), world.data.xpos[body]
    saved = world.model.site_pos[sites].copy()
    try:
        assert cam.project().all_visible
        behind = p - 0.3 * R[:, 2] + 0.05 * R[:, 0]  # 0.3 m behind the optical centre
        outside = p + 1.0 * R[:, 2] + 2.0 * R[:, 0]  # in front, x/z = 2: right of the image
        world.model.site_pos[sites[0]] = Rb.T @ (behind - pb)
        world.model.site_pos[sites[1]] = Rb.T @ (outside - pb)
        dots = cam.project()
        assert not dots.in_front[0] and np.isnan(dots.uv[0]).all() and not dots.in_image[0]
        assert dots.in_front[1] and not dots.in_image[1] and dots.uv[1, 0] > cam.width
        assert dots.visible[2:].all() and not dots.all_visible
    finally:
        world.model.site_pos[sites] = saved
        world.sync_kinematics()


@needs_rendering
@pytest.mark.parametrize("size", [(320, 240), (640, 480)])
def test_rendered_dots_agree_with_analytic_projection(world, size):
    width, height = size
    world.reset()
    robot = world.robot
    rng = np.random.default_rng(11)
    with SimCamera(world, "rendered", width, height) as cam:
        assert cam.mode == "rendered" and not cam.fallback_reason
        checked = 0
        for k in range(4):
            q = robot.q_home if k == 0 else np.clip(
                robot.q_home + rng.normal(0, 0.04, robot.n), robot.q_min, robot.q_max
            )
            world.data.qpos[world.qpos_adr] = q
            frame = cam.capture()
            if not np.all(cam.intrinsics.contains(frame.dots.uv, margin=10.0)):
                continue
            assert frame.image.shape == (height, width, 3) and frame.image.dtype == np.uint8
            detected = detect_dot_centres(frame.image)
            assert len(detected) == 4, detected
            err = match(detected, frame.dots.uv)
            assert np.all(err < 1.0), err
            checked += 1
        assert checked >= 2
        stamp, image = cam.read()
        assert image.shape == (height, width, 3) and stamp == world.time
    world.reset()


def test_poll_delivers_frames_at_the_rate(world):
    world.reset()
    cam = SimCamera(world, "analytic", 320, 240, rate=30.0)
    frames = []
    for _ in range(500):  # 1 s of simulated time at 2 ms
        world.step(1)
        frame = cam.poll()
        if frame is not None:
            frames.append(frame.stamp)
    assert len(frames) in (30, 31)
    assert np.all(np.diff(frames) >= 1 / 30 - world.timestep)
    world.reset()


def test_rendered_mode_falls_back_when_gl_is_unavailable(world, monkeypatch):
    monkeypatch.setattr(sim_camera, "rendering_available", lambda: (False, "no GL in this test"))
    cam = SimCamera(world, "rendered", 320, 240)
    assert cam.mode == "analytic" and cam.fallback_reason == "no GL in this test"
    assert cam.project().all_visible
    with pytest.raises(RenderingUnavailable, match="no GL in this test"):
        SimCamera(world, "rendered", 320, 240, fallback=False)
    assert sim_camera.camera_mode_report("rendered") == ("analytic", "fallback: no GL in this test")
    with pytest.raises(ValueError):
        SimCamera(world, "fisheye")
