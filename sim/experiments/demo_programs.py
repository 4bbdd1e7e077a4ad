"""The demo's programs and its view of them: ``vservo hal`` (the sim backend, the MuJoCo
arm at the start pose, or with ``--backend can`` the CAN backend after the CAN chain of
:mod:`sim.experiments.demo_can`), ``vservo vision`` and ``vservo controller --request-arm``,
each in its own process (:class:`hal.runtime.processes.Program`), peers on
``tcp/127.0.0.1`` (``tls/`` with ``--tls``: certificates made in the run directory) with
multicast scouting off; then the demo's own Zenoh session, the recording into
``messages.mcap`` (and the live view with ``--viz``) and the discovery file that lets
``vservo status`` and ``vservo viz`` find the run with no flags.
"""

from __future__ import annotations

import json
import shutil
import time
from pathlib import Path
from typing import TYPE_CHECKING

from hal.runtime.keys import Keys
from sim.experiments.demo_can import can_description, can_hal_argv, start_can_chain

if TYPE_CHECKING:
    from sim.experiments.demo import Interrupts


def start_programs(args, run_dir: Path, camera_mode: str, q_start, desired, programs: list, stop: Interrupts, say, announced: list, scene=None):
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
    bus_url = None
    if args.backend == "can":
        bus_url = start_can_chain(args, run_dir, camera_mode, q_start, hal_endpoint, common, tls_args["camera"], env, programs, stop, say, scene_args)
        if bus_url is None:
            return None, None
        hal_argv = can_hal_argv(args, bus_url, hal_endpoint, [*common, *tls_args["hal"]])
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
        if bus_url is not None:
            metadata["can"] = can_description(args, bus_url)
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
