"""``vservo demo``: the whole method, as separate programs over Zenoh on loopback.

1. Teaches the goal: the simulated camera's view at the goal pose gives the desired
   features (:meth:`vision.pipeline.VisionPipeline.teach`), saved as ``desired.json``.
2. Starts ``vservo hal`` (sim backend, ur5e, at the start pose of ``--scenario``; rendered camera if offscreen
   GL works, analytic otherwise), ``vservo vision`` and ``vservo controller --request-arm``
   (the full method: stack of tasks, projected-gradient avoidance, stack controller), each
   in its own process, peers on ``tcp/127.0.0.1`` with multicast scouting off.
3. Shows live progress (stack content, feature error, events) while it records every
   message (images thinned to 2 Hz) into ``messages.mcap``.
4. Converged = the controller says so (all tasks stacked, none removed, slow) and the
   feature error ‖s − s*‖ stays under ``--tolerance`` for 0.5 s. Then it stops every
   process with SIGINT, writes ``summary.json`` and the reproduction's figures
   (:mod:`sim.experiments.figures`: joint positions normalised between their limits, feature errors, a
   line at each stack event), and prints a summary. Exit code 0 only on convergence.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import threading
import time
from pathlib import Path

import numpy as np

from hal.runtime.keys import Keys
from sim.experiments.scenario import DEMO_SCENARIOS

def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--camera", choices=("auto", "rendered", "analytic"), default="auto", help="simulated camera (default auto: rendered if offscreen GL works)")
    parser.add_argument("--scenario", choices=sorted(DEMO_SCENARIOS), default="joint-limits", help="start and goal (default joint-limits: a start in a joint's avoidance zone, the stack controller removes and re-inserts a task; offset: home offset on every joint, no removal)")
    parser.add_argument("--timeout", type=float, default=90.0, help="give up after this long [s] (default 90)")
    parser.add_argument("--tolerance", type=float, default=2e-3, help="convergence: feature error norm under this (default 2e-3)")
    parser.add_argument("--gain", type=float, default=1.0, help="task gain lambda [1/s] (default 1.0)")
    parser.add_argument("--rate", type=float, default=100.0, help="control rate of HAL and controller [Hz] (default 100)")
    parser.add_argument("--run-dir", type=Path, default=None, help="where to write the run (default runs/demo-<UTC time>)")
    parser.add_argument("--robot", default="demo", help="robot name in the key expressions (default demo)")
    parser.add_argument("--port", type=int, default=0, help="HAL's TCP port on 127.0.0.1 (default: a free one)")
    parser.add_argument("--tls", action="store_true", help="run over mutual TLS with access control (certificates made in the run directory)")
    parser.add_argument("--no-figures", action="store_true", help="do not draw the figures")
    parser.add_argument("--json", action="store_true", help="print the summary as JSON")


def teach_goal(q_goal, camera_mode: str, run_dir: Path):
    """Desired features of the view at ``q_goal``; returns (DesiredFeatures, camera mode used)."""
    from sim.camera import SimCamera
    from sim.world import SimWorld
    from vision.pipeline import VisionPipeline

    world = SimWorld("ur5e", rendering=camera_mode == "rendered")
    world.reset(q=np.asarray(q_goal, dtype=float))
    with SimCamera(world, camera_mode) as cam:
        pipeline = VisionPipeline(cam.intrinsics)
        frame = cam.capture()
        if frame.image is not None:
            import cv2

            desired = pipeline.teach(image=cv2.cvtColor(frame.image, cv2.COLOR_RGB2BGR))
        else:
            desired = pipeline.teach(uv=frame.dots.uv)
        mode = cam.mode
    desired.save(run_dir / "desired.json")
    return desired, mode


class Recorder:
    """Subscribes to everything under ``vservo/<robot>/`` and records it to MCAP; keeps the
    joint states and controller statuses in memory for the summary and the figures."""

    def __init__(self, session, keys: Keys, path: Path, image_period_s: float = 0.5) -> None:
        from sim.experiments.recording import McapWriter

        self.keys = keys
        self.writer = McapWriter(path, profile="", library="vservo demo")
        self.image_period_s = image_period_s
        self._last_image = 0.0
        self.lock = threading.Lock()
        self.joint_states: list = []
        self.features: list = []
        self.statuses: list = []
        self.hal_status = None
        self.t0 = time.time()
        self.sub = session.declare_subscriber(f"{keys.root}/**", self._on_sample)

    def _on_sample(self, sample) -> None:
        from controller.messages import ControllerStatus
        from hal.messages import HalStatus, JointStateMsg
        from hal.runtime.codec import DecodeError, decode
        from vision.messages import FeatureSetMsg

        key = str(sample.key_expr)
        data = sample.payload.to_bytes()
        now = time.time()
        if key == self.keys.image:
            if now - self._last_image < self.image_period_s:
                return
            self._last_image = now
        self.writer.write(key, data, int(now * 1e9))
        try:
            msg = decode(data)
        except DecodeError:
            return
        with self.lock:
            if isinstance(msg, JointStateMsg):
                self.joint_states.append((now - self.t0, msg.positions.copy()))
            elif isinstance(msg, FeatureSetMsg):
                self.features.append((now - self.t0, msg))
            elif isinstance(msg, ControllerStatus):
                self.statuses.append((now - self.t0, msg))
            elif isinstance(msg, HalStatus):
                self.hal_status = msg

    def latest_status(self):
        with self.lock:
            return self.statuses[-1][1] if self.statuses else None

    def close(self) -> None:
        self.sub.undeclare()
        self.writer.close()


def draw_figures(recorder: Recorder, robot, s_star, events: list[dict], summary: dict, run_dir: Path) -> list[Path]:
    """The reproduction's figures (:mod:`sim.experiments.figures`) of this run: joint positions normalised
    between their limits and the six feature errors over time, a line at each stack event."""
    from sim.experiments.figures import errors_figure, joints_figure
    from sim.experiments.trace import RunRecord, RunResult
    from vision.features import feature_error

    with recorder.lock:
        js = list(recorder.joint_states)
        feats = list(recorder.features)
        sts = list(recorder.statuses)
    if not js:
        return []
    record = RunRecord()
    k, err = 0, np.full(6, np.nan)
    for t, q in js:
        while k < len(feats) and feats[k][0] <= t:
            _tf, fs = feats[k]
            err = np.asarray(feature_error(fs.s, s_star), dtype=float) if fs.valid else np.full(6, np.nan)
            k += 1
        record.t.append(t)
        record.q.append(q)
        record.error.append(err.copy())
    timed = []
    for e in events:  # events carry the controller's clock: place each at the first status announcing it
        t_e = next((t for t, st in sts if st.event_count > e["index"]), None)
        if t_e is not None:
            timed.append({**e, "time_s": t_e})
    converged = bool(summary["converged"])
    result = RunResult(
        robot="ur5e demo", variant="full (hal, vision, controller over Zenoh)",
        joint_names=tuple(robot.joint_names), q_min=robot.q_min, q_max=robot.q_max, rho=0.1, record=record,
        outcome="converged" if converged else "timeout", events=timed,
        final_error=summary["final_error"] or float("nan"), converge_time_s=js[-1][0] if converged else None,
        detail=summary.get("failure", ""), duration_s=js[-1][0], wall_time_s=summary["duration_s"],
    )  # fmt: skip
    return [joints_figure([result], run_dir / "demo_joints.png"), errors_figure([result], run_dir / "demo_errors.png")]


def _progress_line(elapsed: float, status) -> str:
    if status is None:
        return f"[{elapsed:5.1f} s] waiting for the controller..."
    stack = ",".join(status.stack) or "-"
    err = "-" if status.feature_error < 0 else f"{status.feature_error:.2e}"
    reason = f" ({status.reason})" if status.reason else ""
    return f"[{elapsed:5.1f} s] {status.mode:<9} stack [{stack}] ‖s−s*‖ {err} events {status.event_count}{reason}"


def run(args: argparse.Namespace) -> int:
    import zenoh

    from hal.runtime.config import make_config
    from hal.runtime.processes import Program, free_tcp_port

    t_start = time.monotonic()
    run_dir = args.run_dir or Path("runs") / time.strftime("demo-%Y%m%dT%H%M%SZ", time.gmtime())
    run_dir.mkdir(parents=True, exist_ok=True)
    say = (lambda *a: print(*a, file=sys.stderr)) if args.json else print
    camera_mode = args.camera
    if camera_mode in ("auto", "rendered"):
        from sim.gl import rendering_available

        os.environ.setdefault("MUJOCO_GL", "egl")
        ok, why = rendering_available()
        if not ok:
            if camera_mode == "rendered":
                say(f"vservo demo: offscreen rendering unavailable ({why}); use --camera analytic")
                return 1
            say(f"offscreen rendering unavailable ({why}): analytic camera")
        camera_mode = "rendered" if ok else "analytic"
    scenario = DEMO_SCENARIOS[args.scenario]
    q_start, q_goal = np.array(scenario.q_start), np.array(scenario.q_goal)
    desired, camera_mode = teach_goal(q_goal, camera_mode, run_dir)
    say(f"goal taught ({camera_mode} camera): s* = {np.round(desired.s_star, 4).tolist()}")

    keys = Keys(args.robot)
    port = args.port or free_tcp_port()
    scheme = "tls" if args.tls else "tcp"
    hal_endpoint = f"{scheme}/127.0.0.1:{port}"
    common = ["--robot", keys.robot]
    tls_args: dict[str, list[str]] = {p: [] for p in ("hal", "vision", "controller", "monitor")}
    if args.tls:
        from hal.runtime.certs import generate

        certs = run_dir / "certs"
        generate(certs)
        for p in tls_args:
            tls_args[p] = ["--tls", str(certs), "--identity", p]
    desired_path = str(run_dir / "desired.json")
    env = {"MUJOCO_GL": "egl"} if camera_mode == "rendered" else {}
    programs: list[Program] = []
    summary: dict = {"converged": False, "final_error": None, "events": [], "duration_s": 0.0, "run_dir": str(run_dir.resolve())}
    recorder = None
    try:
        programs.append(Program("hal", ["hal", "--camera", camera_mode, "--rate", str(args.rate), "--q-start", *map(str, q_start), "--listen", hal_endpoint, *common, *tls_args["hal"]], run_dir, env))
        programs.append(Program("vision", ["vision", "--desired", desired_path, "--connect", hal_endpoint, *common, *tls_args["vision"]], run_dir))
        programs.append(Program("controller", ["controller", "--desired", desired_path, "--request-arm", "--gain", str(args.gain), "--rate", str(args.rate), "--connect", hal_endpoint, *common, *tls_args["controller"]], run_dir))
        if args.tls:
            from hal.runtime.access import tls_settings

            conf = make_config(connect=[hal_endpoint], listen=["tls/127.0.0.1:0"])
            for k, v in tls_settings(run_dir / "certs", "monitor", keys_robot=keys.robot).items():
                conf.insert_json5(k, json.dumps(v))
        else:
            conf = make_config(connect=[hal_endpoint])
        with zenoh.open(conf) as session:
            recorder = Recorder(session, keys, run_dir / "messages.mcap")
            tty = sys.stdout.isatty() and not args.json
            t_run = time.monotonic()
            below_since = None
            last_print = 0.0
            failure = ""
            while True:
                now = time.monotonic()
                dead = [p.name for p in programs if not p.alive()]
                if dead:
                    failure = f"program(s) exited early: {', '.join(dead)}"
                    break
                if now - t_run > args.timeout:
                    failure = f"no convergence within {args.timeout:.0f} s"
                    break
                status = recorder.latest_status()
                if status is not None and status.mode == "converged" and 0 <= status.feature_error < args.tolerance:
                    below_since = below_since or now
                    if now - below_since >= 0.5:
                        summary["converged"] = True
                        break
                else:
                    below_since = None
                if now - last_print >= (0.2 if tty else 1.0):
                    last_print = now
                    line = _progress_line(now - t_run, status)
                    if tty:
                        print("\r" + line[:150].ljust(150), end="", flush=True)
                    else:
                        say(line)
                time.sleep(0.05)
            if tty:
                print()
            status = recorder.latest_status()
            # events: the full list, from every status seen (each carries the latest ones)
            events: dict[int, dict] = {}
            with recorder.lock:
                for _t, st in recorder.statuses:
                    for e in st.events:
                        events[e["index"]] = e
            summary["events"] = [events[i] for i in sorted(events)]
            summary["final_error"] = None if status is None or status.feature_error < 0 else float(status.feature_error)
            if failure:
                summary["failure"] = failure
            recorder.close()
    finally:
        codes = {p.name: p.stop() for p in reversed(programs)}  # controller first: the HAL sees it go
        summary["exit_codes"] = codes
        unclean = {name: code for name, code in codes.items() if code != 0}
        summary["clean_stop"] = not unclean
        if unclean and not summary.get("failure"):
            summary["failure"] = f"program(s) did not stop cleanly: {unclean}"
    summary["duration_s"] = round(time.monotonic() - t_start, 2)
    summary["camera"] = camera_mode
    summary["mcap_messages"] = recorder.writer.count if recorder else 0
    if recorder is not None and not args.no_figures:
        from hal.robot import RobotModel

        try:
            figures = draw_figures(recorder, RobotModel.load("ur5e"), desired.s_star, summary["events"], summary, run_dir)
            summary["figures"] = [str(f) for f in figures]
        except Exception as exc:  # a figure must never turn a converged run into a failure
            summary["figures"] = []
            summary["figures_error"] = f"{type(exc).__name__}: {exc}"
    (run_dir / "summary.json").write_text(json.dumps(summary, indent=2) + "\n")
    if args.json:
        print(json.dumps(summary, indent=2))
    else:
        verdict = "CONVERGED" if summary["converged"] else "FAILED"
        if summary.get("failure"):
            verdict += f" ({summary['failure']})"
        print(f"{verdict}: final ‖s−s*‖ = {summary['final_error']}, {len(summary['events'])} event(s), {summary['duration_s']} s")
        for e in summary["events"]:
            print(f"  t={e['t']:6.2f} s  {e['kind']:<8} {e['task']:<12} {e['reason']}")
        print(f"run directory: {summary['run_dir']} (messages.mcap, summary.json, demo_joints.png, demo_errors.png, logs)")
        if not (summary["converged"] and summary["clean_stop"]):
            for p in programs:
                print(f"--- {p.name}.log (tail)\n{p.log_tail(8)}")
    # 0 only on convergence with every program stopped cleanly (a crash on exit is a bug).
    return 0 if summary["converged"] and summary["clean_stop"] else 1
