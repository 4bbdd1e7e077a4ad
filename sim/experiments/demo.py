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

This module is the command line and the run: teaching the goal, the signals, watching the
programs to the end. The programs' start-up is :mod:`sim.experiments.demo_programs` (the
CAN chain's :mod:`sim.experiments.demo_can`), the summary, ``summary.json`` and the figures
:mod:`sim.experiments.demo_report`.
"""

from __future__ import annotations

import argparse
import os
import signal
import sys
import threading
import time
from pathlib import Path

import numpy as np

from sim.experiments.demo_can import DemoStartupError
from sim.experiments.demo_programs import start_programs
from sim.experiments.demo_report import collect, finish
from sim.experiments.scenario import DEMO_SCENARIOS

#: exit code of a run stopped by SIGINT or SIGTERM (the shell's code for Ctrl-C)
EXIT_INTERRUPTED = 130
#: after SIGINT, how long the programs get to stop by themselves (they got it too when it
#: came from a terminal) before the demo stops them [s]
SIGINT_GRACE_S = 5.0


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


def _choose_camera(requested: str, say) -> str | None:
    """The camera to use: rendered when asked or when "auto" finds offscreen GL; None if
    "rendered" was asked and cannot work."""
    if requested not in ("auto", "rendered"):
        return requested
    os.environ.setdefault("MUJOCO_GL", "egl")  # before sim.camera imports mujoco
    from sim.camera import camera_mode_report

    mode, reason = camera_mode_report(requested)
    if mode != "rendered":
        why = reason.removeprefix("fallback: ")
        if requested == "rendered":
            say(f"vservo demo: offscreen rendering unavailable ({why}); use --camera analytic")
            return None
        say(f"offscreen rendering unavailable ({why}): analytic camera")
    return mode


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
            session, live = start_programs(args, run_dir, camera_mode, q_start, desired, programs, stop, say, announced, scenario.scene)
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
                collect(live, summary, args.cell, DEMO_SCENARIOS[args.scenario].q_goal)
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
        finish(args, summary, live, desired, camera_mode, run_dir, t_start, programs, say)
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
