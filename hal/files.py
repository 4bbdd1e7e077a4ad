"""Small JSON files (a board, a target, a camera mount, desired features...): read and written one
way; and why a path cannot be read as a file (:func:`file_problem`).

Pure standard library: the cores of every package may use it.
"""

from __future__ import annotations

import json
import os
import stat
from collections.abc import Callable
from pathlib import Path


def read_json(path: str | Path, error: Callable[[str], Exception], what: str = "") -> object:
    """The JSON value in ``path``; a file that cannot be read or parsed raises ``error(message)``
    (the caller's own exception, its message naming ``what`` and the file)."""
    try:
        return json.loads(Path(path).read_text())
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as exc:
        raise error(f"cannot read {what + ' ' if what else ''}{path}: {exc}") from None


def write_json(path: str | Path, data: object) -> None:
    """``data`` as indented JSON (a final newline) in ``path``."""
    Path(path).write_text(json.dumps(data, indent=2) + "\n")


def file_problem(path: str | Path) -> str:
    """Why ``path`` cannot be read as a file ("" when it can): it does not exist, is a
    folder, or is not a regular file (a FIFO, whose read would wait for a writer; a device)."""
    try:
        mode = os.stat(path).st_mode
    except FileNotFoundError:
        return "no such file"
    except OSError as exc:
        return exc.strerror or str(exc)
    if stat.S_ISDIR(mode):
        return "a folder, not a file"
    if not stat.S_ISREG(mode):
        return "not a regular file (a FIFO or a device)"
    if not os.access(path, os.R_OK):
        return "not readable (permission denied)"
    return ""
