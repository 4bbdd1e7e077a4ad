"""``vservo bench latency``: image -> command across processes, and where the time goes.

This process plays the HAL (joint state at 100 Hz, an armed gate) and the camera (a
640x480 grey image of the target, drawn once: rendering is excluded, published at 30 Hz
from its own clock, so frames arrive at any phase of the control clock) through a
:class:`hal.runtime.node.NodeRuntime`, so its images take the same way as a camera
program's (shared memory on one host unless ``--shm off``).  The real ``vservo vision`` and
``vservo controller`` programs run in their own processes, Zenoh peers on ``tcp/127.0.0.1``
with multicast scouting off.

Every image is followed through its stages by the stamps the messages carry (one host:
every process reads the same clock, ``time.time()``):

========================  ===============================================================
``publish``               image stamp (capture) -> ``publish`` returned in the camera
``vision``                -> the feature set's ``stamp`` (built after processing): the image's
                          hop, its decoding and the vision pipeline; ``vision_processing``
                          is the pipeline alone on the same image, timed in this process
``features_hop``          feature set's ``stamp`` -> received here (the controller receives it
                          at the same time)
``controller``            -> the command's ``stamp`` (taken as soon as the law's velocity is
                          known): the control cycle, run in the feature set's callback
``command_hop``           command's ``stamp`` -> received here (the HAL's side)
``image_to_command``      image stamp -> the first command computed from it received here
========================  ===============================================================

Side by side in the same run: shared memory on (``auto`` on loopback) and off (``plain``),
and, with shared memory, the controller on its 100 Hz clock only (``--no-feature-sync``: up
to one period of waiting).  Targets (issue 16): image -> command under 3 ms median and 6 ms
99th percentile.
"""

from __future__ import annotations

import tempfile
import threading
import time
from pathlib import Path

import numpy as np

from hal.runtime.keys import Keys
from hal.tools.bench import time_calls, timing_summary

#: the stages of one image, in order (see the module docstring)
STAGES = ("publish", "vision", "features_hop", "controller", "command_hop")


def target_image(robot: str = "ur5e") -> tuple[np.ndarray, Path]:
    """A 640x480 image of the target at the demo's goal pose, and the desired-features file."""
    from sim.experiments.demo import teach_goal
    from sim.experiments.scenario import UR5E_GOAL
    from vision.synthetic import render_discs

    tmp = Path(tempfile.mkdtemp(prefix="vservo-bench-"))
    desired, _mode = teach_goal(np.array(UR5E_GOAL), "analytic", tmp)
    image = render_discs(desired.uv, 7.0, (640, 480))
    return image, tmp / "desired.json"


def _wall(items):
    """Watcher gives monotonic receive times; message stamps are wall-clock: convert."""
    offset = time.time() - time.monotonic()
    return [(rx + offset, m) for rx, m in items]


#: [s] idle before each call of the ``*_after_idle`` timings: the camera's and the control
#: clock's periods, what the programs sleep between their inputs
VISION_IDLE_S, CONTROL_IDLE_S = 1.0 / 30.0, 0.005


def _vision_logic(desired: Path):
    """The vision program's core for the bench's camera (UR5e intrinsics) and goal ``desired``."""
    from vision.camera_files import default_intrinsics
    from vision.desired import load_desired
    from vision.logic import VisionLogic
    from vision.pipeline import VisionPipeline

    return VisionLogic(VisionPipeline(default_intrinsics("ur5e"), desired=load_desired(str(desired))))


def vision_processing(image: np.ndarray, desired: Path, n: int, idle_s: float = 0.0) -> dict:
    """The vision program's work on one frame, timed in this process: the image message
    decoded, the pipeline (tracking from the previous frame, as in the program) and the
    feature message built; ``idle_s`` [s] of sleep before each call (cold caches)."""
    from hal.messages import ImageMsg
    from hal.runtime.codec import decode

    logic = _vision_logic(desired)
    payload = ImageMsg.from_array(1, time.time(), image).encode()
    return timing_summary(time_calls(lambda: logic.step(decode(payload, ImageMsg)), n, warmup=20, idle_s=idle_s))


def controller_cycle(image: np.ndarray, desired: Path, n: int, idle_s: float = 0.0) -> dict:
    """The controller program's cycle on the feature set of ``image``, timed in this
    process: :meth:`controller.logic.ControllerLogic.step` (checks, camera Jacobian, the
    servo) of the full method on the UR5e at the goal, armed; ``idle_s`` [s] of sleep before
    each call (cold caches)."""
    from controller.logic import ControllerLogic, build_servo
    from hal.messages import HalStatus, ImageMsg, JointStateMsg
    from hal.robot import RobotModel
    from sim.experiments.scenario import UR5E_GOAL

    vision = _vision_logic(desired)
    goal = vision.pipeline.desired
    features = vision.step(ImageMsg.from_array(1, time.time(), image))
    robot = RobotModel.load("ur5e")
    logic = ControllerLogic(build_servo(robot, "full", 100.0, 0.5, goal.s_star), robot.camera_jacobian, "bench", goal.s_star)
    logic.on_hal_status(HalStatus(1, time.time(), "armed", "active", "bench", "", 0, 1))
    state = JointStateMsg(1, time.time(), np.array(UR5E_GOAL), np.zeros(6))

    def cycle() -> None:
        now = time.monotonic()
        logic.step(now, state, now, features, now)

    return timing_summary(time_calls(cycle, n, warmup=20, idle_s=idle_s))


def measure_image_to_command(quick: bool, *, feature_sync: bool = True, shm: str = "auto", image=None, desired=None) -> dict:
    """Run camera + HAL here and vision + controller programs; per-image stage latencies."""
    from hal.messages import ArmRequest, HalStatus, ImageMsg, JointStateMsg
    from hal.runtime.codec import DecodeError, decode
    from hal.runtime.config import make_config
    from hal.runtime.health import now_stamp
    from hal.runtime.node import LoopClock, NodeRuntime
    from hal.runtime.processes import Program, Watcher, free_tcp_port
    from sim.experiments.scenario import UR5E_GOAL
    from vision.camera_files import default_intrinsics, save_intrinsics

    keys = Keys("benchimg")
    if image is None:
        image, desired = target_image()
    log_dir = Path(tempfile.mkdtemp(prefix="vservo-bench-latency-"))
    endpoint = f"tcp/127.0.0.1:{free_tcp_port()}"
    duration = 6.0 if quick else 20.0
    q_goal = np.array(UR5E_GOAL)
    published: dict[float, float] = {}  # image stamp -> publish returned [s, wall clock]
    with NodeRuntime("bench", keys, make_config(listen=[endpoint], shm=shm)) as node:
        session = node.session
        armed_for = [""]

        def on_arm(sample) -> None:
            try:
                armed_for[0] = decode(sample.payload.to_bytes(), ArmRequest).controller_id
            except DecodeError:
                pass

        arm_sub = session.declare_subscriber(keys.arm_request, on_arm)
        w = Watcher(session, [keys.command, keys.features])
        common = ["--robot", keys.robot, "--connect", endpoint, "--shm", shm]
        # this camera is not the simulator's (it does not answer the dot reference query): the
        # vision program is told its intrinsics, as for a real camera
        intrinsics = log_dir / "intrinsics.json"
        save_intrinsics(default_intrinsics("ur5e"), intrinsics)
        programs = [
            Program("vision", ["vision", "--desired", str(desired), "--intrinsics", str(intrinsics), *common], log_dir),
            Program("controller", ["controller", "--desired", str(desired), "--request-arm", *common, *([] if feature_sync else ["--no-feature-sync"])], log_dir),
        ]
        clock = LoopClock(100.0, "bench-hal")
        camera_stop = threading.Event()

        def camera() -> None:  # a 30 Hz camera on its own clock, as a real one is
            cam_clock = LoopClock(30.0, "bench-camera")
            k = 0
            while not camera_stop.is_set():
                k += 1
                stamp = now_stamp()
                node.publish(keys.image, ImageMsg.from_array(k, stamp, image))
                published[stamp] = time.time()
                cam_clock.sleep()

        camera_thread = threading.Thread(target=camera, daemon=True)
        camera_thread.start()
        t_end = None
        t_measure = None
        i = 0
        try:
            start_deadline = time.monotonic() + 60
            while True:
                now = time.monotonic()
                if t_end is None and armed_for[0] and w.latest(keys.command) is not None:
                    t_measure = now + 1.0  # warm-up
                    t_end = t_measure + duration
                if t_end is not None and now > t_end:
                    break
                if t_end is None and now > start_deadline:
                    raise RuntimeError("controller did not start: " + programs[1].log_tail())
                i += 1
                node.publish(keys.joint_state, JointStateMsg(i, now_stamp(), q_goal, np.zeros(6)))
                if i % 10 == 0:
                    gate = "armed" if armed_for[0] else "disarmed"
                    node.publish(keys.hal_status, HalStatus(i, now_stamp(), gate, "active", armed_for[0], "", 0, 1 if armed_for[0] else 0))
                clock.sleep()
        finally:
            camera_stop.set()
            camera_thread.join(2.0)
            for p in programs:
                p.stop()
            w.close()
            arm_sub.undeclare()
        shm_written = node.shm.written if node.shm is not None else 0
    return _stage_report(w, keys, t_measure or 0.0, published, shm_written)


def _stage_report(w, keys: Keys, t_measure: float, published: dict[float, float], shm_written: int) -> dict:
    """Per-image stages (see the module docstring) from the feature sets and commands received."""
    features = {m.image_stamp: (rx, m) for rx, m in _wall(w.since(keys.features, t_measure)) if m.valid}
    first_command: dict[float, tuple[float, object]] = {}
    for rx, m in _wall(w.since(keys.command, t_measure)):
        if m.source_stamp > 0:
            first_command.setdefault(m.source_stamp, (rx, m))  # later cycles reuse the same features
    stages: dict[str, list[float]] = {name: [] for name in (*STAGES, "image_to_command")}
    for image_stamp, (cmd_rx, cmd) in first_command.items():
        stages["image_to_command"].append(cmd_rx - image_stamp)
        if image_stamp not in features or image_stamp not in published:
            continue
        fs_rx, fs = features[image_stamp]
        t_published = published[image_stamp]
        stages["publish"].append(t_published - image_stamp)
        stages["vision"].append(fs.stamp - t_published)
        stages["features_hop"].append(fs_rx - fs.stamp)
        stages["controller"].append(cmd.stamp - fs_rx)
        stages["command_hop"].append(cmd_rx - cmd.stamp)
    out = {name: timing_summary(np.array(v)) for name, v in stages.items() if v}
    out["images"] = len(first_command)
    out["images_through_shm"] = shm_written
    return out


def run(quick: bool = False) -> dict:
    image, desired = target_image()
    shm = measure_image_to_command(quick, image=image, desired=desired)
    plain = measure_image_to_command(quick, shm="off", image=image, desired=desired)
    clocked = measure_image_to_command(quick, feature_sync=False, image=image, desired=desired)
    n = 100 if quick else 300
    processing = vision_processing(image, desired, n)
    processing_idle = vision_processing(image, desired, n // 3, VISION_IDLE_S)
    cycle = controller_cycle(image, desired, n)
    cycle_idle = controller_cycle(image, desired, n, CONTROL_IDLE_S)

    def median(d: dict) -> float:
        return d["image_to_command"]["median_us"]

    return {
        "shm": shm,
        "plain": plain,
        "control_clock_only": clocked,
        "vision_processing": processing,
        "vision_processing_after_idle": processing_idle,
        "controller_cycle": cycle,
        "controller_cycle_after_idle": cycle_idle,
        "ratios": {
            "plain_over_shm": median(plain) / median(shm),
            "clock_only_over_feature_sync": median(clocked) / median(shm),
            "vision_after_idle_over_warm": processing_idle["median_us"] / processing["median_us"],
            "controller_after_idle_over_warm": cycle_idle["median_us"] / cycle["median_us"],
        },
        "targets": {"shm.image_to_command": 3000.0},
    }
