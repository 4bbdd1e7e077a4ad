"""The stack events on the figures of ``vservo reproduce`` (:mod:`sim.experiments.figures`):
a vertical line at every push, removal and re-insertion, the intervals where the target was
lost shaded, and labels that never overlap.

The labels are placed once the figure's layout is final (:class:`EventLabels`); events closer
than a label's thickness share one label, "(2–3) −α ↑α", or "(4–9) 6 events" when that would
not fit.
"""

from __future__ import annotations

import math
from collections.abc import Sequence

EVENT_STYLE = {"push": ("0.35", "-"), "remove": ("tab:red", "--"), "reinsert": ("tab:green", "--")}
EVENT_SYMBOL = {"push": "+", "remove": "−", "reinsert": "↑"}
TASK_SHORT = {"centre": "centre", "alpha": "α", "area": "area", "third_order": "3rd", "all_features": "all"}
#: shading of the intervals where the controller held (target lost, "hold" to "resume")
HOLD_COLOUR = "tab:orange"
#: the ``gid`` of every event label (tests find the labels by it)
EVENT_LABEL_GID = "vservo-event-label"
#: horizontal gap [px] kept between two event labels
LABEL_GAP_PX = 2.0


def events_after_start(result) -> list[dict]:
    """The stack events (push / remove / reinsert) after t = 0, in time order; hold / resume
    are not stack events (:func:`hold_spans` draws them) and unknown kinds are left out."""
    events = [e for e in result.events if e.get("kind") in EVENT_STYLE and e["time_s"] > 0.0]
    return sorted(events, key=lambda e: e["time_s"])


def hold_spans(result) -> list[tuple[float, float]]:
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


def hold_note(results: Sequence) -> str:
    return "; orange: target lost (the controller held)" if any(hold_spans(r) for r in results) else ""


def event_text(event: dict, number: int | None = None) -> str:
    """The label of one event: ``+α``, or ``(3) +α`` with its number."""
    text = f"{EVENT_SYMBOL[event['kind']]}{TASK_SHORT.get(event['task'], event['task'])}"
    return text if number is None else f"({number}) {text}"


class EventLabels:
    """The event labels of one figure, placed by :meth:`place` once its layout is final.

    Each label is vertical text on top of its axes, just left of its event's line (right of
    it when that would leave the axes).  Walking the events in time order, an event whose
    label would overlap the previous label joins that label instead ("(2–3) −α ↑α", or
    "(2–9) 8 events" when the list would not fit in the axes' height), so no two labels
    overlap."""

    def __init__(self) -> None:
        self._pending: list[tuple[object, list[tuple[int, dict]], float]] = []

    def add(self, ax, events: Sequence[dict], y_text: float = 1.0) -> None:
        """Label ``events`` (stack events in time order, numbered from 1) on ``ax``."""
        if events:
            self._pending.append((ax, list(enumerate(events, start=1)), y_text))

    def place(self) -> list:
        """Draw every label (call after ``tight_layout`` and the axis limits); returns the texts."""
        texts = []
        for ax, numbered, y_text in self._pending:
            texts += self._place_on(ax, numbered, y_text)
        self._pending.clear()
        return texts

    @staticmethod
    def _place_on(ax, numbered: list[tuple[int, dict]], y_text: float) -> list:
        renderer = ax.figure.canvas.get_renderer()
        box = ax.get_window_extent(renderer)
        style = {"transform": ax.get_xaxis_transform(), "rotation": 90, "va": "top", "fontsize": 8,
                 "bbox": {"facecolor": "white", "edgecolor": "none", "alpha": 0.7, "pad": 0.5}, "gid": EVENT_LABEL_GID}
        probe = ax.text(0.0, y_text, "(8) ↑3rd", **style)
        thickness = probe.get_window_extent(renderer).width
        probe.remove()
        clusters: list[list[tuple[int, dict]]] = []
        anchors: list[tuple[float, str]] = []  # (x [px] of the cluster's first line, "right" or "left")
        right_edge = -math.inf  # right edge [px] of the last label
        for number, event in numbered:
            x = float(ax.transData.transform((event["time_s"], 0.0))[0])
            if not box.x0 - 0.5 <= x <= box.x1 + 0.5:
                continue  # outside the axes' time range: no line shown
            ha = "right" if x - thickness >= box.x0 else "left"
            left = x - thickness if ha == "right" else x
            if clusters and left < right_edge + LABEL_GAP_PX:
                clusters[-1].append((number, event))
                continue
            clusters.append([(number, event)])
            anchors.append((x, ha))
            right_edge = left + thickness
        texts = []
        for cluster, (_x, ha) in zip(clusters, anchors):
            first_number, first = cluster[0]
            colour = EVENT_STYLE[first["kind"]][0] if len({e["kind"] for _, e in cluster}) == 1 else "k"
            if len(cluster) == 1:
                candidates = [event_text(first, first_number)]
            else:
                span = f"({first_number}–{cluster[-1][0]})"
                candidates = [" ".join([span, *(event_text(e) for _, e in cluster)]), f"{span} {len(cluster)} events"]
            for k, text in enumerate(candidates):
                label = ax.text(first["time_s"], y_text, text, ha=ha, color=colour, **style)
                fits = label.get_window_extent(renderer).height <= 0.95 * box.height
                if fits or k == len(candidates) - 1:
                    texts.append(label)
                    break
                label.remove()
        return texts


def draw_events(ax, result, labels: EventLabels | None = None, *, y_text: float = 1.0) -> None:
    """Vertical lines at the stack events, and their labels (``labels``, placed later) like
    "(1) +α" on top of the axes; the intervals where the target was lost (hold to resume)
    shaded."""
    for t0, t1 in hold_spans(result):
        ax.axvspan(t0, t1, color=HOLD_COLOUR, alpha=0.35, zorder=0, linewidth=0)
    events = events_after_start(result)
    for ev in events:
        colour, style = EVENT_STYLE[ev["kind"]]
        ax.axvline(ev["time_s"], color=colour, linestyle=style, linewidth=1.1, zorder=1)
    if labels is not None:
        labels.add(ax, events, y_text)
