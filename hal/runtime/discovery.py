"""Where a running demo is: a discovery file in the user's runtime folder.

``vservo demo`` runs under its own robot name (``demo``) with its HAL on a free port; so
that ``vservo status`` and ``vservo viz`` find it with no flags, the demo writes, once its
HAL is up, ``<runtime>/vservo/demo-<pid>.json`` (:func:`announce`): the robot name, the
HAL's endpoint, the run directory, its ``desired.json``, the live view's address and, with
``--tls``, the certificates' folder; it removes the file when it ends (:func:`withdraw`).

``<runtime>`` is ``$XDG_RUNTIME_DIR`` (the per-user folder only its user can read, made by
systemd-logind), else ``/tmp/vservo-<uid>``, made mode 0700 and refused when another user
owns it. Nothing else is written there, and nothing is sent on the network: the file is
found on this machine only, by this user.

:func:`apply_discovery` is what a program calls after parsing: when the user gave neither
``--robot`` nor ``--connect`` nor ``--config`` nor ``--tls``, it points the program at the
newest running demo (a file whose process is gone is stale and removed); else it leaves
the options alone (``--robot`` unset: ``arm``), except that a ``--connect`` to a demo's
endpoint without ``--robot`` takes that demo's robot name.
"""

from __future__ import annotations

import json
import os
import stat
import sys
import time
from dataclasses import dataclass
from pathlib import Path

#: the robot name of a program given no ``--robot`` and finding no demo
DEFAULT_ROBOT = "arm"


class DiscoveryError(OSError):
    """The runtime folder cannot be used safely (``/tmp/vservo-<uid>`` owned by someone else)."""


def runtime_folder(*, create: bool = False) -> Path | None:
    """``<runtime>/vservo`` (module doc); None when it does not exist and ``create`` is false."""
    base = os.environ.get("XDG_RUNTIME_DIR")
    if base and Path(base).is_dir():
        folder = Path(base) / "vservo"
    else:
        folder = Path("/tmp") / f"vservo-{os.getuid()}"
    if not folder.exists():
        if not create:
            return None
        folder.mkdir(mode=0o700, parents=False, exist_ok=True)
    info = os.lstat(folder)
    if not stat.S_ISDIR(info.st_mode) or info.st_uid != os.getuid():
        raise DiscoveryError(f"{folder} is not a folder of this user: not used for discovery")
    return folder


@dataclass(frozen=True)
class DemoAnnouncement:
    """One running demo: its ``robot`` name, the HAL's ``endpoint``, its process ``pid``,
    ``run_dir``, ``desired`` (its desired.json), ``viz`` (the live view's ws:// address or
    ""), ``tls`` (the certificates' folder or None), ``started`` [s since the epoch]."""

    robot: str
    endpoint: str
    pid: int
    run_dir: Path
    desired: Path | None
    viz: str
    tls: Path | None
    started: float
    path: Path

    def describe(self) -> str:
        return f"the demo of pid {self.pid} (robot {self.robot!r} on {self.endpoint}, run directory {self.run_dir})"


def announce(robot: str, endpoint: str, run_dir: Path, *, desired: Path | None = None, viz: str = "", tls: Path | None = None) -> Path:
    """Write this process's discovery file (atomically); returns its path."""
    folder = runtime_folder(create=True)
    path = folder / f"demo-{os.getpid()}.json"
    record = {
        "robot": robot, "endpoint": endpoint, "pid": os.getpid(), "run_dir": str(Path(run_dir).resolve()),
        "desired": str(Path(desired).resolve()) if desired else None, "viz": viz,
        "tls": str(Path(tls).resolve()) if tls else None, "started": time.time(),
    }  # fmt: skip
    tmp = path.with_suffix(".tmp")
    tmp.write_text(json.dumps(record, indent=2) + "\n")
    tmp.replace(path)
    return path


def withdraw(path: Path | None) -> None:
    """Remove a discovery file (gone already: nothing to do)."""
    if path is not None:
        Path(path).unlink(missing_ok=True)


def _alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:  # someone else's process: not ours, but alive
        return True
    return True


def running_demos() -> list[DemoAnnouncement]:
    """The demos of this user still running, newest first; removes stale files."""
    try:
        folder = runtime_folder()
    except DiscoveryError:
        return []
    if folder is None:
        return []
    found = []
    for path in folder.glob("demo-*.json"):
        try:
            d = json.loads(path.read_text())
            demo = DemoAnnouncement(
                robot=str(d["robot"]), endpoint=str(d["endpoint"]), pid=int(d["pid"]), run_dir=Path(d["run_dir"]),
                desired=Path(d["desired"]) if d.get("desired") else None, viz=str(d.get("viz") or ""),
                tls=Path(d["tls"]) if d.get("tls") else None, started=float(d["started"]), path=path,
            )  # fmt: skip
        except (OSError, ValueError, KeyError, TypeError):
            continue  # half-written or foreign: not a demo
        if _alive(demo.pid):
            found.append(demo)
        else:
            withdraw(path)
    return sorted(found, key=lambda d: d.started, reverse=True)


def apply_discovery(args, program: str) -> DemoAnnouncement | None:
    """Point ``args`` (the options of :func:`hal.runtime.config.add_zenoh_arguments`,
    ``robot`` None when not given) at the newest running demo when the user named no robot
    and no endpoint (module doc); returns the demo used, or None. Says which on stderr."""
    explicit = args.connect or args.config is not None or getattr(args, "tls", None) is not None
    demos = running_demos() if args.robot is None else []
    if explicit:  # a --connect to a demo's endpoint takes its robot name
        demo = next((d for d in demos if d.endpoint in args.connect), None)
        args.robot = demo.robot if demo is not None else (args.robot or DEFAULT_ROBOT)
        return demo
    if not demos:
        args.robot = args.robot or DEFAULT_ROBOT
        return None
    demo = demos[0]
    args.robot = demo.robot
    args.connect = [demo.endpoint]
    if demo.tls is not None:
        args.tls = demo.tls
        args.identity = args.identity or "monitor"
    others = f"; {len(demos) - 1} other demo(s) running: --robot and --connect choose" if len(demos) > 1 else ""
    print(f"vservo {program}: found {demo.describe()}{others}", file=sys.stderr, flush=True)
    return demo
