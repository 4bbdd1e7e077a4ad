"""The options that several ``vservo`` programs share: one meaning each, their defaults.

``python -m hal.tools.flags`` prints the tables of docs/cli.md (made by it; a test checks
that the file holds them as printed): every option that two programs or more take (each
subcommand of ``vservo calibrate`` counting as a program), with
its one meaning (:data:`MEANINGS`) and its default in each program, read from the programs'
own parsers; where the defaults differ, the reason (:data:`DEFAULT_REASONS`); and the old
spellings that still work for one release (deprecated aliases, read from the parsers too).
"""

from __future__ import annotations

import argparse
import importlib
from collections import defaultdict

from hal.runtime.cli_args import _DeprecatedAlias

#: option -> its one meaning, whatever the program
MEANINGS: dict[str, str] = {
    "--robot": "the robot's name: every Zenoh key lives under `vservo/<robot>/`",
    "--robot-model": "the kinematic model: a `sim/models` name (`ur5e`, `afma6`), or an MJCF, URDF or camera mount file; never the Zenoh name",
    "--mode": "Zenoh mode: `peer`, or `client` of a router",
    "--connect": "a Zenoh endpoint to connect to, `<protocol>/<host>:<port>` (repeatable)",
    "--listen": "a Zenoh endpoint to listen on (repeatable)",
    "--config": "a Zenoh JSON5 configuration file (the options above override it)",
    "--tls": "mutual TLS with access control (programs: the certificates' folder; demo: made in the run directory)",
    "--identity": "the name of a certificate: the one to present (programs) or to issue (certs)",
    "--no-acl": "with `--tls`: authenticate, but apply no access rules",
    "--priority": "the scheduling priority of the threads that stand in for hardware (the emulated drives, the bus relay): `auto` (SCHED_FIFO, else nice -5, as permitted), `fifo`, `nice`, `none`",
    "--shm": "shared memory for images between the programs of one host: `auto`, `on`, `off`",
    "--insecure": "allow listening on a non-loopback address without TLS",
    "--acl-allow-takeover": "with `--tls`: the access rules let this identity send takeover requests",
    "--port": "the TCP port this program itself serves on (0: a free one)",
    "--host": "the address this program itself serves on",
    "--rate": "this program's loop rate [Hz]: control (hal, controller, demo), frames (camera), drive cycle (emulate-arm)",
    "--camera": "the simulated camera: `analytic` (the dots projected), `rendered` (MuJoCo's images), `auto`, `none`",
    "--camera-rate": "the simulated camera's frame rate [Hz]",
    "--image-encoding": "how the simulated camera's images travel: `raw`, `jpeg`, `png`",
    "--image-rate": "camera images recorded or served per second [Hz] (0: every one)",
    "--backend": "the arm behind the HAL: `sim` (MuJoCo) or `can`",
    "--can-interface": "python-can interface of the CAN bus (`socketcan`, `remote`, `virtual`, ...)",
    "--can-channel": "the CAN bus's channel (`can0`, `ws://127.0.0.1:54701/`, ...)",
    "--can-bitrate": "the CAN bus's bit rate [bit/s], where the interface sets one",
    "--can-protocol": "the drives' protocol: `cia402` or `piper` (can-monitor: also `auto`)",
    "--can-rate": "the CAN driver's cycle rate [Hz]",
    "--can-drives": "the CiA 402 drive file: each joint's counts per rad, gear ratio, direction and offset (docs/can-deploy.md)",
    "--q-start": "the simulated arm's initial joint positions [rad]",
    "--node-ids": "CiA 402 node ids in joint order",
    "--desired": "the goal: a desired-features JSON file (made by `vservo teach` or `vservo vision --teach`)",
    "--intrinsics": "the camera's intrinsics file: vservo JSON, ROS `camera_info` YAML or OpenCV calibration YAML",
    "--target": "the target file: the dots' positions on the target and their diameter (vision/target.py format)",
    "--scene": "the MuJoCo scene file of the model (default `sim/models/<model>_scene.xml`)",
    "--cell": "the cell: the simulated one, a robot model (`--robot-model`'s values), e.g. a camera mount file where the simulated camera really is; `doctor --cell`: check the running one",
    "--board": "the calibration board's definition file (written by `vservo calibrate board`)",
    "--charuco": "a ChArUco calibration board of NX x NY squares",
    "--chessboard": "a chessboard calibration board of NX x NY squares",
    "--square": "the calibration board's square side [m]",
    "--marker": "the ChArUco board's marker side [m]",
    "--dictionary": "the ChArUco board's ArUco dictionary",
    "--simulate": "run against the simulated arm and camera (offscreen rendering), the truth known",
    "--live": "run against the live programs over Zenoh (`vservo camera`, `vservo hal`)",
    "--noise": "`--simulate`: Gaussian image noise [grey levels]",
    "--seed": "the seed of what is drawn at random",
    "--size": "the image size WIDTHxHEIGHT [px]",
    "--timeout": "give up after this long without what is waited for [s]",
    "--format": "the format of the intrinsics file written: `vservo`, `opencv`, `ros` (default by its suffix)",
    "--depth-mode": "the dots' depths: `pnp` (the target's pose) or `prior` (one a-priori depth)",
    "--gain": "the task gain λ [1/s]",
    "--variant": "the controller: `classical`, `stack`, `stack+gradient`, `full`",
    "--duration": "stop after this long [s]",
    "--run-dir": "the folder a run writes (made if missing; its parent must exist)",
    "--output": "the file (certs: the folder) to write; its folder must exist",
    "--json": "print the result as JSON",
    "--no-figures": "draw no figures",
    "--loop": "start again at the end (an image folder, a recording)",
    "--nice": "the niceness asked for at start (-20..19)",
    "--verbose": "debug logs",
    "--check": "check instead of only reporting, exit 1 on a finding (replay: a message that does not decode; bench: a target missed)",
}

#: option -> why its default differs between programs
DEFAULT_REASONS: dict[str, str] = {
    "--robot": "the demo runs as `demo` so that it never shares keys with a robot of the default name, `arm`; "
    "`status` and `viz` with no `--robot` and no endpoint find a running demo (none: `arm`)",
    "--robot-model": "`reproduce` runs both of the paper's scenarios unless told one",
    "--timeout": "the demo gives up on its whole run after 90 s (it converges in about 30 s); "
    "calibration waits up to 120 s for frames, the HAL or the user's next station; `doctor --cell` 10 s for the HAL's and vision's messages of a running cell",
    "--cell": "the demo always simulates a cell (the UR5e); `calibrate hand-eye` only with `--simulate`, by default the `--robot-model`; `doctor` takes it as a switch (off: this machine's checks)",
    "--rate": "each program's own loop: control at 100 Hz, camera frames at 30 Hz, CAN drives at 250 Hz",
    "--camera": "`emulate-arm` is a drive emulator first: it publishes a camera only when asked",
    "--camera-rate": "`reproduce` renders at 25 Hz, the rate of the paper's camera; the live programs at 30 Hz",
    "--can-rate": "the demo runs its CAN driver at the control rate (100 Hz), six programs sharing the machine; "
    "a HAL on a real bus runs it at 250 Hz",
    "--can-protocol": "`can-monitor` decodes any traffic, so it guesses the protocol from the frames",
    "--can-interface": "`hal` defaults to a real bus (socketcan), `can-bus` serves a virtual one, the others read python-can's configuration",
    "--can-channel": "likewise: `can0` for `hal`, python-can's configuration for the others",
    "--gain": "the demo converges in about 30 s at λ = 1; the controller's default is the stack controller's own λ = 0.5",
    "--variant": "`reproduce` runs every variant unless told some",
    "--duration": "0 (viz) and none mean the same: until Ctrl-C",
    "--port": "each program's own service: the live view 8765 (Foxglove's default), the CAN bus 54701",
    "--tls": "the demo makes its own certificates (a switch); the programs take the folder of `vservo certs`",
    "--output": "`certs` writes a folder, by default ./vservo-certs",
}


def _parsers() -> dict[str, argparse.ArgumentParser]:
    from hal.tools.cli import SUBCOMMANDS

    out = {}
    for name, (module_name, _help) in SUBCOMMANDS.items():
        parser = argparse.ArgumentParser(prog=f"vservo {name}")
        importlib.import_module(module_name).add_arguments(parser)
        out[name] = parser
        for action in parser._actions:  # a program of subcommands (calibrate): each is a program here
            if isinstance(action, argparse._SubParsersAction):
                del out[name]
                out.update({f"{name} {what}": sub for what, sub in action.choices.items()})
    return out


def _default(action: argparse.Action) -> str:
    value = action.default
    if action.nargs == 0 and value is False:
        return "off"
    if value is None or value == []:
        return "none"
    if isinstance(value, list):
        return ",".join(str(v) for v in value)
    if isinstance(value, float) and value.is_integer():
        return str(int(value))
    return str(value)


def shared_options() -> tuple[dict[str, dict[str, str]], dict[str, dict[str, str]]]:
    """(option -> program -> default) of the options two programs or more take, and
    (old spelling -> program -> new spelling) of the deprecated aliases."""
    options: dict[str, dict[str, str]] = defaultdict(dict)
    aliases: dict[str, dict[str, str]] = defaultdict(dict)
    for program, parser in _parsers().items():
        for action in parser._actions:
            for option in action.option_strings:
                if not option.startswith("--") or option == "--help":
                    continue
                if isinstance(action, _DeprecatedAlias):
                    aliases[option][program] = action.target.option_strings[0]
                else:
                    options[option][program] = _default(action)
    shared = {o: d for o, d in options.items() if len(d) > 1}
    return dict(sorted(shared.items())), dict(sorted(aliases.items()))


def _defaults_cell(by_program: dict[str, str]) -> str:
    groups: dict[str, list[str]] = defaultdict(list)
    for program, default in by_program.items():
        groups[default].append(program)
    if len(groups) == 1:
        return f"`{next(iter(groups))}`"
    return "; ".join(f"`{d}` ({', '.join(sorted(ps))})" for d, ps in sorted(groups.items(), key=lambda kv: -len(kv[1])))


def tables() -> str:
    """The two Markdown tables of docs/cli.md."""
    shared, aliases = shared_options()
    lines = ["| option | meaning | default | programs | why the defaults differ |", "|---|---|---|---|---|"]
    for option, by_program in shared.items():
        differ = len(set(by_program.values())) > 1
        lines.append(f"| `{option}` | {MEANINGS.get(option, '?')} | {_defaults_cell(by_program)} | {', '.join(sorted(by_program))} | "
                     f"{DEFAULT_REASONS.get(option, '?') if differ else ''} |")  # fmt: skip
    lines += ["", "| old spelling (deprecated) | now | in |", "|---|---|---|"]
    for old, by_program in aliases.items():
        by_new: dict[str, list[str]] = defaultdict(list)
        for program, new in by_program.items():
            by_new[new].append(program)
        for new, programs in sorted(by_new.items()):
            lines.append(f"| `{old}` | `{new}` | {', '.join(sorted(programs))} |")
    return "\n".join(lines) + "\n"


if __name__ == "__main__":  # pragma: no cover
    print(tables(), end="")
