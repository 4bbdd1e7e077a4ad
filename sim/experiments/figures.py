"""Figures of ``vservo reproduce`` (matplotlib, Agg backend, PNG), like the paper's Fig. 5-8.

For each robot (files ``<robot>_<name>.png`` in the run directory):

- ``joints``: joint positions normalised to [0, 1] between their limits, one panel per
  variant, a vertical line at every stack event (push / remove / reinsert, labelled), the
  intervals where the target was lost (hold to resume events) shaded, the
  avoidance thresholds ρ and 1 - ρ dotted, and a cross where a joint reached its limit
  (the paper's Fig. 5-7);
- ``criteria``: the removal criteria of the full method over time: the combined score of
  each task (the paper's Fig. 8 plots the sum of C1 and C2), and C1 and C2 themselves, with
  the events (criteria exist only while the avoidance gradient is non-zero);
- ``errors``: |e| of the six features, log scale, one panel per variant;
- ``velocities``: the joint velocities of the full method, and a zoom of the law and of
  the velocity sent around each stack event (continuity at the events).
"""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path

import numpy as np

from sim.experiments.trace import TASK_NAMES

#: line colours per joint and per task, fixed so that the figures read alike
JOINT_COLOURS = ("tab:blue", "tab:orange", "tab:green", "tab:red", "tab:purple", "tab:brown")
TASK_COLOURS = {"centre": "tab:blue", "alpha": "tab:orange", "area": "tab:green", "third_order": "tab:red"}
FEATURE_LABELS = ("$x_g$", "$y_g$", r"$\alpha$", "$a_n$", "$s_x$", "$s_y$")
EVENT_STYLE = {"push": ("0.35", "-"), "remove": ("tab:red", "--"), "reinsert": ("tab:green", "--")}
EVENT_SYMBOL = {"push": "+", "remove": "−", "reinsert": "↑"}
TASK_SHORT = {"centre": "centre", "alpha": "α", "area": "area", "third_order": "3rd", "all_features": "all"}
#: shading of the intervals where the controller held (target lost, "hold" to "resume")
HOLD_COLOUR = "tab:orange"


def _pyplot():
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def _events_after_start(result) -> list[dict]:
    """The stack events (push / remove / reinsert) after t = 0; hold / resume are not stack
    events (:func:`_hold_spans` draws them) and unknown kinds are left out."""
    return [e for e in result.events if e.get("kind") in EVENT_STYLE and e["time_s"] > 0.0]


def _hold_spans(result) -> list[tuple[float, float]]:
    """(start, end) [s] of the intervals where the controller held (target lost): from each
    "hold" event to the next "resume" (or to the end of the record)."""
    t = result.record.t
    t_end = float(t[-1]) if len(t) else 0.0
    spans: list[tuple[float, float]] = []
    start = None
    for ev in sorted(result.events, key=lambda e: e["time_s"]):
        if ev.get("kind") == "hold" and start is None:
            start = float(ev["time_s"])
        elif ev.get("kind") == "resume" and start is not None:
            spans.append((start, float(ev["time_s"])))
            start = None
    if start is not None:
        spans.append((start, max(start, t_end)))
    return spans


def _draw_events(ax, result, *, label: bool = True, y_text: float = 1.0) -> None:
    """Vertical lines at the stack events, labels like "+α" on top of the axes; the
    intervals where the target was lost (hold to resume) shaded."""
    previous_end = -np.inf
    for t0, t1 in _hold_spans(result):
        ax.axvspan(t0, t1, color=HOLD_COLOUR, alpha=0.35, zorder=0, linewidth=0)
        if label and t0 - previous_end > 2.0:  # one label for holds in quick succession; at the bottom, below the event labels
            ax.text(t0, 0.02, " target lost", transform=ax.get_xaxis_transform(), ha="left", va="bottom", fontsize=8, color="tab:brown")
        previous_end = t1
    for i, ev in enumerate(_events_after_start(result)):
        colour, style = EVENT_STYLE[ev["kind"]]
        ax.axvline(ev["time_s"], color=colour, linestyle=style, linewidth=1.1, zorder=1)
        if label:
            text = f"({i + 1}) {EVENT_SYMBOL[ev['kind']]}{TASK_SHORT.get(ev['task'], ev['task'])}"
            ax.text(
                ev["time_s"], y_text, text, transform=ax.get_xaxis_transform(), rotation=90,
                ha="right", va="top", fontsize=8, color=colour,
                bbox={"facecolor": "white", "edgecolor": "none", "alpha": 0.7, "pad": 0.5},
            )


def _title(result) -> str:
    if result.outcome == "joint_limit":
        outcome = f"{result.limit_joint} reaches its limit at {result.limit_time_s:.1f} s (task {result.failed_task})"
    elif result.outcome == "converged":
        outcome = f"converged at {result.converge_time_s:.1f} s, final |e| = {result.final_error:.1e}"
    else:
        outcome = f"{result.outcome}: {result.detail}"
    return f"{result.variant}: {outcome}"


def joints_figure(results: Sequence, path: Path) -> Path:
    """Normalised joint positions of each variant (paper Fig. 5-7)."""
    plt = _pyplot()
    fig, axes = plt.subplots(len(results), 1, figsize=(11, 2.9 * len(results)), squeeze=False)
    for ax, r in zip(axes[:, 0], results):
        a = r.record.arrays()
        qn = (a["q"] - r.q_min) / (r.q_max - r.q_min)
        for j, name in enumerate(r.joint_names):
            ax.plot(a["t"], qn[:, j], color=JOINT_COLOURS[j], linewidth=1.6, label=f"{j + 1}: {name}")
        ax.axhline(r.rho, color="0.5", linestyle=":", linewidth=1)
        ax.axhline(1 - r.rho, color="0.5", linestyle=":", linewidth=1)
        ax.axhspan(0, r.rho, color="0.93", zorder=0)
        ax.axhspan(1 - r.rho, 1, color="0.93", zorder=0)
        if r.outcome == "joint_limit":
            j = r.joint_names.index(r.limit_joint)
            ax.plot(a["t"][-1], qn[-1, j], "x", color="k", markersize=12, markeredgewidth=3)
        _draw_events(ax, r)
        ax.set_ylim(-0.03, 1.03)
        ax.set_xlim(0, max(a["t"][-1], 1.0) * 1.01)
        ax.set_ylabel("q normalised")
        ax.set_title(_title(r), fontsize=10, loc="left")
        ax.grid(alpha=0.3)
    axes[0, 0].legend(loc="upper left", bbox_to_anchor=(1.005, 1.0), fontsize=8, title="joint")
    axes[-1, 0].set_xlabel("time [s]")
    fig.suptitle(
        f"{results[0].robot}: joint positions between their limits (0 and 1); grey bands: avoidance zones "
        f"(ρ = {results[0].rho:g}); lines: stack events (+push −remove ↑reinsert)"
        + ("\norange: target lost (the controller held until the features came back)" if any(_hold_spans(r) for r in results) else ""),
        fontsize=10,
    )
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path


def criteria_figure(result, path: Path) -> Path:
    """Removal criteria of the full method (paper Fig. 8): score, C1, C2 per task."""
    plt = _pyplot()
    a = result.record.arrays()
    fig, axes = plt.subplots(4, 1, figsize=(11, 10), sharex=True,
                             gridspec_kw={"height_ratios": [2.2, 1.3, 1.3, 1.0]})
    panels = (
        ("score", "combined score\n(largest is removed)"),
        ("c1", "C1 = −⟨J⁺e, g⟩/‖e‖\n(eq. 22)"),
        ("c2", "C2 = ‖(I − J⁺J) g‖\n(eq. 23)"),
    )
    for ax, (key, label) in zip(axes[:3], panels):
        values = a[key]
        for i, name in enumerate(TASK_NAMES):
            ax.plot(a["t"], values[:, i], color=TASK_COLOURS[name], linewidth=1.5, label=TASK_SHORT[name])
        _draw_events(ax, result, label=ax is axes[0])
        ax.set_ylabel(label, fontsize=9)
        ax.grid(alpha=0.3)
    for ev in result.events:
        if ev.get("kind") == "remove" and ev.get("criteria"):
            for name, values in ev["criteria"].items():
                axes[0].plot(ev["time_s"], values["score"], "o", color=TASK_COLOURS.get(name, "k"), markersize=7,
                             markeredgecolor="k")
    axes[0].legend(loc="upper left", bbox_to_anchor=(1.005, 1.0), fontsize=9, title="task")
    axes[3].plot(a["t"], a["cost"], color="k", linewidth=1.4)
    axes[3].set_ylabel("V(q)\n(eq. 37)", fontsize=9)
    axes[3].grid(alpha=0.3)
    _draw_events(axes[3], result, label=False)
    axes[3].set_xlabel("time [s]")
    axes[0].set_title(
        f"{result.robot}, full method: removal criteria of the tasks in the stack (dots: values at a removal; "
        "zero gradient: no criteria)", fontsize=10, loc="left")
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path


def errors_figure(results: Sequence, path: Path) -> Path:
    """|e| of the six features of each variant, log scale."""
    plt = _pyplot()
    fig, axes = plt.subplots(len(results), 1, figsize=(11, 2.6 * len(results)), squeeze=False)
    for ax, r in zip(axes[:, 0], results):
        a = r.record.arrays()
        err = np.abs(a["error"])
        for k, label in enumerate(FEATURE_LABELS):
            ax.semilogy(a["t"], np.maximum(err[:, k], 1e-7), linewidth=1.4, label=label)
        ax.axhline(1e-3, color="k", linestyle=":", linewidth=1)
        _draw_events(ax, r)
        ax.set_ylim(1e-7, 5)
        ax.set_xlim(0, max(a["t"][-1], 1.0) * 1.01)
        ax.set_ylabel("|e|")
        ax.set_title(_title(r), fontsize=10, loc="left")
        ax.grid(alpha=0.3, which="both")
    axes[0, 0].legend(loc="upper left", bbox_to_anchor=(1.005, 1.0), fontsize=9, title="feature")
    axes[-1, 0].set_xlabel("time [s]")
    holds = "; orange: target lost" if any(_hold_spans(r) for r in results) else ""
    fig.suptitle(f"{results[0].robot}: feature errors (dotted: 1e-3){holds}", fontsize=10)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path


def velocities_figure(result, path: Path, max_zooms: int = 6) -> Path:
    """Joint velocities of a run (top) and zooms around its stack events (bottom)."""
    plt = _pyplot()
    a = result.record.arrays()
    events = _events_after_start(result)[:max_zooms]
    ncols = max(len(events), 1)
    fig = plt.figure(figsize=(max(11, 2.6 * ncols), 7.5))
    grid = fig.add_gridspec(2, ncols, height_ratios=[1.3, 1.0])
    top = fig.add_subplot(grid[0, :])
    for j, name in enumerate(result.joint_names):
        top.plot(a["t"], a["qdot"][:, j], color=JOINT_COLOURS[j], linewidth=1.3, label=f"{j + 1}: {name}")
    _draw_events(top, result)
    top.set_xlim(0, max(a["t"][-1], 1.0) * 1.01)
    top.set_ylabel("q̇ sent [rad/s or m/s]")
    top.set_xlabel("time [s]")
    top.grid(alpha=0.3)
    top.legend(loc="upper left", bbox_to_anchor=(1.005, 1.0), fontsize=8, title="joint")
    c = result.continuity
    jump = c.get("qdot_law_jump_at_events")
    top.set_title(
        f"{result.robot}, {result.variant}: joint velocities; largest change over one cycle at an event: "
        f"law {jump if jump is None else f'{jump:.1e}'}, sent "
        f"{c.get('qdot_jump_at_events') if c.get('qdot_jump_at_events') is None else format(c['qdot_jump_at_events'], '.1e')} "
        f"(99th pct per cycle: {c.get('qdot_law_change_p99', 0):.1e})",
        fontsize=9, loc="left",
    )
    for i, ev in enumerate(events):
        ax = fig.add_subplot(grid[1, i])
        window = (a["t"] >= ev["time_s"] - 0.3) & (a["t"] <= ev["time_s"] + 0.6)
        for j in range(len(result.joint_names)):
            ax.plot(a["t"][window], a["qdot_law"][window, j], color=JOINT_COLOURS[j], linewidth=1.0, linestyle="--")
            ax.plot(a["t"][window], a["qdot"][window, j], color=JOINT_COLOURS[j], linewidth=1.6)
        colour, style = EVENT_STYLE[ev["kind"]]
        ax.axvline(ev["time_s"], color=colour, linestyle=style, linewidth=1.1)
        ax.set_title(f"({i + 1}) {EVENT_SYMBOL[ev['kind']]}{TASK_SHORT.get(ev['task'], ev['task'])} "
                     f"at {ev['time_s']:.2f} s", fontsize=9)
        ax.tick_params(labelsize=7)
        ax.grid(alpha=0.3)
        if i == 0:
            ax.set_ylabel("zoom: law (dashed), sent (solid)", fontsize=8)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path


def draw_all(results: Sequence, run_dir: Path) -> list[Path]:
    """Every figure for every robot of ``results`` into ``run_dir``; returns the paths."""
    run_dir = Path(run_dir)
    run_dir.mkdir(parents=True, exist_ok=True)
    paths: list[Path] = []
    robots = list(dict.fromkeys(r.robot for r in results))
    for robot in robots:
        runs = [r for r in results if r.robot == robot]
        paths.append(joints_figure(runs, run_dir / f"{robot}_joints.png"))
        paths.append(errors_figure(runs, run_dir / f"{robot}_errors.png"))
        full = [r for r in runs if r.variant == "full"]
        if full:
            paths.append(criteria_figure(full[0], run_dir / f"{robot}_criteria.png"))
            paths.append(velocities_figure(full[0], run_dir / f"{robot}_velocities.png"))
    return paths
