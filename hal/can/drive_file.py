"""The CiA 402 drive file: each joint's scaling between joint units and drive counts, as data.

A real arm's drives count encoder ticks of the motor, behind a gearbox, mounted either way round,
with their zero wherever the encoder was when it was referenced.  The drive file says so, one entry
per joint in joint order; ``vservo hal --backend can --can-drives FILE`` and ``vservo emulate-arm
--can-drives FILE`` read it (so an emulated arm and its driver can share one)::

    {"format": "vservo-can-drives/1",
     "joints": [
       {"counts_per_rad": 166886.05, "gear_ratio": 100.0, "direction": 1, "offset_rad": 0.0},
       {"counts_per_rad": 166886.05, "gear_ratio": 100.0, "direction": -1, "offset_rad": -1.5708},
       ...]}

``counts_per_rad``: the drive's position units per rad of the motor (a 20-bit encoder per
revolution: 2^20 / 2π = 166886.05); ``gear_ratio``: motor rad per joint rad (> 0);
``direction``: 1 when a positive drive count moves the joint the model's positive way, -1
otherwise; ``offset_rad``: the joint position [rad] at which the drive reads 0 counts.  A
joint's drive position is ``direction * gear_ratio * counts_per_rad * (q - offset_rad)``
(:class:`hal.can.cia402.AxisScaling`).  Only ``counts_per_rad`` is required; the others default
to 1, 1 and 0.  ``note`` (free-form) may say where the values come from.
"""

from __future__ import annotations

import math
from pathlib import Path

from hal.can.cia402 import AxisScaling
from hal.errors import VservoError
from hal.files import read_json, write_json

DRIVE_FILE_FORMAT = "vservo-can-drives/1"
_JOINT_KEYS = {"counts_per_rad", "gear_ratio", "direction", "offset_rad"}


class DriveFileError(VservoError):
    """A drive file that cannot be used: ``reason``, ``path`` (the file, or None)."""

    def __init__(self, reason: str, path: str | None = None) -> None:
        self.reason = reason
        self.path = path
        super().__init__(f"{path}: {reason}" if path else reason)


def _number(entry: dict, key: str, joint: int, default: float | None, source: str) -> float:
    value = entry.get(key, default)
    if value is None:
        raise DriveFileError(f"joint {joint} lacks {key!r}", source)
    if isinstance(value, bool) or not isinstance(value, (int, float)):
        raise DriveFileError(f"joint {joint}: {key} must be a number, got {value!r}", source)
    return float(value)


def scalings_from_dict(data: object, source: str = "drive file") -> tuple[AxisScaling, ...]:
    """The per-joint scalings of a drive file's content (:class:`DriveFileError` if it is not one)."""
    if not isinstance(data, dict) or data.get("format") != DRIVE_FILE_FORMAT:
        raise DriveFileError(f"not a drive file (expected \"format\": \"{DRIVE_FILE_FORMAT}\")", source)
    joints = data.get("joints")
    if not isinstance(joints, list) or not joints:
        raise DriveFileError("\"joints\" must be a non-empty list, one entry per joint", source)
    out = []
    for i, entry in enumerate(joints):
        if not isinstance(entry, dict):
            raise DriveFileError(f"joint {i}: expected an object, got {entry!r}", source)
        unknown = sorted(set(entry) - _JOINT_KEYS - {"note"})
        if unknown:
            raise DriveFileError(f"joint {i}: unknown key(s) {unknown} (known: {sorted(_JOINT_KEYS)})", source)
        counts = _number(entry, "counts_per_rad", i, None, source)
        gear = _number(entry, "gear_ratio", i, 1.0, source)
        direction = _number(entry, "direction", i, 1, source)
        offset = _number(entry, "offset_rad", i, 0.0, source)
        for key, value in (("counts_per_rad", counts), ("gear_ratio", gear)):
            if not (math.isfinite(value) and value > 0):
                raise DriveFileError(f"joint {i}: {key} must be finite and > 0, got {entry[key]!r}", source)
        if not math.isfinite(offset):
            raise DriveFileError(f"joint {i}: offset_rad must be finite, got {entry['offset_rad']!r}", source)
        if direction not in (1.0, -1.0):
            raise DriveFileError(f"joint {i}: direction must be 1 or -1, got {entry['direction']!r}", source)
        out.append(AxisScaling(counts, gear, int(direction), offset))
    return tuple(out)


def scalings_to_dict(scalings, note: str = "") -> dict:
    """A drive file's content for ``scalings`` (one :class:`AxisScaling` per joint)."""
    data: dict = {"format": DRIVE_FILE_FORMAT}
    if note:
        data["note"] = note
    data["joints"] = [
        {"counts_per_rad": s.counts_per_unit, "gear_ratio": s.gear_ratio, "direction": s.direction, "offset_rad": s.offset}
        for s in scalings
    ]
    return data


def load_drive_file(path: str | Path, n_joints: int | None = None) -> tuple[AxisScaling, ...]:
    """The scalings of the drive file ``path``; with ``n_joints``, it must have that many joints."""
    scalings = scalings_from_dict(read_json(path, DriveFileError, "the drive file"), str(path))
    if n_joints is not None and len(scalings) != n_joints:
        raise DriveFileError(f"{len(scalings)} joint(s) in the file, the arm has {n_joints}", str(path))
    return scalings


def save_drive_file(path: str | Path, scalings, note: str = "") -> None:
    write_json(path, scalings_to_dict(scalings, note))


__all__ = ["DRIVE_FILE_FORMAT", "DriveFileError", "load_drive_file", "save_drive_file", "scalings_from_dict", "scalings_to_dict"]
