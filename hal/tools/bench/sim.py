"""``vservo bench sim``: real-time factor of the stepped simulation, with and without camera.

Each case runs the stepped MuJoCo arm (physics at the model's 2 ms step) under a 100 Hz
control loop writing smooth joint velocity commands, with the eye-in-hand camera polled at
30 Hz: analytic (projected dots), rendered at 320x240, rendered at 640x480; plus physics
alone. real_time_factor = simulated seconds / wall-clock seconds (> 1: faster than real
time). Per-frame camera costs are medians / p99 in µs (hal.tools.bench.timing_summary).
Rendering uses MuJoCo's offscreen Renderer (MUJOCO_GL=egl: software Mesa on this kind of
machine); when GL is unavailable the rendered cases say why instead of a figure.
"""

from __future__ import annotations

import time

import numpy as np

from hal.robot import available_robots
from hal.tools.bench import timing_summary
from sim.gl import import_mujoco, rendering_available

CONTROL_PERIOD = 0.01  # [s]
CAMERA_RATE = 30.0  # [Hz]


def _run_case(robot: str, camera_mode: str | None, size: tuple[int, int], sim_seconds: float) -> dict:
    from sim.camera import SimCamera
    from sim.mujoco_arm import MujocoArm

    arm = MujocoArm(robot, clock="stepped")
    arm.configure()
    arm.activate()
    camera = None
    if camera_mode is not None:
        camera = SimCamera(arm.world, camera_mode, size[0], size[1], rate=CAMERA_RATE, fallback=False)
    amplitude = 0.2 * arm.limits.v_max
    frequency = np.linspace(0.3, 0.8, arm.n)  # [Hz] slow sines: the arm stays in its range
    frame_times = []
    steps = int(round(sim_seconds / CONTROL_PERIOD))
    clock = time.perf_counter
    t_start = clock()
    for k in range(steps):
        t = k * CONTROL_PERIOD
        arm.write(amplitude * np.sin(2 * np.pi * frequency * t))
        arm.advance(CONTROL_PERIOD)
        if camera is not None:
            t0 = clock()
            frame = camera.poll()
            if frame is not None:
                frame_times.append(clock() - t0)
    wall = clock() - t_start
    simulated = arm.sim_time
    arm.shutdown()
    out = {
        "robot": robot,
        "camera": camera_mode or "none",
        "simulated_s": round(simulated, 3),
        "wall_s": round(wall, 4),
        "real_time_factor": simulated / wall,
    }
    if camera is not None:
        out.update(width=size[0], height=size[1], rate_hz=CAMERA_RATE, frames=len(frame_times))
        out["frame"] = timing_summary(frame_times)
        camera.close()
    return out


def run(quick: bool = False) -> dict:
    """The benchmark figures (plain JSON data)."""
    import_mujoco(rendering=True)
    ok, reason = rendering_available()
    seconds = 1.0 if quick else 5.0
    robot = "ur5e"
    cases: dict = {
        "physics_only": _run_case(robot, None, (0, 0), seconds),
        "analytic_camera": _run_case(robot, "analytic", (640, 480), seconds),
    }
    for width, height in ((320, 240), (640, 480)):
        name = f"rendered_{width}x{height}"
        cases[name] = (
            _run_case(robot, "rendered", (width, height), seconds)
            if ok
            else {"unavailable": reason}
        )
    others = {
        name: _run_case(name, "analytic", (640, 480), seconds)["real_time_factor"]
        for name in available_robots()
        if name != robot
    }
    rtf = {name: case.get("real_time_factor") for name, case in cases.items()}
    base = rtf["analytic_camera"]
    return {
        "robot": robot,
        "control_period_s": CONTROL_PERIOD,
        "camera_rate_hz": CAMERA_RATE,
        "rendering": reason,
        "real_time_factor": rtf,
        "slowdown_vs_analytic": {
            name: (base / value if value else None) for name, value in rtf.items() if name != "analytic_camera"
        },
        "analytic_real_time_factor_other_robots": others,
        "cases": cases,
    }
