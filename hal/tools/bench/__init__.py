"""Benchmark harness: ``vservo bench [GROUP ...] [--json] [--output FILE] [--check]``.

Each group is a function ``run(quick: bool) -> dict`` in a module of this package
(``control``, ``vision``, ``sim``, ``can``, ``zenoh``, ``latency``, ``stop``); it returns plain JSON-able data.  Timings are reported as medians and
99th percentiles, and comparisons are made side by side in the same run: these
machines are shared and noisy, so a single wall-clock figure means little.

A group may state targets (:func:`table_rows`); plain ``vservo bench`` reports how each
measurement stands against its target and exits 0; ``--check`` also exits 1 when one misses
it (a gate for CI or a deployment check).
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
    "latency": "hal.tools.bench.latency:run",
    "stop": "hal.tools.bench.stop:run",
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


def time_calls(fn: Callable[[], object], n: int, warmup: int = 100, idle_s: float = 0.0) -> np.ndarray:
    """Call ``fn`` ``warmup + n`` times and return the last ``n`` durations [s].  ``idle_s``
    [s]: sleep that long before each timed call (not timed), as a program does between its
    inputs: the call then finds cold caches."""
    for _ in range(warmup):
        fn()
    out = np.empty(n)
    clock, sleep = time.perf_counter, time.sleep
    for i in range(n):
        if idle_s > 0:
            sleep(idle_s)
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


def group_name(text: str) -> str:
    """A benchmark group of :data:`GROUPS` (argparse type)."""
    if text not in GROUPS:
        raise argparse.ArgumentTypeError(f"unknown group {text!r}; known: {', '.join(GROUPS)}")
    return text


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument(
        "groups",
        nargs="*",
        type=group_name,
        metavar="GROUP",
        help=f"benchmark groups to run (default: all of {', '.join(GROUPS) or 'none yet'})",
    )
    parser.add_argument("--json", action="store_true", help="print the report as JSON")
    parser.add_argument("--output", "-o", type=Path, help="also write the JSON report to this file (its folder must exist)")
    parser.add_argument("--quick", action="store_true", help="fewer iterations (a smoke run, not figures to quote)")
    parser.add_argument("--check", action="store_true", help="exit 1 when a measurement misses its target (plain bench only reports)")


def run_groups(names: Sequence[str], quick: bool = False) -> dict:
    unknown = [n for n in names if n not in GROUPS]
    if unknown:
        raise ValueError(f"unknown benchmark group(s) {unknown}; known: {sorted(GROUPS)}")
    report: dict = {"machine": machine_info(), "groups": {}}
    for name in names:
        module_name, func_name = GROUPS[name].split(":")
        func = getattr(importlib.import_module(module_name), func_name)
        t0 = time.perf_counter()
        report["groups"][name] = func(quick=quick)
        report["groups"][name]["wall_s"] = round(time.perf_counter() - t0, 3)
    return report


def table_rows(report: dict) -> list[tuple[str, str, float, float | None, float | None, bool | None]]:
    """The report as rows (group, measurement, median, p99, target, pass).

    A measurement is a timing summary (a dict with ``median_us``, see :func:`timing_summary`;
    median and p99 in [µs]) or a number in a ``ratios`` dict (median = the value, no p99).
    Its name is the dotted path of keys inside the group.  A group states its targets as
    ``"targets": {measurement: upper bound}`` (on the median, or on the value of a ratio);
    ``pass`` is None for a measurement without a target."""
    rows = []
    for group, data in report.get("groups", {}).items():
        targets = data.get("targets", {}) if isinstance(data, dict) else {}

        def walk(d: dict, prefix: str, in_ratios: bool = False) -> None:
            for key, value in d.items():
                path = f"{prefix}{key}"
                if key == "targets" and not prefix:
                    continue
                if isinstance(value, dict) and "median_us" in value:
                    rows.append(_row(group, path, value["median_us"], value.get("p99_us"), targets.get(path)))
                elif isinstance(value, dict):
                    walk(value, path + ".", in_ratios=key == "ratios")
                elif in_ratios and isinstance(value, (int, float)) and not isinstance(value, bool):
                    rows.append(_row(group, path, float(value), None, targets.get(path)))

        walk(data, "")
    return rows


def _row(group, name, median, p99, target):
    target = None if not isinstance(target, (int, float)) or isinstance(target, bool) else float(target)
    passed = None if target is None else bool(median <= target)
    return group, name, float(median), None if p99 is None else float(p99), target, passed


def format_table(report: dict) -> str:
    """The report as a plain-text table: group, measurement, median, p99, target, pass."""

    def num(v: float | None) -> str:
        return "-" if v is None else f"{v:.4g}"

    header = ("group", "measurement", "median", "p99", "target", "pass")
    body = [
        (g, m, num(med), num(p99), num(tgt), "-" if ok is None else ("yes" if ok else "NO"))
        for g, m, med, p99, tgt, ok in table_rows(report)
    ]
    widths = [max(len(r[i]) for r in [header, *body]) for i in range(len(header))]
    line = lambda r: "  ".join(c.ljust(w) if i < 2 else c.rjust(w) for i, (c, w) in enumerate(zip(r, widths)))  # noqa: E731
    machine = report.get("machine", {})
    lines = [
        f"vservo bench on {machine.get('machine', '?')}, {machine.get('cpus', '?')} CPUs, Python "
        f"{machine.get('python', '?')}, {machine.get('time', '')}; timings in µs, ratios plain",
        line(header),
        line(tuple("-" * w for w in widths)),
        *(line(r) for r in body),
    ]
    failed = missed_targets(report)
    lines.append(f"{len(body)} measurements; " + (f"{len(failed)} over target: {', '.join(failed)}" if failed else "all within their targets"))
    return "\n".join(lines)


def missed_targets(report: dict) -> list[str]:
    """``group.measurement`` of every measurement over its target (:func:`table_rows`)."""
    return [f"{g}.{m}" for g, m, *_rest, ok in table_rows(report) if ok is False]


def run(args: argparse.Namespace) -> int:
    """0 measured (with ``--check``: and every target met), 1 a target missed under
    ``--check`` or an output that cannot be written, 2 a usage mistake (argparse)."""
    from hal.runtime.cli_args import output_file

    names = args.groups or list(GROUPS)
    if not names:
        print("vservo bench: no benchmark groups are installed", file=sys.stderr)
        return 1
    if args.output:
        output_file(args.output, "--output")  # before the measurements, not after them
    report = run_groups(names, quick=args.quick)
    text = json.dumps(report, indent=2)
    if args.output:
        args.output.write_text(text + "\n")
    if args.json:
        print(text)
    else:
        print(format_table(report))
    missed = missed_targets(report)
    if args.check and missed:
        print(f"vservo bench --check: {len(missed)} measurement(s) over target: {', '.join(missed)}", file=sys.stderr)
        return 1
    return 0
