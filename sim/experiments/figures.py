"""Figures of ``vservo reproduce`` (matplotlib, Agg backend, PNG), like the paper's Fig. 4-8.

For each robot (files ``<robot>_<name>.png`` in the run directory; the figures of one run
carry the feature mode when it is not the default, ``<robot>_<name>_paper-features.png``):

- ``joints``: joint positions normalised to [0, 1] between their limits, one panel per
  run, a vertical line at every stack event (push / remove / reinsert, labelled), the
  intervals where the target was lost (hold to resume events) shaded, the
  avoidance thresholds ρ and 1 - ρ dotted, and a cross where a joint reached its limit
  (the paper's Fig. 5-7);
- ``errors``: |e| of the six features, log scale, one panel per run;
- ``gradient``: ‖P_k g‖ beside ‖g‖ over time, one panel per run: how much of the avoidance
  gradient the stack leaves free (eq. 19; zero once the stack is full);
- ``sigma_min``: the smallest singular value of J̃_i = J_i P_{i-1} of each level of the
  stack, log scale, one panel per run, with the damping threshold σ_d of the pseudo-inverse;
- ``images``: the initial and the desired images (the paper's Fig. 4): the dots at the start
  and at the goal from the camera model, their physical labels, the oriented diagonal of α,
  over the rendered image when the camera renders (``--camera rendered``);
- per ``full`` run:
  - ``criteria``: the removal criteria over time: the combined score of each task, C1 and C2,
    and V(q), with the events (criteria exist only while the avoidance gradient is non-zero);
  - ``criteria_per_task``: the paper's Fig. 8: for each task its C1 and C2 and their
    combination (the score: the sum of the normalised C1 and C2, largest removed);
  - ``bands``: each joint's position and its avoidance band as the law used it (the fixed ρ,
    or the band widened while a task is out, ``band_growth``);
  - ``velocities``: the joint velocities, and a zoom of the law and of the velocity sent
    around each stack event (continuity at the events).

Each ``*_plot`` function returns the finished matplotlib figure (laid out, its event labels
placed); each ``*_figure`` function writes it to a PNG and closes it.

Event labels never overlap (:mod:`sim.experiments.event_labels`).
"""

from __future__ import annotations

import math
import textwrap
from collections.abc import Sequence
from pathlib import Path

import numpy as np

from sim.experiments.event_labels import (
    EVENT_STYLE,
    TASK_SHORT,
    EventLabels,
    draw_events,
    event_text,
    events_after_start,
    hold_note,
)
from sim.experiments.trace import LEVEL_NAMES, TASK_NAMES

#: line colours per joint and per task, fixed so that the figures read alike
JOINT_COLOURS = ("tab:blue", "tab:orange", "tab:green", "tab:red", "tab:purple", "tab:brown")
TASK_COLOURS = {
    "centre": "tab:blue", "alpha": "tab:orange", "area": "tab:green", "third_order": "tab:red", "all_features": "k",
}  # fmt: skip
FEATURE_LABELS = ("$x_g$", "$y_g$", r"$\alpha$", "$a_n$", "$s_x$", "$s_y$")
DPI = 110


def _pyplot():
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def _title(result) -> str:
    if result.outcome == "joint_limit":
        outcome = f"{result.limit_joint} reaches its limit at {result.limit_time_s:.1f} s (task {result.failed_task})"
    elif result.outcome == "converged":
        outcome = f"converged at {result.converge_time_s:.1f} s, final |e| = {result.final_error:.1e}"
    else:
        outcome = f"{result.outcome}: {result.detail}"
    return f"{result.label}: {outcome}"


def _time_axis(ax, a: dict) -> None:
    ax.set_xlim(0, max(a["t"][-1] if len(a["t"]) else 0.0, 1.0) * 1.01)


def _headline(fig, text: str, fontsize: float = 10):
    """The figure's title, wrapped to the figure's width; returns the text (for :func:`_finish`)."""
    chars = max(int(fig.get_figwidth() * 72.0 / (0.55 * fontsize)), 40)  # ~0.55 em a character
    wrapped = "\n".join(textwrap.fill(line, chars) for line in text.split("\n"))
    return fig.suptitle(wrapped, fontsize=fontsize)


def _finish(fig, labels: EventLabels, headline=None):
    """The final layout (below the ``headline`` of :func:`_headline`), then the event labels
    (they need it); returns ``fig``."""
    top = 1.0
    if headline is not None:
        height = headline.get_window_extent(fig.canvas.get_renderer()).height  # [px]
        top = 1.0 - (height + 8.0) / (fig.get_figheight() * fig.dpi)
    fig.tight_layout(rect=(0.0, 0.0, 1.0, top))
    labels.place()
    return fig


def _save(fig, path: Path) -> Path:
    """The PNG of a finished figure; closes it."""
    fig.savefig(path, dpi=DPI)
    _pyplot().close(fig)
    return path


def _panels(results: Sequence, height: float):
    plt = _pyplot()
    fig, axes = plt.subplots(len(results), 1, figsize=(11, height * len(results)), squeeze=False, dpi=DPI)
    return fig, list(axes[:, 0])


# ---------------------------------------------------------------------------- figure builders
def _per_run_plot(results: Sequence, height: float, draw, *, ylabel: str, headline: str,
                  legend_title: str | None = None, legend_each: bool = False, log: bool = False):
    """One panel per run: ``draw(ax, result, arrays)`` its curves, then the events, the time
    axis, the run's outcome as title and a legend (on the first panel, or on each)."""
    fig, axes = _panels(results, height)
    labels = EventLabels()
    for ax, r in zip(axes, results):
        a = r.record.arrays()
        draw(ax, r, a)
        draw_events(ax, r, labels)
        _time_axis(ax, a)
        ax.set_ylabel(ylabel)
        ax.set_title(_title(r), fontsize=10, loc="left")
        ax.grid(alpha=0.3, which="both" if log else "major")
        if legend_each or ax is axes[0]:
            ax.legend(loc="upper left", bbox_to_anchor=(1.005, 1.0), fontsize=8, title=legend_title)
    axes[-1].set_xlabel("time [s]")
    return _finish(fig, labels, _headline(fig, f"{results[0].robot}: {headline}{hold_note(results)}"))


def _draw_joints(ax, r, a) -> None:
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
    ax.set_ylim(-0.03, 1.03)


def _draw_errors(ax, r, a) -> None:
    err = np.abs(a["error"])
    for k, label in enumerate(FEATURE_LABELS):
        ax.semilogy(a["t"], np.maximum(err[:, k], 1e-7), linewidth=1.4, label=label)
    ax.axhline(1e-3, color="k", linestyle=":", linewidth=1)
    ax.set_ylim(1e-7, 5)


def _draw_gradient(ax, r, a) -> None:
    ax.plot(a["t"], a["gradient_norm"], color="k", linewidth=1.6, label="‖g‖")
    ax.plot(a["t"], a["projected_gradient_norm"], color="tab:red", linewidth=1.3, linestyle="--", label="‖P g‖")
    ax.set_ylim(bottom=0.0)


def _draw_sigma_min(ax, r, a) -> None:
    sigma = a["sigma_min"]
    for i, name in enumerate(LEVEL_NAMES):
        if sigma.ndim == 2 and np.any(np.isfinite(sigma[:, i])):
            ax.semilogy(a["t"], np.maximum(sigma[:, i], 1e-9), color=TASK_COLOURS[name], linewidth=1.4,
                        label=TASK_SHORT[name])
    if r.damping_threshold:
        ax.axhline(r.damping_threshold, color="0.4", linestyle=":", linewidth=1.1, label="σ_d")


def joints_plot(results: Sequence):
    """Normalised joint positions of each run (paper Fig. 5-7)."""
    return _per_run_plot(
        results, 2.9, _draw_joints, ylabel="q normalised", legend_title="joint",
        headline=f"joint positions between their limits (0 and 1); grey bands: avoidance zones (ρ = {results[0].rho:g}); "
        "lines: stack events (+push −remove ↑reinsert)",
    )  # fmt: skip


def errors_plot(results: Sequence):
    """|e| of the six features of each run, log scale."""
    return _per_run_plot(results, 2.6, _draw_errors, ylabel="|e|", legend_title="feature", log=True,
                         headline="feature errors (dotted: 1e-3)")


def gradient_plot(results: Sequence):
    """‖P_k g‖ beside ‖g‖ of each run (eq. 19): the gradient the stack leaves free."""
    return _per_run_plot(
        results, 2.4, _draw_gradient, ylabel="gradient norm",
        headline="the joint-limit gradient g (eq. 38) and its projection P g on the null space of the stack "
        "(eq. 19); P g = 0 once the stack is full; gaps: no law while the controller holds (target lost)",
    )  # fmt: skip


def sigma_min_plot(results: Sequence):
    """σ_min of J̃_i of each level of the stack, each run, log scale."""
    return _per_run_plot(
        results, 2.4, _draw_sigma_min, ylabel="σ_min(J̃_i)", legend_title="level", legend_each=True, log=True,
        headline="the smallest singular value of each level's projected Jacobian J̃_i = J_i P_(i−1) "
        "(dotted: σ_d, below it the inverse is damped)",
    )  # fmt: skip


def criteria_plot(result):
    """Removal criteria of the full method: score, C1, C2 per task, and V(q)."""
    plt = _pyplot()
    a = result.record.arrays()
    fig, axes = plt.subplots(4, 1, figsize=(11, 10), sharex=True, dpi=DPI,
                             gridspec_kw={"height_ratios": [2.2, 1.3, 1.3, 1.0]})
    labels = EventLabels()
    panels = (
        ("score", "combined score\n(largest is removed)"),
        ("c1", "C1 = −⟨J⁺e, g⟩/‖e‖\n(eq. 22)"),
        ("c2", "C2 = ‖(I − J⁺J) g‖\n(eq. 23)"),
    )
    for ax, (key, label) in zip(axes[:3], panels):
        values = a[key]
        for i, name in enumerate(TASK_NAMES):
            ax.plot(a["t"], values[:, i], color=TASK_COLOURS[name], linewidth=1.5, label=TASK_SHORT[name])
        draw_events(ax, result, labels if ax is axes[0] else None)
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
    draw_events(axes[3], result)
    _time_axis(axes[3], a)
    axes[3].set_xlabel("time [s]")
    axes[0].set_title(
        f"{result.robot}, {result.label}: removal criteria of the tasks in the stack (dots: values at a removal; "
        "zero gradient: no criteria)", fontsize=10, loc="left")
    return _finish(fig, labels)


def criteria_per_task_plot(result):
    """The paper's Fig. 8: per task, C1 (eq. 22) and C2 (eq. 23) and their combination (the
    score, right axis: the sum of the normalised C1 and C2, controller.law.removal_scores)."""
    plt = _pyplot()
    a = result.record.arrays()
    fig, axes = plt.subplots(len(TASK_NAMES), 1, figsize=(11, 2.3 * len(TASK_NAMES)), sharex=True, dpi=DPI)
    labels = EventLabels()
    for i, (ax, name) in enumerate(zip(axes, TASK_NAMES)):
        ax.plot(a["t"], a["c1"][:, i], color="tab:purple", linewidth=1.4, label="C1 (eq. 22)")
        ax.plot(a["t"], a["c2"][:, i], color="tab:cyan", linewidth=1.4, label="C2 (eq. 23)")
        ax.set_ylabel(f"{TASK_SHORT[name]}\nC1, C2", fontsize=9)
        score_ax = ax.twinx()
        score_ax.plot(a["t"], a["score"][:, i], color="k", linewidth=1.2, linestyle="--", label="score = C1ₙ + C2ₙ")
        score_ax.set_ylabel("score", fontsize=9)
        for ev in result.events:
            values = ev.get("criteria", {}).get(name) if ev.get("kind") == "remove" else None
            if values:
                score_ax.plot(ev["time_s"], values["score"], "o", color="k" if ev["task"] == name else "0.7",
                              markersize=7, markeredgecolor="k")
        if not np.any(np.isfinite(a["c1"][:, i])):
            ax.text(0.5, 0.5, "no criteria (never in the stack while g ≠ 0)", transform=ax.transAxes, ha="center",
                    va="center", fontsize=9, color="0.4")
        draw_events(ax, result, labels if i == 0 else None)
        ax.grid(alpha=0.3)
        if i == 0:
            lines = ax.get_legend_handles_labels()
            extra = score_ax.get_legend_handles_labels()
            ax.legend(lines[0] + extra[0], lines[1] + extra[1], loc="upper left", bbox_to_anchor=(1.06, 1.0),
                      fontsize=8)
    _time_axis(axes[-1], a)
    axes[-1].set_xlabel("time [s]")
    headline = _headline(
        fig,
        f"{result.robot}, {result.label}: the removal criteria of each task (the paper's Fig. 8); score: "
        "−⟨λJ⁺e, ĝ⟩/(‖λJ⁺e‖ + v_ref) + 1 − C2/‖g‖, the largest is removed (filled dot: the task removed)",
        fontsize=9,
    )
    return _finish(fig, labels, headline)


def bands_plot(result):
    """Each joint's position and the avoidance band the law used (fixed ρ, or widened)."""
    plt = _pyplot()
    a = result.record.arrays()
    n = len(result.joint_names)
    cols = 3
    rows = math.ceil(n / cols)
    fig, grid = plt.subplots(rows, cols, figsize=(12, 2.8 * rows), sharex=True, squeeze=False, dpi=DPI)
    labels = EventLabels()
    qn = (a["q"] - result.q_min) / (result.q_max - result.q_min)
    band = a["band"] if a["band"].ndim == 2 else np.full_like(qn, result.rho)
    band = np.where(np.isfinite(band), band, result.rho)  # holding: no law, the fixed band shown
    for j, ax in enumerate(grid.ravel()):
        if j >= n:
            ax.set_visible(False)
            continue
        ax.fill_between(a["t"], 0.0, band[:, j], color="0.85", linewidth=0, step="post", label="band used")
        ax.fill_between(a["t"], 1.0 - band[:, j], 1.0, color="0.85", linewidth=0, step="post")
        ax.axhline(result.rho, color="0.5", linestyle=":", linewidth=1, label=f"ρ = {result.rho:g}")
        ax.axhline(1 - result.rho, color="0.5", linestyle=":", linewidth=1)
        ax.plot(a["t"], qn[:, j], color=JOINT_COLOURS[j % len(JOINT_COLOURS)], linewidth=1.5, label="q normalised")
        widest = float(np.max(band[:, j])) if len(band) else result.rho
        draw_events(ax, result, labels if j == 0 else None)
        ax.set_ylim(-0.03, 1.03)
        _time_axis(ax, a)
        ax.set_title(f"{j + 1}: {result.joint_names[j]} (widest band ρ = {widest:.3g})", fontsize=9, loc="left")
        ax.grid(alpha=0.3)
    grid[0, 0].legend(loc="lower left", fontsize=7)
    for ax in grid[-1]:
        ax.set_xlabel("time [s]")
    headline = _headline(
        fig,
        f"{result.robot}, {result.label}: each joint between its limits and the avoidance band the law used "
        f"(grey; it widens only under band_growth){hold_note([result])}",
        fontsize=10,
    )
    return _finish(fig, labels, headline)


def _draw_view(ax, view, title: str, diagonal=(0, 2)) -> None:
    if view.image is not None:
        ax.imshow(view.image[:, :, ::-1], extent=(-0.5, view.width - 0.5, view.height - 0.5, -0.5))
    else:
        ax.add_patch(_pyplot().Rectangle((-0.5, -0.5), view.width, view.height, facecolor="0.12", edgecolor="k"))
    uv = np.asarray(view.uv, dtype=float)
    ring = np.vstack([uv, uv[:1]])
    ax.plot(ring[:, 0], ring[:, 1], color="0.6", linewidth=0.8, linestyle=":")
    i, j = diagonal
    ax.annotate("", xy=uv[j], xytext=uv[i], arrowprops={"arrowstyle": "->", "color": "tab:orange", "linewidth": 1.4})
    ax.scatter(uv[:, 0], uv[:, 1], s=60, facecolor="white", edgecolor="tab:red", linewidth=1.5, zorder=3)
    for k, (u, v) in enumerate(uv):
        ax.annotate(str(k), (u, v), xytext=(6, 6), textcoords="offset points", color="tab:red", fontsize=10,
                    fontweight="bold")
    alpha = math.degrees(math.atan2(uv[j, 1] - uv[i, 1], uv[j, 0] - uv[i, 0]))
    ax.set_xlim(-0.5, view.width - 0.5)
    ax.set_ylim(view.height - 0.5, -0.5)  # image rows go down
    ax.set_aspect("equal")
    ax.set_xlabel("u [px]")
    ax.set_ylabel("v [px]")
    ax.set_title(f"{title}: α = {alpha:.1f}°", fontsize=10, loc="left")


def images_plot(result):
    """The initial and desired images (the paper's Fig. 4) of a run's scenario."""
    plt = _pyplot()
    fig, (left, right) = plt.subplots(1, 2, figsize=(12, 5.6), dpi=DPI)
    _draw_view(left, result.start_view, "(a) initial image")
    _draw_view(right, result.goal_view, "(b) desired image")
    turn = math.degrees(math.remainder(
        math.atan2(*np.subtract(result.goal_view.uv[2], result.goal_view.uv[0])[::-1])
        - math.atan2(*np.subtract(result.start_view.uv[2], result.start_view.uv[0])[::-1]), 2 * math.pi))
    source = "rendered images" if result.start_view.image is not None else "dots from the camera model (no rendering)"
    headline = _headline(
        fig,
        f"{result.robot}: the target's dots at the start and at the goal, {source}; labels: the dots' physical "
        f"identities; arrow: the oriented diagonal of α (the image turns by {turn:.0f}°)",
        fontsize=10,
    )
    return _finish(fig, EventLabels(), headline)


def velocities_plot(result, max_zooms: int = 6):
    """Joint velocities of a run (top) and zooms around its stack events (bottom)."""
    plt = _pyplot()
    a = result.record.arrays()
    events = events_after_start(result)[:max_zooms]
    ncols = max(len(events), 1)
    fig = plt.figure(figsize=(max(11, 2.6 * ncols), 7.5), dpi=DPI)
    labels = EventLabels()
    grid = fig.add_gridspec(2, ncols, height_ratios=[1.3, 1.0])
    top = fig.add_subplot(grid[0, :])
    for j, name in enumerate(result.joint_names):
        top.plot(a["t"], a["qdot"][:, j], color=JOINT_COLOURS[j], linewidth=1.3, label=f"{j + 1}: {name}")
    draw_events(top, result, labels)
    _time_axis(top, a)
    top.set_ylabel("q̇ sent [rad/s or m/s]")
    top.set_xlabel("time [s]")
    top.grid(alpha=0.3)
    top.legend(loc="upper left", bbox_to_anchor=(1.005, 1.0), fontsize=8, title="joint")
    c = result.continuity
    jump, sent = c.get("qdot_law_jump_at_events"), c.get("qdot_jump_at_events")
    top.set_title(
        f"{result.robot}, {result.label}: joint velocities; largest change over one cycle at an event: "
        f"law {'-' if jump is None else f'{jump:.1e}'}, sent {'-' if sent is None else f'{sent:.1e}'} "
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
        ax.set_title(f"{event_text(ev, i + 1)} at {ev['time_s']:.2f} s", fontsize=9)
        ax.tick_params(labelsize=7)
        ax.grid(alpha=0.3)
        if i == 0:
            ax.set_ylabel("zoom: law (dashed), sent (solid)", fontsize=8)
    return _finish(fig, labels)


# ---------------------------------------------------------------------------- files
def joints_figure(results: Sequence, path: Path) -> Path:
    """:func:`joints_plot` to ``path`` (PNG)."""
    return _save(joints_plot(results), path)


def errors_figure(results: Sequence, path: Path) -> Path:
    """:func:`errors_plot` to ``path`` (PNG)."""
    return _save(errors_plot(results), path)


def gradient_figure(results: Sequence, path: Path) -> Path:
    """:func:`gradient_plot` to ``path`` (PNG)."""
    return _save(gradient_plot(results), path)


def sigma_min_figure(results: Sequence, path: Path) -> Path:
    """:func:`sigma_min_plot` to ``path`` (PNG)."""
    return _save(sigma_min_plot(results), path)


def criteria_figure(result, path: Path) -> Path:
    """:func:`criteria_plot` to ``path`` (PNG)."""
    return _save(criteria_plot(result), path)


def criteria_per_task_figure(result, path: Path) -> Path:
    """:func:`criteria_per_task_plot` to ``path`` (PNG)."""
    return _save(criteria_per_task_plot(result), path)


def bands_figure(result, path: Path) -> Path:
    """:func:`bands_plot` to ``path`` (PNG)."""
    return _save(bands_plot(result), path)


def images_figure(result, path: Path) -> Path:
    """:func:`images_plot` to ``path`` (PNG)."""
    return _save(images_plot(result), path)


def velocities_figure(result, path: Path, max_zooms: int = 6) -> Path:
    """:func:`velocities_plot` to ``path`` (PNG)."""
    return _save(velocities_plot(result, max_zooms), path)


#: the figures of each ``full`` run: name -> figure function
FULL_RUN_FIGURES = {
    "criteria": criteria_figure,
    "criteria_per_task": criteria_per_task_figure,
    "bands": bands_figure,
    "velocities": velocities_figure,
}


def draw_all(results: Sequence, run_dir: Path) -> list[Path]:
    """Every figure for every robot of ``results`` into ``run_dir`` (module doc); returns the paths."""
    run_dir = Path(run_dir)
    run_dir.mkdir(parents=True, exist_ok=True)
    paths: list[Path] = []
    robots = list(dict.fromkeys(r.robot for r in results))
    for robot in robots:
        runs = [r for r in results if r.robot == robot]
        paths.append(joints_figure(runs, run_dir / f"{robot}_joints.png"))
        paths.append(errors_figure(runs, run_dir / f"{robot}_errors.png"))
        paths.append(gradient_figure(runs, run_dir / f"{robot}_gradient.png"))
        paths.append(sigma_min_figure(runs, run_dir / f"{robot}_sigma_min.png"))
        if runs[0].start_view is not None and runs[0].goal_view is not None:
            paths.append(images_figure(runs[0], run_dir / f"{robot}_images.png"))
        for r in runs:
            if r.variant != "full":
                continue
            suffix = "" if r.features == "exact" else f"_{r.features}-features"
            for name, draw in FULL_RUN_FIGURES.items():
                paths.append(draw(r, run_dir / f"{robot}_{name}{suffix}.png"))
    return paths
