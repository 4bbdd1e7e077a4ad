"""Every ``vservo`` command shown in README.md and docs/*.md parses as written (issue 27).

Each command line of a code block (and each inline one in backticks) that starts with
``vservo`` goes through the same parser as ``vservo COMMAND`` on the command line
(:data:`hal.tools.cli.SUBCOMMANDS`): an unknown option, a value of the wrong type or out of
range, a missing argument, or an old spelling (a deprecated alias, which warns) fails here.
Placeholders the docs write for the reader's own values (``<host>``, ``…``, ``...``,
``a|b`` alternatives) are left out, and only the parsing is run here: the commands of the
code blocks are run as written in tests/test_docs_run.py (the ``docs`` layer); the bad
invocations are in tests/test_bad_invocations.py.
"""

from __future__ import annotations

import argparse
import contextlib
import importlib
import io
import re

import pytest
from docs_commands import DOCS, ROOT, command_lines, words


def _cases() -> list:
    cases = []
    for path in DOCS:
        for number, command, inline in command_lines(path):
            argv = words(command)
            if argv:
                cases.append(pytest.param(argv, inline, id=f"{path.relative_to(ROOT)}:{number}"))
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
