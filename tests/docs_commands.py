"""The ``vservo`` commands that README.md and docs/*.md show (issue 27), for the tests that
parse them (tests/test_docs_commands.py) and run them (tests/test_docs_run.py).

Each command line of a code block (and each inline one in backticks) that starts with
``vservo``; placeholders the docs write for the reader's own values (``<host>``, ``…``,
``...``, ``a|b`` alternatives) leave a command out.
"""

from __future__ import annotations

import re
import shlex
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
DOCS = [ROOT / "README.md", *sorted((ROOT / "docs").glob("*.md"))]
_FENCE = re.compile(r"^```")
#: what stands for a run directory's time stamp (``runs/demo-…``) in the argv
RUN_STAMP = "20261217-000000"
_INLINE = re.compile(r"`(vservo [^`]+)`")
#: words the docs use for the reader's own values: a command holding one is not parsed
_PLACEHOLDER = re.compile(r"<[^>]*>|…|\.\.\.|\||\[|\]|\bGROUP\b|\bRUN_DIR\b|\bDIR\b|\bFILE\b|\bNAME\b|\bOLD\b|\bNEW\b|COMMAND")


def command_lines(path: Path) -> list[tuple[int, str, bool]]:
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


def words(command: str) -> list[str] | None:
    """The argv after ``vservo`` (comment, ``&`` and pipes cut), None when a placeholder."""
    command = re.split(r"\s+#\s", command, maxsplit=1)[0]
    command = re.split(r"\s+(?:&&|;|&)\s*|\s+&$", command, maxsplit=1)[0].strip()
    command = re.sub(r"(?<=/demo-)…", RUN_STAMP, command)  # a run directory's time stamp
    if _PLACEHOLDER.search(command):
        return None
    try:
        words = shlex.split(command)
    except ValueError:
        return None
    return words[1:]
