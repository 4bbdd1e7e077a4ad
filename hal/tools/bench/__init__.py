"""Benchmark harness: ``vservo bench [GROUP ...] [--json] [--output FILE]``.

Each group is a function ``run(quick: bool) -> dict`` in the package it
measures; it returns plain JSON-able data.  Timings are reported as medians and
99th percentiles, and comparisons are made side by side in the same run: these
machines are shared and noisy, so a single wall-clock figure means little.
"""

from __future__ import annotations

import argparse
import importlib
import json
import platform
import sys
import time
from collections.abc import Callable, Sequence
from pathlib import Path

import numpy as np

#: group name -> "module:function".  A group is listed once it exists.
GROUPS: dict[str, str] = {
    "control": "hal.tools.bench.control:run",
    "vision": "hal.tools.bench.vision:run",
    "sim": "hal.tools.bench.sim:run",
    "can": "hal.tools.bench.can:run",
    "zenoh": "hal.tools.bench.zenoh:run",
}


def timing_summary(samples_s: Sequence[float] | np.ndarray) -> dict[str, float]:
    """Median, 99th percentile, mean and count of durations given in [s], reported in [µs]."""
    a = np.asarray(samples_s, dtype=float) * 1e6
    if a.size == 0:
        raise ValueError("timing_summary needs at least one sample")
    return {
        "median_us": float(np.median(a)),
        "p99_us": float(np.percentile(a, 99)),
        "mean_us": float(a.mean()),
        "n": int(a.size),
    }


def time_calls(fn: Callable[[], object], n: int, warmup: int = 100) -> np.ndarray:
    """Call ``fn`` ``warmup + n`` times and return the last ``n`` durations [s]."""
    for _ in range(warmup):
        fn()
    out = np.empty(n)
    clock = time.perf_counter
    for i in range(n):
        t0 = clock()
        fn()
        out[i] = clock() - t0
    return out


def machine_info() -> dict[str, str]:
    import os

    return {
        "python": platform.python_version(),
        "machine": platform.machine(),
        "cpus": str(os.cpu_count()),
        "time": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime()),
    }


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument(
        "groups",
        nargs="*",
        metavar="GROUP",
        help=f"benchmark groups to run (default: all of {', '.join(GROUPS) or 'none yet'})",
    )
    parser.add_argument("--json", action="store_true", help="print the report as JSON")
    parser.add_argument("--output", "-o", type=Path, help="also write the JSON report to this file")
    parser.add_argument("--quick", action="store_true", help="fewer iterations (a smoke run, not figures to quote)")


def run_groups(names: Sequence[str], quick: bool = False) -> dict:
    unknown = [n for n in names if n not in GROUPS]
    if unknown:
        raise SystemExit(f"vservo bench: unknown group(s) {unknown}; known: {sorted(GROUPS)}")
    report: dict = {"machine": machine_info(), "groups": {}}
    for name in names:
        module_name, func_name = GROUPS[name].split(":")
        func = getattr(importlib.import_module(module_name), func_name)
        t0 = time.perf_counter()
        report["groups"][name] = func(quick=quick)
        report["groups"][name]["wall_s"] = round(time.perf_counter() - t0, 3)
    return report


def _print_table(data, indent: int = 0) -> None:
    pad = "  " * indent
    for key, value in data.items():
        if isinstance(value, dict):
            print(f"{pad}{key}:")
            _print_table(value, indent + 1)
        elif isinstance(value, float):
            print(f"{pad}{key}: {value:.4g}")
        else:
            print(f"{pad}{key}: {value}")


def run(args: argparse.Namespace) -> int:
    names = args.groups or list(GROUPS)
    if not names:
        print("vservo bench: no benchmark groups are installed", file=sys.stderr)
        return 1
    report = run_groups(names, quick=args.quick)
    text = json.dumps(report, indent=2)
    if args.output:
        args.output.parent.mkdir(parents=True, exist_ok=True)
        args.output.write_text(text + "\n")
    if args.json:
        print(text)
    else:
        _print_table(report)
    return 0
