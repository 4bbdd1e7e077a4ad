"""Small JSON files (a board, a target, a camera mount, desired features...): read and written one way.

Pure standard library: the cores of every package may use it.
"""

from __future__ import annotations

import json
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
