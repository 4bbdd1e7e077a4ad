"""Every ``vservo`` command of a code block in README.md and docs/*.md runs as written (issue 27).

The commands of one document run in document order in one temporary folder (a later command
may read what an earlier one wrote: ``goal.json``, ``board.json``, ``runs/demo-…``), with
``$XDG_RUNTIME_DIR`` there too, so that a demo's discovery file is found only by the
commands of its own document.

- A **batch** command (reproduce, bench, teach, calibrate, certs, status, replay, a demo
  without ``--viz``, ``vision --teach``) must exit 0 (or the status the doc gives it,
  :data:`EXPECTED_STATUS`) within its budget.
- A **server** (:func:`_is_server`: hal, vision, controller, camera, router, viz, can-bus,
  emulate-arm, can-monitor, ``replay --serve``, ``demo --viz``, and any command the doc ends
  with ``&``) counts as running when it is alive and has printed no error after
  :data:`SETTLE_S`; it keeps running while the next commands of its code block run ("each in
  its own terminal"), then it gets SIGINT (Ctrl-C: its process group) and must exit 0 (a demo
  130, the status of cli.md for an interrupted demo). :data:`STOP_BEFORE` names the lines
  before which the doc itself stops the servers.
- A command that needs hardware or another machine is skipped with its reason
  (:data:`SKIP_PATTERNS`, :data:`SKIP_LINES`); a long one is shortened only by options the
  docs give for that (:data:`SHORTENED`), appended to the doc's own words.

A failure names the document, the line, the command and its last lines of stderr.
"""

from __future__ import annotations

import bisect
import os
import re
import signal
import subprocess
import sys
import time
from dataclasses import dataclass, field
from pathlib import Path

import pytest
from docs_commands import DOCS, ROOT, RUN_STAMP, command_lines, words

pytestmark = [pytest.mark.docs, pytest.mark.slow]

#: a server counts as started when it is still alive after this long [s]
SETTLE_S = 4.0
#: a command the doc leaves running with ``&`` in one terminal before the next one, typed in
#: another (``vservo demo &`` then ``vservo status``), is given this long to start [s]
SETTLE_BACKGROUND_S = 10.0
#: a server must end this long after SIGINT [s]
STOP_S = 15.0
#: a batch command's budget [s], unless :data:`BUDGET_S` says otherwise
DEFAULT_BUDGET_S = 60.0
#: what a program prints when it fails (a server that says so has not started)
_ERROR = re.compile(r"Traceback \(most recent call last\)|: error: |\bERROR\b")

#: (pattern of the command, why it is not run here): hardware, or a network of machines
SKIP_PATTERNS: list[tuple[re.Pattern, str]] = [
    (re.compile(r"socketcan|\bcan0\b|\bvcan0\b"), "a SocketCAN interface (a CAN adapter, or vcan, which this machine has not)"),
    (re.compile(r"/dev/video|^vservo camera \d"), "a real camera"),
    (re.compile(r"--live\b"), "a live camera in front of a board (a real cell)"),
    (re.compile(r"\b(?:tcp|tls)/(?!127\.0\.0\.1:)"), "an endpoint on another machine or on every interface (tests stay on loopback)"),
]

#: (document, line) -> why it is not run: what it needs comes from a skipped command
SKIP_LINES: dict[tuple[str, int], str] = {
    ("docs/calibration.md", 34): "a folder of the reader's own photos of the board (shots/)",
    ("docs/can.md", 91): "the CAN demo to convergence, over this test's budget (90 s and more on 2 cores): "
                         "tests/test_can_hil_demo.py (hil) runs it, with --timeout 150 --json --no-figures --run-dir",
}

#: (document, section heading) -> why that section's commands are not run here
SKIP_SECTIONS: dict[tuple[str, str], str] = {
    ("docs/deploying.md", "## From a new cell to the first servo"): (
        "the cell guide: each step needs the arm, the camera and the files of the steps before; "
        "tests/test_deploying.py runs its simulated sequence in that order"
    ),
}


def _section_lines(doc: str, heading: str) -> range:
    """The line numbers (1-based) of ``heading``'s section in ``doc``, up to the next heading
    of the same level."""
    lines = (ROOT / doc).read_text().splitlines()
    start = lines.index(heading) + 1
    level = heading.split(" ", 1)[0] + " "
    end = next((i + 1 for i in range(start, len(lines)) if lines[i].startswith(level)), len(lines) + 1)
    return range(start, end)


SKIP_LINES[("docs/calibration.md", 37)] = "converts camera.yaml, which line 34 makes from the reader's photos"  # noqa: E501

#: (document, line) -> the exit status the document gives that command
EXPECTED_STATUS: dict[tuple[str, int], int] = {
    ("docs/deploying.md", 130): 2,  # "refused: exit 2, says why"
}

#: (document, line) -> options appended to shorten a long command, each one the docs give
#: for that: ``--no-figures`` (reproduce, demo: "do not draw the figures"), a smaller
#: ``--sweep N`` (reproduction.md: "from N starts"), ``--quick`` (benchmarks.md)
SHORTENED: dict[tuple[str, int], list[str]] = {
    **{("docs/reproduction.md", n): ["--no-figures"] for n in (4, 5, 8, 12)},
    # the rendered camera renders every frame of eight runs (~100 s here): one robot
    # (--robot-model, "default all: both") and one variant (--variant, "run only this variant")
    ("docs/reproduction.md", 11): ["--no-figures", "--robot-model", "afma6", "--variant", "full"],
    **{("docs/reproduction.md", n): ["--no-figures", "--sweep", "2"] for n in (6, 7, 9, 10)},
    ("docs/arm.md", 93): ["--quick"],
    ("docs/recordings.md", 79): ["--no-figures"],
}

#: (document, line) -> the budget of that batch command [s], where the default is too short
BUDGET_S: dict[tuple[str, int], float] = {
    ("docs/recordings.md", 79): 120.0,  # a whole demo, to convergence
}

#: (document, line) before which the running servers are stopped, because the doc says so
STOP_BEFORE: dict[tuple[str, int], str] = {
    ("docs/distributed.md", 24): "# stop the HAL (Ctrl-C) and start it again",
    ("docs/recordings.md", 110): "# or: (another way to the live view, on the same port)",
    ("docs/recordings.md", 112): "# or: (another way to the live view, on the same port)",
}

#: the console command (not ``python -m``, which would put the folder on sys.path)
VSERVO = str(Path(sys.executable).with_name("vservo"))
#: files of the clone that the docs name by their path from its root, linked into the folder
CLONE_FILES = ["vision/samples"]

_SERVERS = {"hal", "vision", "controller", "camera", "router", "viz", "can-bus", "emulate-arm", "can-monitor"}


@dataclass
class Command:
    doc: str
    line: int
    block: int
    text: str
    argv: list[str]
    background: bool

    @property
    def key(self) -> tuple[str, int]:
        return (self.doc, self.line)

    def where(self) -> str:
        return f"{self.doc}:{self.line}: {self.text}"


def _commands(path: Path) -> list[Command]:
    """The commands of a document's code blocks, in order, each with its block's number."""
    fences = [n for n, line in enumerate(path.read_text().splitlines(), 1) if line.strip().startswith("```")]
    out = []
    for number, text, inline in command_lines(path):
        argv = words(text)
        if inline or not argv:
            continue
        command = re.split(r"\s+#\s", text, maxsplit=1)[0].strip()
        background = bool(re.search(r"\s&(\s|$)", command))
        out.append(Command(str(path.relative_to(ROOT)), number, bisect.bisect(fences, number), text, argv, background))
    return out


def _is_server(c: Command) -> bool:
    name = c.argv[0]
    if c.key in EXPECTED_STATUS:
        return False
    if c.background:
        return True
    if name == "vision" and "--teach" in c.argv:
        return False
    if name == "can-monitor" and "--duration" in c.argv:
        return False
    if name in ("replay",):
        return "--serve" in c.argv
    if name == "demo":
        return "--viz" in c.argv
    return name in _SERVERS


def _skip_reason(c: Command, certs_made: bool) -> str | None:
    if c.key in EXPECTED_STATUS:
        return None
    if c.key in SKIP_LINES:
        return SKIP_LINES[c.key]
    for pattern, reason in SKIP_PATTERNS:
        if pattern.search(" ".join(c.argv)):
            return reason
    if "--tls" in c.argv and not certs_made:
        return "--tls with certificates that `vservo certs` has not made earlier in this document"
    return None


SKIP_LINES.update({
    (doc, n): reason for (doc, heading), reason in SKIP_SECTIONS.items() for n in _section_lines(doc, heading)
    if (doc, n) in {c.key for c in _commands(ROOT / doc)}
})
DOC_COMMANDS = {str(p.relative_to(ROOT)): _commands(p) for p in DOCS}
DOC_COMMANDS = {doc: cs for doc, cs in DOC_COMMANDS.items() if cs}


@dataclass
class Running:
    command: Command
    process: subprocess.Popen
    stderr: Path


@dataclass
class DocRun:
    folder: Path
    env: dict
    failures: list[str] = field(default_factory=list)
    running: list[Running] = field(default_factory=list)
    durations: list[str] = field(default_factory=list)
    count: int = 0

    def argv(self, c: Command) -> list[str]:
        argv = [*c.argv, *SHORTENED.get(c.key, [])]
        if any(RUN_STAMP in a for a in argv):  # runs/demo-…: the run an earlier demo wrote
            runs = sorted((self.folder / "runs").glob("demo-*"))
            if not runs:
                return []
            argv = [a.replace(f"demo-{RUN_STAMP}", runs[-1].name) for a in argv]
        return [VSERVO, *argv]

    def fail(self, c: Command, what: str, stderr: Path | str) -> None:
        """A failure of ``c`` with the last lines of its stderr (of its stdout when stderr is
        empty: the demo prints its failure there)."""
        text = stderr.read_text(errors="replace") if isinstance(stderr, Path) else stderr
        if isinstance(stderr, Path) and not text.strip():
            text = stderr.with_suffix(".stdout").read_text(errors="replace")
        tail = "\n      ".join(text.strip().splitlines()[-6:])
        self.failures.append(f"{c.where()}\n    {what}\n      {tail}")

    def start(self, c: Command) -> None:
        self.count += 1
        argv = self.argv(c)
        if not argv:
            self.fail(c, "no run directory: no demo ran earlier in this document", "")
            return
        stderr = self.folder / f".line-{c.line}.stderr"
        with open(stderr, "wb") as err, open(stderr.with_suffix(".stdout"), "wb") as out:
            process = subprocess.Popen(argv, cwd=self.folder, env=self.env, stdin=subprocess.DEVNULL,
                                       stdout=out, stderr=err, start_new_session=True)
        if _is_server(c):
            settle = SETTLE_BACKGROUND_S if c.background else SETTLE_S
            time.sleep(settle)
            if process.poll() is not None:
                self.fail(c, f"a server, ended after {settle} s with status {process.returncode}", stderr)
            elif _ERROR.search(stderr.read_text(errors="replace")):
                self.fail(c, "a server, printed an error", stderr)
                _interrupt(process)
            else:
                self.running.append(Running(c, process, stderr))
            return
        budget = BUDGET_S.get(c.key, DEFAULT_BUDGET_S)
        expected = EXPECTED_STATUS.get(c.key, 0)
        started = time.monotonic()
        try:
            status = process.wait(timeout=budget)
            self.durations.append(f"{time.monotonic() - started:5.1f} s  {c.where()}")
        except subprocess.TimeoutExpired:
            _interrupt(process)
            self.fail(c, f"still running after its budget of {budget} s", stderr)
            return
        if status != expected:
            self.fail(c, f"exit status {status}, expected {expected}", stderr)

    def stop_servers(self) -> None:
        for r in reversed(self.running):
            expected = 130 if r.command.argv[0] == "demo" else 0
            status = _interrupt(r.process)
            if status is None:
                self.fail(r.command, f"a server, still alive {STOP_S} s after SIGINT (killed)", r.stderr)
            elif status != expected:
                self.fail(r.command, f"a server, exit status {status} after SIGINT, expected {expected}", r.stderr)
        self.running.clear()


def _interrupt(process: subprocess.Popen) -> int | None:
    """Ctrl-C to the process group; its status, or None when it had to be killed."""
    if process.poll() is not None:
        return process.returncode
    with _suppress_lookup():
        os.killpg(process.pid, signal.SIGINT)
    try:
        return process.wait(timeout=STOP_S)
    except subprocess.TimeoutExpired:
        with _suppress_lookup():
            os.killpg(process.pid, signal.SIGKILL)
        process.wait()
        return None


class _suppress_lookup:
    def __enter__(self):
        return self

    def __exit__(self, kind, value, tb):
        return kind is ProcessLookupError


def test_the_tables_name_commands_of_the_docs():
    """A skip, a shortening, a budget or a stop names a command that the docs show."""
    shown = {c.key for cs in DOC_COMMANDS.values() for c in cs}
    for table in (SKIP_LINES, EXPECTED_STATUS, SHORTENED, BUDGET_S, STOP_BEFORE):
        assert set(table) <= shown, set(table) - shown
    assert sum(len(cs) for cs in DOC_COMMANDS.values()) > 60


@pytest.mark.parametrize("doc", sorted(DOC_COMMANDS))
def test_the_commands_of_a_document_run_as_written(doc, tmp_path):
    runtime = tmp_path / ".runtime"
    runtime.mkdir(mode=0o700)
    env = {**os.environ, "MUJOCO_GL": os.environ.get("MUJOCO_GL", "egl"), "XDG_RUNTIME_DIR": str(runtime),
           "PYTHONUNBUFFERED": "1"}
    for name in CLONE_FILES:
        (tmp_path / name).parent.mkdir(parents=True, exist_ok=True)
        (tmp_path / name).symlink_to(ROOT / name)
    run = DocRun(tmp_path, env)
    skipped, certs_made, block = [], False, None
    try:
        for c in DOC_COMMANDS[doc]:
            if c.block != block or c.key in STOP_BEFORE:
                run.stop_servers()
                block = c.block
            reason = _skip_reason(c, certs_made)
            if reason:
                skipped.append(f"{c.where()}: {reason}")
                continue
            failures = len(run.failures)
            run.start(c)
            certs_made |= c.argv[0] == "certs" and len(run.failures) == failures
    finally:
        run.stop_servers()
    print(f"{doc}: {run.count} run, {len(skipped)} skipped:\n  " + "\n  ".join([*skipped, *run.durations]))
    if run.failures:
        pytest.fail(f"{len(run.failures)} of {run.count} commands of {doc} failed:\n" + "\n".join(run.failures), pytrace=False)
    if not run.count:
        pytest.skip(f"{doc}: every command needs hardware or another machine: " + "; ".join(skipped))
