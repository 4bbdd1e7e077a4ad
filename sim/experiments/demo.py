"""``vservo demo``: the whole method, as separate programs over Zenoh on loopback.

1. Teaches the goal: the simulated camera's view at the goal pose gives the desired
   features (:meth:`vision.pipeline.VisionPipeline.teach`), saved as ``desired.json``.
2. Starts ``vservo hal`` (sim backend, ur5e, at the start pose of ``--scenario``; the
   analytic camera, or with ``--camera rendered`` MuJoCo's images, whose dots vision labels
   at acquisition by the camera's projection of them), ``vservo vision`` and ``vservo controller --request-arm``
   (the full method: stack of tasks, projected-gradient avoidance, stack controller), each
   in its own process, peers on ``tcp/127.0.0.1`` with multicast scouting off.
3. Shows live progress (stack content, feature error, events) while it records the run into
   ``messages.mcap`` with Foxglove's schemas (:mod:`sim.experiments.foxglove_view`: images as
   JPEG at 5 Hz with the calibration, detected and desired dots, joint states and commands,
   the camera pose, features, errors, criteria, stack and events, the programs' logs);
   ``--viz`` serves the same channels live on a Foxglove WebSocket (``ws://127.0.0.1:8765``).
4. Converged = the controller says so (all tasks stacked, none removed, slow) and the
   feature error ‖s − s*‖ stays under ``--tolerance`` for 0.5 s. Then it stops every
   process with SIGINT, finishes the recording, writes ``summary.json`` and the reproduction's figures
   (:mod:`sim.experiments.figures`: joint positions normalised between their limits, feature errors, a
   line at each stack event, the target-lost intervals shaded), and prints a summary.

``--backend can``: the same run on the CAN path, hardware-in-the-loop style, every piece in
its own process: ``vservo can-bus`` (the shared virtual bus, python-can's ``remote``
interface), ``vservo emulate-arm --camera ...`` (the emulated drives, ``--can-protocol``,
on the MuJoCo joints at the start pose; this process owns the simulated world, so it
publishes the eye-in-hand camera over Zenoh), then ``vservo hal --backend can
--can-interface remote`` (the CAN driver at ``--can-rate``), vision and the controller.

Exit code: 0 only on convergence with every program stopped cleanly; 130 when SIGINT
(Ctrl-C) or SIGTERM interrupted it, whenever the signal lands: the signal only sets a flag,
the run then takes the same way out (programs stopped, recording finished, ``summary.json``
with ``"interrupted"``, figures, the list of files left); 1 otherwise, among others as soon as
the HAL latches a stop (its reason said and in the summary's ``failure``: nothing would move
again before the timeout, :func:`hal_latch`).
"""

from __future__ import annotations

import argparse
import json
import os
import shutil
import signal
import sys
import threading
import time
from pathlib import Path

import numpy as np

from hal.runtime.keys import Keys
from sim.experiments.scenario import DEMO_SCENARIOS

#: exit code of a run stopped by SIGINT or SIGTERM (the shell's code for Ctrl-C)
EXIT_INTERRUPTED = 130
#: after SIGINT, how long the programs get to stop by themselves (they got it too when it
#: came from a terminal) before the demo stops them [s]
SIGINT_GRACE_S = 5.0
#: files of a run directory, in the order they are listed
RUN_FILES = ("messages.mcap", "summary.json", "demo_joints.png", "demo_errors.png", "desired.json", "foxglove_layout.json")


def add_arguments(parser: argparse.ArgumentParser) -> None:
    from hal.runtime import cli_args
    from hal.runtime.config import robot_name

    cli_args.one_line_errors(parser)
    from sim.gl import DEFAULT_CAMERA_MODE

    parser.add_argument("--camera", choices=("auto", "rendered", "analytic"), default=DEFAULT_CAMERA_MODE,
                        help=f"simulated camera (default {DEFAULT_CAMERA_MODE}: the dots projected, in their physical order; rendered: "
                        "images through the detector, the first frame labelled by the model's projection of the dots; "
                        "auto: rendered if offscreen GL works)")
    parser.add_argument("--scenario", choices=sorted(DEMO_SCENARIOS), default="joint-limits", help="start and goal (default joint-limits: a start in a joint's avoidance zone, kept off the limit by the projected gradient; offset: home offset on every joint)")
    parser.add_argument("--timeout", type=cli_args.positive_float, default=90.0, help="give up after this long [s] (default 90)")
    parser.add_argument("--tolerance", type=cli_args.positive_float, default=2e-3, help="convergence: feature error norm under this (default 2e-3)")
    parser.add_argument("--gain", type=cli_args.positive_float, default=1.0, help="task gain lambda [1/s] (default 1.0)")
    parser.add_argument("--rate", type=cli_args.rate_hz, default=100.0, help="control rate of HAL and controller [Hz] (default 100)")
    parser.add_argument("--run-dir", type=Path, default=None, help="where to write the run (default runs/demo-<UTC time>)")
    parser.add_argument("--robot", type=robot_name, default="demo", help="robot name: every key lives under vservo/<robot>/ (default demo: "
                        "a demo never shares keys with a robot of the default name, arm)")
    cli_args.add_deprecated_alias(parser, "--port", parser.add_argument(
        "--hal-port", type=cli_args.port_number, default=0, help="the HAL's TCP port on 127.0.0.1 (default 0: a free one)"))
    parser.add_argument("--tls", action="store_true", help="run over mutual TLS with access control (certificates made in the run directory)")
    parser.add_argument("--no-figures", action="store_true", help="do not draw the figures")
    parser.add_argument("--viz", action="store_true", help="serve the live view on a Foxglove WebSocket (ws://127.0.0.1:--viz-port; layout: foxglove_layout.json in the run directory)")
    parser.add_argument("--viz-port", type=cli_args.port_number, default=8765, help="port of the live view's WebSocket on 127.0.0.1 (default 8765; 0: a free one)")
    parser.add_argument("--image-rate", type=cli_args.nonnegative_float, default=5.0, help="camera images recorded (and served) per second [Hz] (default 5; 0: every frame)")
    parser.add_argument("--json", action="store_true", help="print the summary as JSON")
    parser.add_argument("--cell", default="ur5e", metavar="MODEL", help="the simulated cell (the HAL's --robot-model): ur5e, or a camera mount file that puts the simulated camera there (default ur5e)")
    parser.add_argument("--controller-model", dest="controller_model", default=None, metavar="MODEL", help="the robot model the controller believes (its --robot-model: e.g. a measured camera mount; default the cell's)")
    can = parser.add_argument_group("CAN hardware-in-the-loop (--backend can)")
    can.add_argument("--backend", choices=("sim", "can"), default="sim", help="sim: the HAL owns the MuJoCo arm; can: the HAL drives emulated CAN drives "
                     "through a shared virtual bus, each in its own process (vservo can-bus, vservo emulate-arm --camera, vservo hal --backend can); default sim")
    can.add_argument("--can-protocol", choices=("cia402", "piper"), default="cia402", help="protocol of the emulated drives (default cia402)")
    can.add_argument("--can-rate", type=cli_args.rate_hz, default=100.0, help="the CAN driver's cycle rate [Hz] (default 100)")
    can.add_argument("--can-port", type=cli_args.port_number, default=0, help="TCP port of the virtual bus on 127.0.0.1 (default: a free one)")


def teach_goal(q_goal, camera_mode: str, run_dir: Path, cell: str = "ur5e", scene=None):
    """Desired features of the view at ``q_goal`` in the simulated ``cell`` (a ``--robot-model``
    value) and ``scene`` (default the cell's own); returns (DesiredFeatures, camera mode used)."""
    from sim.camera import SimCamera
    from sim.world import SimWorld
    from vision.pipeline import VisionPipeline

    world = SimWorld(cell, scene, rendering=camera_mode == "rendered")
    world.reset(q=np.asarray(q_goal, dtype=float))
    with SimCamera(world, camera_mode) as cam:
        pipeline = VisionPipeline(cam.intrinsics)
        frame = cam.capture()
        if frame.image is not None:  # BGR already, as the HAL publishes it
            desired = pipeline.teach(image=frame.image, reference_uv=frame.dots.uv)
        else:
            desired = pipeline.teach(uv=frame.dots.uv, labelled=True)  # the model's dots 0..3, in order
        mode = cam.mode
    desired.save(run_dir / "desired.json")
    return desired, mode


def draw_figures(recorder, robot, s_star, events: list[dict], summary: dict, run_dir: Path) -> list[Path]:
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
    timed = [{**e, "time_s": e["run_time_s"]} for e in events_on_the_recording_clock(events, sts) if "run_time_s" in e]
    converged = bool(summary["converged"])
    outcome = "converged" if converged else ("interrupted" if summary.get("interrupted") else "timeout")
    result = RunResult(
        robot="ur5e demo", variant="full (hal, vision, controller over Zenoh)",
        joint_names=tuple(robot.joint_names), q_min=robot.q_min, q_max=robot.q_max, rho=0.1, record=record,
        outcome=outcome, events=timed,
        final_error=summary["final_error"] or float("nan"), converge_time_s=summary.get("converged_at_s") if converged else None,
        detail=summary.get("failure", ""), duration_s=js[-1][0], wall_time_s=summary["duration_s"],
    )  # fmt: skip
    return [joints_figure([result], run_dir / "demo_joints.png"), errors_figure([result], run_dir / "demo_errors.png")]


def events_on_the_recording_clock(events: list[dict], statuses: list) -> list[dict]:
    """``events`` (each on the controller's clock, ``time_s``: 0 at the controller's start)
    with ``run_time_s`` added: the time of the first status announcing it on the recording's
    clock [s since the recorder started], the clock of the figures, of the progress lines and
    of ``converged_at_s``; an event no status announced yet has none."""
    out = []
    for e in events:
        t_e = next((t for t, st in statuses if st.event_count > e["index"]), None)
        out.append(e if t_e is None else {**e, "run_time_s": round(float(t_e), 2)})
    return out


def _progress_line(elapsed: float, status) -> str:
    if status is None:
        return f"[{elapsed:5.1f} s] waiting for the controller..."
    stack = ",".join(status.stack) or "-"
    err = "-" if status.feature_error < 0 else f"{status.feature_error:.2e}"
    reason = f" ({status.reason})" if status.reason else ""
    return f"[{elapsed:5.1f} s] {status.mode:<9} stack [{stack}] ‖s−s*‖ {err} events {status.event_count}{reason}"


class Interrupts:
    """SIGINT and SIGTERM set a flag instead of raising: ``with Interrupts() as stop:`` then
    ``stop.signal_name`` is "" or the first signal's name (``SIGINT``, ``SIGTERM``); the
    previous handlers come back on exit. Outside the main thread it installs nothing."""

    def __init__(self) -> None:
        self.signal_name = ""
        self.event = threading.Event()
        self._previous: dict[int, object] = {}

    def _handler(self, signum, _frame) -> None:
        self.signal_name = self.signal_name or signal.Signals(signum).name
        self.event.set()

    def __bool__(self) -> bool:
        return self.event.is_set()

    def __enter__(self) -> Interrupts:
        if threading.current_thread() is threading.main_thread():
            for sig in (signal.SIGINT, signal.SIGTERM):
                self._previous[sig] = signal.signal(sig, self._handler)
        return self

    def __exit__(self, *exc) -> None:
        for sig, handler in self._previous.items():
            signal.signal(sig, handler)


def _files_left(run_dir: Path) -> list[str]:
    """The files of ``run_dir``: the run's own (:data:`RUN_FILES`) first, then the logs and the rest."""
    present = sorted(p.name for p in run_dir.iterdir() if p.is_file()) if run_dir.is_dir() else []
    return [n for n in RUN_FILES if n in present] + [n for n in present if n not in RUN_FILES]


def _choose_camera(requested: str, say) -> str | None:
    """The camera to use: rendered when asked or when "auto" finds offscreen GL; None if
    "rendered" was asked and cannot work."""
    if requested not in ("auto", "rendered"):
        return requested
    from sim.gl import rendering_available

    os.environ.setdefault("MUJOCO_GL", "egl")
    ok, why = rendering_available()
    if not ok:
        if requested == "rendered":
            say(f"vservo demo: offscreen rendering unavailable ({why}); use --camera analytic")
            return None
        say(f"offscreen rendering unavailable ({why}): analytic camera")
    return "rendered" if ok else "analytic"


def run(args: argparse.Namespace) -> int:
    """The demo's exit code (module docstring); an error that escapes the run (a run
    directory that cannot be made, a program that cannot start) is one line and status 1
    (:func:`hal.runtime.cli_args.guarded`), after the summary was written if it could be."""
    from hal.runtime.cli_args import guarded

    def body() -> int:
        with Interrupts() as stop:
            return _run(args, stop)

    return guarded("demo", body)


def _run(args: argparse.Namespace, stop: Interrupts) -> int:
    t_start = time.monotonic()
    _check_edges(args)
    run_dir = args.run_dir or Path("runs") / time.strftime("demo-%Y%m%dT%H%M%SZ", time.gmtime())
    run_dir.mkdir(parents=args.run_dir is None, exist_ok=True)  # the default's runs/ folder, never a named one's parents
    say = (lambda *a: print(*a, file=sys.stderr, flush=True)) if args.json else (lambda *a: print(*a, flush=True))
    summary: dict = {"converged": False, "final_error": None, "events": [], "duration_s": 0.0, "run_dir": str(run_dir.resolve())}
    programs: list = []
    announced: list = []  # the discovery file, once written (hal.runtime.discovery)
    live = None
    session = None
    camera_mode = args.camera
    desired = None
    try:
        camera_mode = _choose_camera(args.camera, say)
        if camera_mode is None:
            summary["failure"] = "offscreen rendering unavailable"
            return 1
        scenario = DEMO_SCENARIOS[args.scenario]
        q_start, q_goal = np.array(scenario.q_start), np.array(scenario.q_goal)
        if not stop:
            desired, camera_mode = teach_goal(q_goal, camera_mode, run_dir, args.cell, scenario.scene)
            say(f"goal taught ({camera_mode} camera): s* = {np.round(desired.s_star, 4).tolist()}")
        if not stop:
            session, live = _start(args, run_dir, camera_mode, q_start, desired, programs, stop, say, announced, scenario.scene)
        if live is not None and not stop:
            _supervise(args, programs, live, summary, stop, say)
    except DemoStartupError as exc:  # a program that did not come up: said in the summary, with its log
        summary["failure"] = str(exc)
        say(f"vservo demo: {exc}\n--- {exc.program}.log (tail)\n{exc.log_tail}")
    except Exception as exc:
        summary["failure"] = f"{type(exc).__name__}: {exc}"
        raise
    finally:
        # whatever happened (a signal, an error): stop the programs (controller first: the HAL
        # sees it go), then take their last log lines and finish the recording
        if stop.signal_name == "SIGINT":
            _let_them_stop(programs, SIGINT_GRACE_S)
        from hal.runtime.discovery import withdraw

        for path in announced:
            withdraw(path)
        codes = {p.name: p.stop() for p in reversed(programs)}
        try:
            if live is not None:
                live.close()
        finally:
            if live is not None:
                _collect(live, summary, args.cell, DEMO_SCENARIOS[args.scenario].q_goal)
            if session is not None:
                session.close()
        summary["exit_codes"] = codes
        unclean = {name: code for name, code in codes.items() if code != 0}
        summary["clean_stop"] = not unclean
        if stop:
            summary["interrupted"] = stop.signal_name
            summary["failure"] = f"interrupted by {stop.signal_name}"
        elif unclean and not summary.get("failure"):
            summary["failure"] = f"program(s) did not stop cleanly: {unclean}"
        _finish(args, summary, live, desired, camera_mode, run_dir, t_start, programs, say)
    if stop:
        return EXIT_INTERRUPTED
    # 0 only on convergence with every program stopped cleanly (a crash on exit is a bug).
    return 0 if summary["converged"] and summary["clean_stop"] else 1


def _check_edges(args: argparse.Namespace) -> None:
    """What can be known wrong before anything starts or is written: the ports (one demo
    holds them already?), the run directory's folder; :class:`~hal.runtime.cli_args.ProgramError`
    or :class:`~hal.runtime.cli_args.UsageError`."""
    from hal.runtime import cli_args

    ports = {"--hal-port": args.hal_port, "--viz-port": args.viz_port if args.viz else 0, "--can-port": args.can_port if args.backend == "can" else 0}
    chosen = [(flag, port) for flag, port in ports.items() if port]
    for i, (flag, port) in enumerate(chosen):
        for other, other_port in chosen[i + 1 :]:
            if port == other_port:
                raise cli_args.UsageError(other, f"{flag} and {other} name the same port {port}")
    for flag, port in chosen:
        cli_args.check_port_free(port, flag)
    if args.run_dir is not None:
        cli_args.output_folder(args.run_dir, "--run-dir")


def _let_them_stop(programs: list, grace_s: float) -> None:
    """Wait up to ``grace_s`` [s] for the programs to exit by themselves. Ctrl-C in a terminal
    sends SIGINT to the whole process group, the programs included: each is already stopping,
    and a second SIGINT from :meth:`Program.stop` could land while Python finalises, when
    the default handler is back, and kill it (exit code -2) instead of letting it finish."""
    deadline = time.monotonic() + grace_s
    while any(p.alive() for p in programs) and time.monotonic() < deadline:
        time.sleep(0.05)


def _start(args, run_dir: Path, camera_mode: str, q_start, desired, programs: list, stop: Interrupts, say, announced: list, scene=None):
    """Start hal, vision and controller (appended to ``programs`` as they start, for the
    caller to stop whatever happens), open the demo's Zenoh session and the recording (and
    the live view with ``--viz``), announce the demo for discovery (its file appended to
    ``announced``); returns (session, live), (None, None) when ``stop`` was set before they
    opened."""
    import zenoh

    from hal.robot import RobotModel
    from hal.runtime.config import make_config
    from hal.runtime.processes import Program, free_tcp_port
    from sim.experiments.foxglove_view import layout_path
    from sim.experiments.record import LiveSession
    from vision.camera_files import default_intrinsics

    keys = Keys(args.robot)
    port = args.hal_port or free_tcp_port()
    scheme = "tls" if args.tls else "tcp"
    hal_endpoint = f"{scheme}/127.0.0.1:{port}"
    common = ["--robot", keys.robot]
    tls_args: dict[str, list[str]] = {p: [] for p in ("hal", "vision", "controller", "monitor", "camera")}
    if args.tls:
        from hal.runtime.certs import generate

        certs = run_dir / "certs"
        generate(certs)
        for p in tls_args:
            tls_args[p] = ["--tls", str(certs), "--identity", p]
    desired_path = str(run_dir / "desired.json")
    env = {"MUJOCO_GL": "egl"} if camera_mode == "rendered" else {}
    scene_args = [] if scene is None else ["--scene", str(scene)]
    hal_argv = ["hal", "--camera", camera_mode, "--rate", str(args.rate), "--q-start", *map(str, q_start), *scene_args, "--robot-model", args.cell, "--listen", hal_endpoint, *common, *tls_args["hal"]]
    if args.backend == "can":
        if not _start_can_world(args, run_dir, camera_mode, q_start, hal_endpoint, common, tls_args["camera"], env, programs, stop, say, scene_args):
            return None, None
        hal_argv = ["hal", "--backend", "can", "--can-protocol", args.can_protocol, "--can-interface", "remote", "--can-channel", programs[0].url,
                    "--can-rate", str(args.can_rate), "--rate", str(args.rate), "--listen", hal_endpoint, *common, *tls_args["hal"]]  # fmt: skip
    argvs = {
        "hal": hal_argv,
        "vision": ["vision", "--desired", desired_path, "--connect", hal_endpoint, *common, *tls_args["vision"]],
        "controller": ["controller", "--desired", desired_path, "--request-arm", "--gain", str(args.gain), "--rate", str(args.rate), "--robot-model", args.controller_model or args.cell,
                       "--connect", hal_endpoint, *common, *tls_args["controller"]],
    }  # fmt: skip
    for name, argv in argvs.items():
        if stop:
            return None, None
        programs.append(Program(name, argv, run_dir, env if name == "hal" and args.backend == "sim" else None))
    session = None
    try:
        if args.tls:
            from hal.runtime.access import tls_settings

            conf = make_config(connect=[hal_endpoint], listen=["tls/127.0.0.1:0"])
            for k, v in tls_settings(run_dir / "certs", "monitor", keys_robot=keys.robot).items():
                conf.insert_json5(k, json.dumps(v))
        else:
            conf = make_config(connect=[hal_endpoint])
        session = zenoh.open(conf)
        shutil.copyfile(layout_path(), run_dir / "foxglove_layout.json")
        metadata = {"scenario": args.scenario, "camera": camera_mode, "backend": args.backend, "start": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime())}
        if args.backend == "can":
            metadata["can"] = f"{args.can_protocol} at {args.can_rate:g} Hz on {programs[0].url}"
        live = LiveSession(
            session, keys, RobotModel.load("ur5e"), default_intrinsics("ur5e"), desired,
            mcap_path=run_dir / "messages.mcap", ws_port=args.viz_port if args.viz else None,
            log_paths={p.name: p.log_path for p in programs}, image_rate_hz=args.image_rate, metadata=metadata, allow_overwrite=True,
        )  # fmt: skip
    except BaseException:
        if session is not None:
            session.close()
        raise
    from hal.runtime.discovery import DiscoveryError, announce

    viz = f"ws://127.0.0.1:{live.ws_port}" if live.ws_port is not None else ""
    try:
        announced.append(announce(keys.robot, hal_endpoint, run_dir, desired=run_dir / "desired.json", viz=viz, tls=run_dir / "certs" if args.tls else None))
        found = "vservo status and vservo viz find it with no flags"
    except (DiscoveryError, OSError) as exc:
        found = f"not announced for discovery ({exc}): vservo status --robot {keys.robot} --connect {hal_endpoint}"
    say(f"robot {keys.robot!r}, the HAL on {hal_endpoint}: {found}")
    if live.ws_port is not None:
        say(f"live view: ws://127.0.0.1:{live.ws_port} (Foxglove: Open connection → Foxglove WebSocket; layout: {run_dir / 'foxglove_layout.json'})")
    return session, live


#: how long a CAN-mode program may take to come up (a loaded 2-core machine, MuJoCo import) [s]
CAN_STARTUP_TIMEOUT_S = 60.0


class DemoStartupError(RuntimeError):
    """A program of the demo did not come up: ``program`` (its name), ``reason``, ``log_tail``."""

    def __init__(self, program: str, reason: str, log_tail: str) -> None:
        self.program, self.reason, self.log_tail = program, reason, log_tail
        super().__init__(f"{program}: {reason}")


def _wait_for_log_line(program, prefix: str, timeout_s: float, stop: Interrupts) -> str | None:
    """The first line of ``program``'s log that starts with ``prefix``; None if ``stop`` was
    set first; :class:`DemoStartupError` if the program exits or ``timeout_s`` [s] passes."""
    deadline = time.monotonic() + timeout_s
    while not stop:
        try:
            text = program.log_path.read_text(errors="replace")
        except OSError:
            text = ""
        for line in text.splitlines():
            if line.startswith(prefix):
                return line
        if not program.alive():
            raise DemoStartupError(program.name, f"exited with code {program.proc.returncode} before it was ready", program.log_tail(15))
        if time.monotonic() > deadline:
            raise DemoStartupError(program.name, f"not ready within {timeout_s:.0f} s (no {prefix!r} line)", program.log_tail(15))
        stop.event.wait(0.1)
    return None


def _start_can_world(args, run_dir: Path, camera_mode: str, q_start, hal_endpoint: str, common: list, tls: list, env: dict,
                     programs: list, stop: Interrupts, say, scene_args: list = ()) -> bool:
    """``--backend can``: start ``vservo can-bus`` (``programs[0]``, its ``url`` set) and
    ``vservo emulate-arm`` (the drives on MuJoCo joints at ``q_start``, publishing the camera
    over Zenoh to the HAL's endpoint; ``scene_args`` its ``--scene``), each waited for until ready, so that the HAL's
    bring-up finds the drives; False when ``stop`` was set meanwhile."""
    from hal.runtime.processes import Program, free_tcp_port

    port = args.can_port or free_tcp_port()
    bus = Program("can-bus", ["can-bus", "--host", "127.0.0.1", "--port", str(port)], run_dir)
    programs.append(bus)
    line = _wait_for_log_line(bus, "# vservo can-bus:", CAN_STARTUP_TIMEOUT_S, stop)
    if line is None:
        return False
    bus.url = f"ws://127.0.0.1:{port}/"
    emulator = Program("emulate-arm", [
        "emulate-arm", "--can-protocol", args.can_protocol, "--can-interface", "remote", "--can-channel", bus.url,
        "--rate", str(args.can_rate), "--q-start", *map(str, q_start), *scene_args, "--status", "5",
        "--camera", camera_mode, "--connect", hal_endpoint, *common, *tls,
    ], run_dir, env)  # fmt: skip
    programs.append(emulator)
    if _wait_for_log_line(emulator, "# emulated", CAN_STARTUP_TIMEOUT_S, stop) is None:
        return False
    say(f"CAN: {args.can_protocol} drives emulated on {bus.url} ({camera_mode} camera from the emulator), driver at {args.can_rate:g} Hz")
    return True


def hal_latch(status) -> str | None:
    """Why the HAL of ``status`` (its latest :class:`hal.messages.HalStatus`, None: none yet)
    stopped for good, or None while it has not: a latched stop (an arm fault, a bad command,
    too many transient stops) or a faulted arm holds until an explicit re-arm, which the
    demo's controller never sends."""
    if status is None or not (status.latched or status.lifecycle == "faulted"):
        return None
    return f"the HAL latched a stop: {status.last_stop or status.stop_reason or f'arm {status.lifecycle}'}"


def _supervise(args, programs: list, live, summary: dict, stop: Interrupts, say) -> None:
    """Watch the run until convergence, an early exit, a stop the HAL latched (it would hold
    until the timeout), the timeout or a signal; show progress."""
    recorder = live.recorder
    tty = sys.stdout.isatty() and not args.json
    t_run = time.monotonic()
    below_since = below_since_run = None
    last_print = last_logs = 0.0
    try:
        while not stop:
            now = time.monotonic()
            dead = [p.name for p in programs if not p.alive()]
            if dead:
                if not stop.event.wait(0.3):  # Ctrl-C reaches the programs too: not an early exit
                    summary["failure"] = f"program(s) exited early: {', '.join(dead)}"
                break
            if now - t_run > args.timeout:
                summary["failure"] = f"no convergence within {args.timeout:.0f} s"
                break
            latch = hal_latch(recorder.hal_status)
            if latch is not None:  # nothing moves again without an explicit re-arm: waiting is pointless
                summary["failure"] = latch
                say(f"vservo demo: {latch}")
                break
            status = recorder.latest_status()
            if status is not None and status.mode == "converged" and 0 <= status.feature_error < args.tolerance:
                if below_since is None:
                    below_since, below_since_run = now, time.time() - recorder.t0
                if now - below_since >= 0.5:
                    summary["converged"] = True
                    summary["converged_at_s"] = round(below_since_run, 2)  # the recording's clock, as the figures
                    break
            else:
                below_since = None
            if now - last_logs >= 0.25:
                last_logs = now
                live.poll_logs()
            if now - last_print >= (0.2 if tty else 1.0):
                last_print = now
                line = _progress_line(time.time() - recorder.t0, status)  # the recording's clock
                if tty:
                    print("\r" + line[:150].ljust(150), end="", flush=True)
                else:
                    say(line)
            stop.event.wait(0.05)
    finally:
        if tty:
            print()


def _collect(live, summary: dict, cell: str = "ur5e", q_goal=None) -> None:
    """Events (every one seen, from every status), the final error, and how far the simulated
    camera ended from the taught pose (``pose_error_m``, ``pose_error_rad``: the ``cell``'s
    true camera at the last joint state against at ``q_goal``) into the summary."""
    from hal.robot import RobotModel
    from sim.experiments.trace import pose_error

    status = live.recorder.latest_status()
    with live.recorder.lock:
        statuses = list(live.recorder.statuses)
    summary["events"] = events_on_the_recording_clock(live.view.events, statuses)
    summary["final_error"] = None if status is None or status.feature_error < 0 else float(status.feature_error)
    with live.recorder.lock:
        last = live.recorder.joint_states[-1] if live.recorder.joint_states else None
    if last is not None and q_goal is not None:
        truth = RobotModel.load(cell)
        dp, dr = pose_error(truth.camera_pose(np.asarray(last[1], dtype=float)), truth.camera_pose(np.asarray(q_goal, dtype=float)))
        summary["pose_error_m"], summary["pose_error_rad"] = dp, dr


def _finish(args, summary: dict, live, desired, camera_mode, run_dir: Path, t_start: float, programs: list, say) -> None:
    """Recording facts, figures, ``summary.json`` and the printed summary; never raises for a
    figure (a figure must not turn a converged run into a failure)."""
    summary["duration_s"] = round(time.monotonic() - t_start, 2)
    summary["camera"] = camera_mode
    summary["backend"] = args.backend
    mcap = run_dir / "messages.mcap"
    if live is not None:
        counts = {t: n for t, n in live.view.counts.items() if n}
        summary["recording"] = {"path": str(mcap), "bytes": mcap.stat().st_size if mcap.exists() else 0, "messages": sum(counts.values()), "channels": counts}
        summary["mcap_messages"] = sum(counts.values())
        if live.recorder is not None and (live.recorder.undecodable or live.recorder.view_errors):
            summary["recording"]["undecodable"] = live.recorder.undecodable
            summary["recording"]["view_errors"] = live.recorder.view_errors
            summary["recording"]["last_view_error"] = live.recorder.last_view_error
    from sim.experiments.foxglove_view import event_time

    figures: list[str] = []
    if live is not None and desired is not None and not args.no_figures:
        from hal.robot import RobotModel

        try:
            drawn = draw_figures(live.recorder, RobotModel.load("ur5e"), desired.s_star, summary["events"], summary, run_dir)
            figures = [str(f) for f in drawn if Path(f).is_file()]
        except Exception as exc:  # noqa: BLE001 - reported in the summary, never fatal
            summary["figures_error"] = f"{type(exc).__name__}: {exc}"
    summary["figures"] = figures
    summary_path = run_dir / "summary.json"
    summary_path.write_text(json.dumps(summary, indent=2) + "\n")
    if args.json:
        print(json.dumps(summary, indent=2), flush=True)
    else:
        if summary.get("interrupted"):
            verdict = f"INTERRUPTED ({summary['interrupted']})"
        else:
            verdict = f"CONVERGED at {summary['converged_at_s']:.1f} s" if summary["converged"] else "FAILED"
            if summary.get("failure"):
                verdict += f" ({summary['failure']})"
        print(f"{verdict}: final ‖s−s*‖ = {summary['final_error']}, {len(summary['events'])} event(s), "
              f"{summary['duration_s']} s in all with start-up and shutdown (times: the recording's clock, as the figures)")
        for e in summary["events"]:
            at = f"{e['run_time_s']:6.2f} s" if "run_time_s" in e else "     - s"
            print(f"  t={at}  {e['kind']:<8} {e.get('task') or '-':<12} {e.get('reason', '')} (controller clock {event_time(e):.2f} s)")
        if summary.get("figures_error"):
            print(f"figures not drawn: {summary['figures_error']}")
        print(f"run directory: {summary['run_dir']} ({', '.join(_files_left(run_dir))})")
        if not (summary["converged"] and summary["clean_stop"]) and not summary.get("interrupted"):
            for p in programs:
                print(f"--- {p.name}.log (tail)\n{p.log_tail(8)}")
    if args.json and summary.get("interrupted"):
        say(f"interrupted by {summary['interrupted']}: left {', '.join(_files_left(run_dir))} in {summary['run_dir']}")
