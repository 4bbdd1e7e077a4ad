"""The outcome of one check of ``vservo doctor`` (:mod:`hal.tools.doctor`: this machine;
:mod:`hal.tools.doctor_cell`: a cell's files and arm)."""

from __future__ import annotations

from dataclasses import dataclass


@dataclass(frozen=True)
class CheckResult:
    """Outcome of one check: ``ok``, what was found (``detail``), how to fix it (``fix``)."""

    name: str
    ok: bool
    detail: str
    fix: str = ""
    required: bool = True
