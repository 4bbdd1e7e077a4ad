"""Every ``vservo`` command shown in README.md and docs/*.md parses as written (issue 27).

Each command line of a code block (and each inline one in backticks) that starts with
``vservo`` goes through the same parser as ``vservo COMMAND`` on the command line
(:data:`hal.tools.cli.SUBCOMMANDS`): an unknown option, a value of the wrong type or out of
range, a missing argument, or an old spelling (a deprecated alias, which warns) fails here.
Placeholders the docs write for the reader's own values (``<host>``, ``…``, ``...``,
``a|b`` alternatives) are left out, and only the parsing is run: the commands that need
hardware, a network or minutes of simulation are not started here (the programs' own runs
are tested in their test files; the bad invocations in tests/test_bad_invocations.py).
"""

from __future__ import annotations

import argparse
import contextlib
import importlib
import io
import re
import shlex
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
DOCS = [ROOT / "README.md", *sorted((ROOT / "docs").glob("*.md"))]
_FENCE = re.compile(r"^```")
_INLINE = re.compile(r"`(vservo [^`]+)`")
#: words the docs use for the reader's own values: a command holding one is not parsed
_PLACEHOLDER = re.compile(r"<[^>]*>|…|\.\.\.|\||\[|\]|\bGROUP\b|\bRUN_DIR\b|\bDIR\b|\bFILE\b|\bNAME\b|\bOLD\b|\bNEW\b|COMMAND")


def _command_lines(path: Path) -> list[tuple[int, str, bool]]:
    """(line number, command, whether inline) of every ``vservo ...`` in a code block or in
    inline code (where ``vservo camera`` may name the program, not run it)."""
    out, in_block = [], False
    lines = path.read_text().splitlines()
    for number, line in enumerate(lines, 1):
        if _FENCE.match(line.strip()):
            in_block = not in_block
            continue
        if in_block:
            text = re.sub(r"^\s*(\$|sudo|[A-Z_]+=\S+)\s+", "", line.strip())
            text = re.sub(r"^(?:[A-Z_]+=\S+\s+)+", "", text)
            if text.startswith("vservo "):
                out.append((number, text, False))
        else:
            out.extend((number, m.group(1), True) for m in _INLINE.finditer(line))
    return out


def _words(command: str) -> list[str] | None:
    """The argv after ``vservo`` (comment, ``&`` and pipes cut), None when a placeholder."""
    command = re.split(r"\s+#\s", command, maxsplit=1)[0]
    command = re.split(r"\s+(?:&&|;|&)\s*|\s+&$", command, maxsplit=1)[0].strip()
    command = re.sub(r"(?<=/demo-)…", "20261217-000000", command)  # a run directory's time stamp
    if _PLACEHOLDER.search(command):
        return None
    try:
        words = shlex.split(command)
    except ValueError:
        return None
    return words[1:]


def _cases() -> list:
    cases = []
    for path in DOCS:
        for number, command, inline in _command_lines(path):
            words = _words(command)
            if words:
                cases.append(pytest.param(words, inline, id=f"{path.relative_to(ROOT)}:{number}"))
    return cases


CASES = _cases()


def test_the_docs_show_commands_of_every_program():
    from hal.tools.cli import SUBCOMMANDS

    shown = {c.values[0][0] for c in CASES if not c.values[1]}
    assert len(CASES) > 60, len(CASES)
    assert {"demo", "status", "viz", "replay", "reproduce", "bench", "hal", "certs", "can-monitor"} <= shown, sorted(shown)
    assert shown <= set(SUBCOMMANDS) | {"--help"}, shown - set(SUBCOMMANDS)


#: what argparse says of an argument left out: an inline mention of a program (``vservo
#: camera``, ``vservo replay --serve``, ``vservo calibrate intrinsics``) names it and the
#: options it shows, not a whole command
_LEFT_OUT = re.compile(r"the following arguments are required|one of the arguments .* is required|expected one argument")


@pytest.mark.parametrize(("argv", "inline"), CASES)
def test_a_command_of_the_docs_parses_as_written(argv, inline):
    from hal.tools.cli import SUBCOMMANDS

    name, *rest = argv
    if name == "--help":
        return
    assert name in SUBCOMMANDS, f"vservo {name}: no such command"
    parser = argparse.ArgumentParser(prog=f"vservo {name}")
    importlib.import_module(SUBCOMMANDS[name][0]).add_arguments(parser)
    err = io.StringIO()
    with contextlib.redirect_stderr(err):
        try:
            parser.parse_args(rest)
        except SystemExit as exc:
            if exc.code not in (0, None) and not (inline and _LEFT_OUT.search(err.getvalue())):  # --help is fine
                pytest.fail(f"vservo {' '.join(argv)}: {err.getvalue().strip().splitlines()[-1:]}")
    assert "deprecated" not in err.getvalue(), f"vservo {' '.join(argv)}: {err.getvalue().strip()}"
