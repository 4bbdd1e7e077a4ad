"""What a demo run leaves: its summary (the events on the recording's clock, the final
feature error, how far the simulated camera ended from the taught pose, the recording's
counts, the exit codes), ``summary.json``, the reproduction's figures
(:mod:`sim.experiments.figures`: joint positions normalised between their limits, feature
errors, a line at each stack event) and the summary printed at the end, with the list of
the run directory's files.
"""

from __future__ import annotations

import json
import time
from pathlib import Path

import numpy as np

#: files of a run directory, in the order they are listed
RUN_FILES = ("messages.mcap", "summary.json", "demo_joints.png", "demo_errors.png", "desired.json", "foxglove_layout.json")


def draw_figures(recorder, robot, s_star, events: list[dict], summary: dict, run_dir: Path) -> list[Path]:
    """The reproduction's figures (:mod:`sim.experiments.figures`) of this run: joint positions normalised
    between their limits and the six feature errors over time, a line at each stack event."""
    from sim.experiments.figures import errors_figure, joints_figure
    from sim.experiments.trace import RunRecord, RunResult
    from vision.features import feature_error

    with recorder.lock:
        js = list(recorder.joint_states)
        feats = list(recorder.features)
        sts = list(recorder.statuses)
    if not js:
        return []
    record = RunRecord()
    k, err = 0, np.full(6, np.nan)
    for t, q in js:
        while k < len(feats) and feats[k][0] <= t:
            _tf, fs = feats[k]
            err = np.asarray(feature_error(fs.s, s_star), dtype=float) if fs.valid else np.full(6, np.nan)
            k += 1
        record.t.append(t)
        record.q.append(q)
        record.error.append(err.copy())
    timed = [{**e, "time_s": e["run_time_s"]} for e in events_on_the_recording_clock(events, sts) if "run_time_s" in e]
    converged = bool(summary["converged"])
    outcome = "converged" if converged else ("interrupted" if summary.get("interrupted") else "timeout")
    result = RunResult(
        robot="ur5e demo", variant="full (hal, vision, controller over Zenoh)",
        joint_names=tuple(robot.joint_names), q_min=robot.q_min, q_max=robot.q_max, rho=0.1, record=record,
        outcome=outcome, events=timed,
        final_error=summary["final_error"] or float("nan"), converge_time_s=summary.get("converged_at_s") if converged else None,
        detail=summary.get("failure", ""), duration_s=js[-1][0], wall_time_s=summary["duration_s"],
    )  # fmt: skip
    return [joints_figure([result], run_dir / "demo_joints.png"), errors_figure([result], run_dir / "demo_errors.png")]


def events_on_the_recording_clock(events: list[dict], statuses: list) -> list[dict]:
    """``events`` (each on the controller's clock, ``time_s``: 0 at the controller's start)
    with ``run_time_s`` added: the time of the first status announcing it on the recording's
    clock [s since the recorder started], the clock of the figures, of the progress lines and
    of ``converged_at_s``; an event no status announced yet has none."""
    out = []
    for e in events:
        t_e = next((t for t, st in statuses if st.event_count > e["index"]), None)
        out.append(e if t_e is None else {**e, "run_time_s": round(float(t_e), 2)})
    return out



def files_left(run_dir: Path) -> list[str]:
    """The files of ``run_dir``: the run's own (:data:`RUN_FILES`) first, then the logs and the rest."""
    present = sorted(p.name for p in run_dir.iterdir() if p.is_file()) if run_dir.is_dir() else []
    return [n for n in RUN_FILES if n in present] + [n for n in present if n not in RUN_FILES]



def collect(live, summary: dict, cell: str = "ur5e", q_goal=None) -> None:
    """Events (every one seen, from every status), the final error, and how far the simulated
    camera ended from the taught pose (``pose_error_m``, ``pose_error_rad``: the ``cell``'s
    true camera at the last joint state against at ``q_goal``) into the summary."""
    from hal.robot import RobotModel
    from sim.experiments.trace import pose_error

    status = live.recorder.latest_status()
    with live.recorder.lock:
        statuses = list(live.recorder.statuses)
    summary["events"] = events_on_the_recording_clock(live.view.events, statuses)
    summary["final_error"] = None if status is None or status.feature_error < 0 else float(status.feature_error)
    with live.recorder.lock:
        last = live.recorder.joint_states[-1] if live.recorder.joint_states else None
    if last is not None and q_goal is not None:
        truth = RobotModel.load(cell)
        dp, dr = pose_error(truth.camera_pose(np.asarray(last[1], dtype=float)), truth.camera_pose(np.asarray(q_goal, dtype=float)))
        summary["pose_error_m"], summary["pose_error_rad"] = dp, dr


def finish(args, summary: dict, live, desired, camera_mode, run_dir: Path, t_start: float, programs: list, say) -> None:
    """Recording facts, figures, ``summary.json`` and the printed summary; never raises for a
    figure (a figure must not turn a converged run into a failure)."""
    summary["duration_s"] = round(time.monotonic() - t_start, 2)
    summary["camera"] = camera_mode
    summary["backend"] = args.backend
    mcap = run_dir / "messages.mcap"
    if live is not None:
        counts = {t: n for t, n in live.view.counts.items() if n}
        summary["recording"] = {"path": str(mcap), "bytes": mcap.stat().st_size if mcap.exists() else 0, "messages": sum(counts.values()), "channels": counts}
        summary["mcap_messages"] = sum(counts.values())
        if live.recorder is not None and (live.recorder.undecodable or live.recorder.view_errors):
            summary["recording"]["undecodable"] = live.recorder.undecodable
            summary["recording"]["view_errors"] = live.recorder.view_errors
            summary["recording"]["last_view_error"] = live.recorder.last_view_error
    from sim.experiments.foxglove_view import event_time

    figures: list[str] = []
    if live is not None and desired is not None and not args.no_figures:
        from hal.robot import RobotModel

        try:
            drawn = draw_figures(live.recorder, RobotModel.load("ur5e"), desired.s_star, summary["events"], summary, run_dir)
            figures = [str(f) for f in drawn if Path(f).is_file()]
        except Exception as exc:  # noqa: BLE001 - reported in the summary, never fatal
            summary["figures_error"] = f"{type(exc).__name__}: {exc}"
    summary["figures"] = figures
    summary_path = run_dir / "summary.json"
    summary_path.write_text(json.dumps(summary, indent=2) + "\n")
    if args.json:
        print(json.dumps(summary, indent=2), flush=True)
    else:
        if summary.get("interrupted"):
            verdict = f"INTERRUPTED ({summary['interrupted']})"
        else:
            verdict = f"CONVERGED at {summary['converged_at_s']:.1f} s" if summary["converged"] else "FAILED"
            if summary.get("failure"):
                verdict += f" ({summary['failure']})"
        print(f"{verdict}: final ‖s−s*‖ = {summary['final_error']}, {len(summary['events'])} event(s), "
              f"{summary['duration_s']} s in all with start-up and shutdown (times: the recording's clock, as the figures)")
        for e in summary["events"]:
            at = f"{e['run_time_s']:6.2f} s" if "run_time_s" in e else "     - s"
            print(f"  t={at}  {e['kind']:<8} {e.get('task') or '-':<12} {e.get('reason', '')} (controller clock {event_time(e):.2f} s)")
        if summary.get("figures_error"):
            print(f"figures not drawn: {summary['figures_error']}")
        print(f"run directory: {summary['run_dir']} ({', '.join(files_left(run_dir))})")
        if not (summary["converged"] and summary["clean_stop"]) and not summary.get("interrupted"):
            for p in programs:
                print(f"--- {p.name}.log (tail)\n{p.log_tail(8)}")
    if args.json and summary.get("interrupted"):
        say(f"interrupted by {summary['interrupted']}: left {', '.join(files_left(run_dir))} in {summary['run_dir']}")
