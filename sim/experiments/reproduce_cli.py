"""``vservo reproduce``'s command line: the options, the controller's settings they make
(``--settings``, ``--removal-trigger`` ...), the sweep and the near-limit family, the table,
the JSON and the figures.  The experiment itself is :mod:`sim.experiments.reproduce`."""

from __future__ import annotations

import argparse
import json
import sys
import time
from dataclasses import asdict, replace
from pathlib import Path

from controller.alpha_branch import BRANCH_RULES
from controller.avoidance import AVOIDANCE_RULES
from controller.config import GAIN_RULES, PAPER_MODE, PUSH_ORDERS, PUSH_RULES
from controller.law import REMOVAL_RULES
from controller.servo import ServoConfig, Variant
from controller.supervisor import DEFAULT_RULES, TRIGGERS
from hal.runtime import cli_args
from sim.experiments.reproduce import (
    FEATURE_MODES,
    PAPER_POLICY,
    VARIANTS,
    ReproduceSettings,
    RunResult,
    _jsonable,
    format_table,
    report,
    run_all,
)
from sim.experiments.scenario import SCENARIOS


#: the controller's options on the command line, each a ServoConfig field (``--removal-trigger``
#: sets ``removal_trigger``): the parser's flags and :func:`controller_settings`' overrides
_CONFIG_OPTIONS: tuple[tuple[str, dict], ...] = (
    ("removal_trigger", dict(choices=TRIGGERS, help="when a task leaves: stop (the look-ahead reaches a "
                             "joint limit) or cost (the predicted V exceeds its threshold)")),
    ("alpha_branch", dict(choices=BRANCH_RULES, help="the branch of the alpha error: shortest "
                          "(the wrapped one) or joint_ranges (the way the joints can turn the camera)")),
    ("avoidance_rule", dict(choices=AVOIDANCE_RULES, help="the avoidance gain: fixed, or cancel "
                            "(raised to turn back a joint heading for its limit)")),
    ("removal_rule", dict(choices=REMOVAL_RULES, help="which task leaves: sum (C1 and C2, the default), "
                          "c1, c2, or lowest (the lowest-priority task)")),
    ("push_order", dict(choices=PUSH_ORDERS, help="the order of the pushes: fixed (the tasks' order, "
                        "the default) or online (the pending task whose law predicts the smallest V ahead)")),
    ("push_rule", dict(choices=PUSH_RULES, help="what the push reads: stack (its velocity without "
                       "the avoidance term, the default) or law (the whole law's, the paper's)")),
    ("gain_rule", dict(choices=GAIN_RULES, help="the task gains: adaptive (raised near convergence, "
                       "the default) or fixed (the paper's)")),
    ("hqp_horizon", dict(type=cli_args.positive_float, metavar="T",
                         help="the HQP variants' damper horizon T [s] (default 3)")),
    ("hqp_margin", dict(type=cli_args.nonnegative_float, metavar="M",
                        help="the HQP variants' damper margin, a fraction of each joint range (default 0.01)")),
    ("stall_removal_rule", dict(choices=REMOVAL_RULES, help="which task hqp+stack removes on a stall: "
                                "lowest (the lowest-priority task, the default), or sum/c1/c2 (the criteria against the bound's normal)")),
)


def add_arguments(parser: argparse.ArgumentParser) -> None:
    cli_args.add_deprecated_alias(parser, "--robot", parser.add_argument(
        "--robot-model", dest="robot", choices=(*SCENARIOS, "all"), default="all", help="which scenario's robot to run (default all: both)"
    ))  # fmt: skip
    parser.add_argument(
        "--variant",
        action="append",
        choices=VARIANTS,
        help="run only this variant (repeatable; default: every one)",
    )
    from sim.gl import DEFAULT_CAMERA_MODE

    parser.add_argument(
        "--camera",
        choices=("analytic", "rendered"),
        default=DEFAULT_CAMERA_MODE,
        help="analytic projection of the dots (default) or rendered images (MUJOCO_GL=egl, slower)",
    )
    parser.add_argument(
        "--features",
        choices=(*FEATURE_MODES, "both"),
        default="exact",
        help="interaction matrices: exact (default), paper (the paper's approximations, a-priori depth Z*) "
        "or both (every variant in both modes, one row each)",
    )
    parser.add_argument("--camera-rate", type=cli_args.rate_hz, default=25.0, help="rendered camera frame rate [Hz] (default 25)")
    parser.add_argument("--period", type=cli_args.positive_float, help="control period [s] (default 0.01, or the frame period)")
    parser.add_argument("--run-dir", type=Path, help="directory for the figures and results.json "
                        "(default ./vservo-reproduce/<UTC time>)")
    parser.add_argument("--no-figures", action="store_true", help="do not draw the figures")
    parser.add_argument("--rules", help="the stack controller's rules in the full variant, comma-separated "
                        f"(default {','.join(DEFAULT_RULES)}; the paper's: {','.join(PAPER_POLICY)}; 'all' for every extension)")
    parser.add_argument("--settings", choices=("default", "paper"), default="default",
                        help="the controller's settings: vservo's defaults, or the paper's mode (controller.config.PAPER_MODE: "
                        "the cost trigger over one period, the null-gradient gate, no protected task, the shortest alpha, "
                        "a fixed avoidance gain, the plain rules); the options below override either")
    for name, options in _CONFIG_OPTIONS:
        parser.add_argument("--" + name.replace("_", "-"), **options)
    parser.add_argument("--protect", metavar="TASKS", help="tasks never removed, comma-separated ('' for none; default centre)")
    parser.add_argument("--goal-near-limits", action="store_true",
                        help="the near-limit family (sim/experiments/scenario_rules.py): alone, its first scenario in "
                        "the paper's situation (the plain stack with the limits ignored crosses one in the last phase; "
                        "--seed); with --sweep N, its first N scenarios")
    sweep = parser.add_argument_group("sweep: every variant from many starts around the scenario's (sim/experiments/sweep.py)")
    sweep.add_argument("--sweep", type=cli_args.positive_int, metavar="N", help="run the sweep with N starts (one robot: --robot-model, default afma6)")
    sweep.add_argument("--seed", type=cli_args.nonnegative_int, default=0, help="seed of the starts, or of the near-limit family (default 0)")
    sweep.add_argument("--rotation-deg", type=cli_args.nonnegative_float, default=20.0, help="rotation R: magnitude uniform in [R/2, R] [deg] (default 20)")
    sweep.add_argument("--translation-m", type=cli_args.nonnegative_float, default=0.05, help="translation T: uniform in ±T per axis [m] (default 0.05)")
    sweep.add_argument("--near-limits", action="store_true", help="every start has a joint inside its avoidance zone")
    sweep.add_argument("--workers", type=cli_args.positive_int, default=2, help="processes running the sweep's runs (default 2)")
    parser.add_argument("--json", action="store_true", help="print the JSON report instead of the table")


def controller_settings(args: argparse.Namespace) -> ServoConfig:
    """The controller's configuration of ``--settings`` with the options that override it
    (ConfigError on a bad combination)."""
    from controller.supervisor import RULE_NAMES

    options = dict(PAPER_MODE) if args.settings == "paper" else {}
    for name, _ in _CONFIG_OPTIONS:
        value = getattr(args, name)
        if value is not None:
            options[name] = value
    if args.protect is not None:
        options["protected_tasks"] = tuple(t.strip() for t in args.protect.split(",") if t.strip())
    if args.rules:
        options["rules"] = RULE_NAMES if args.rules == "all" else tuple(r.strip() for r in args.rules.split(",") if r.strip())
    return ServoConfig(**options)


def _progress_line(total: int):
    done = []

    def progress(record: dict) -> None:
        done.append(record)
        print(f"  [{len(done):3d}/{total}] start {record['start_index']:3d} {record['variant']:15s} {record['outcome']}",
              file=sys.stderr)

    return progress


def run_sweep_command(args: argparse.Namespace, settings: ReproduceSettings, variants: list[str]) -> int:
    """``--sweep N``: the table of outcome counts (or the JSON report) of one robot's sweep,
    or with ``--goal-near-limits`` of the first N scenarios of its near-limit family."""
    from sim.experiments.scenario_rules import FAMILY_RULE, near_limit_family
    from sim.experiments.sweep import SweepSettings, StartsUnavailable, format_sweep, run_family, run_sweep

    robot = "afma6" if args.robot == "all" else args.robot
    try:
        sweep = SweepSettings(
            n=args.sweep, seed=args.seed, rotation_deg=args.rotation_deg, translation_m=args.translation_m,
            near_limits=args.near_limits, workers=args.workers,
        )  # fmt: skip
    except ValueError as exc:
        print(f"vservo reproduce: {exc}", file=sys.stderr)
        return 2
    total = sweep.n * len(variants)
    progress = _progress_line(total)
    try:
        if args.goal_near_limits:
            print(f"vservo reproduce --goal-near-limits --sweep {sweep.n}: the {robot} near-limit family, seed "
                  f"{sweep.seed}, {total} runs on {sweep.workers} processes", file=sys.stderr)
            family = near_limit_family(robot, sweep.n, sweep.seed)
            data = run_family(family, variants, settings, rule=FAMILY_RULE, seed=sweep.seed, workers=sweep.workers,
                              progress=progress)
        else:
            print(f"vservo reproduce --sweep {sweep.n}: {robot}, {total} runs on {sweep.workers} processes",
                  file=sys.stderr)
            data = run_sweep(SCENARIOS[robot], sweep, variants, settings, progress=progress)
    except (StartsUnavailable, ValueError) as exc:
        print(f"vservo reproduce: {exc}", file=sys.stderr)
        return 1
    data["sweep"]["features"] = settings.features  # the interaction matrices of every run
    data["sweep"]["controller"] = _jsonable(asdict(settings.controller))
    if args.run_dir:
        args.run_dir.mkdir(exist_ok=True)
        (args.run_dir / "sweep.json").write_text(json.dumps(data, indent=2) + "\n")
    print(json.dumps(data, indent=2) if args.json else format_sweep(data))
    return 0


def run(args: argparse.Namespace) -> int:
    from controller.exceptions import ConfigError

    if args.run_dir is not None:  # before any run: a named folder's parent must exist (nothing made above it)
        from hal.runtime.cli_args import output_folder

        output_folder(args.run_dir, "--run-dir")
    if args.camera == "rendered":
        import os

        os.environ.setdefault("MUJOCO_GL", "egl")  # before mujoco is first imported
    robots = list(SCENARIOS) if args.robot == "all" else [args.robot]
    variants = args.variant or list(VARIANTS)
    modes = FEATURE_MODES if args.features == "both" else (args.features,)
    try:
        controller = controller_settings(args)
    except ConfigError as exc:
        print(f"vservo reproduce: {exc}", file=sys.stderr)
        return 2
    settings = ReproduceSettings(
        controller=controller, camera=args.camera, camera_rate=args.camera_rate, control_period=args.period,
        features=modes[0],
    )  # fmt: skip
    if args.sweep is not None:
        if len(modes) > 1:
            print("vservo reproduce: --sweep runs one feature mode at a time (--features exact or paper)",
                  file=sys.stderr)
            return 2
        return run_sweep_command(args, settings, variants)
    scenarios = dict(SCENARIOS)
    if args.goal_near_limits:
        from sim.experiments.scenario_rules import SITUATION_RULE, situation_member

        for robot in robots:
            try:
                k, member = situation_member(robot, args.seed)
            except ValueError as exc:
                print(f"vservo reproduce: {exc}", file=sys.stderr)
                return 1
            print(f"vservo reproduce --goal-near-limits: {robot} member {k} of seed {args.seed} ({SITUATION_RULE})",
                  file=sys.stderr)
            scenarios[robot] = replace(member, description=f"member {k}: {SITUATION_RULE}; {member.description}")
    run_dir = args.run_dir or Path("vservo-reproduce") / time.strftime("%Y%m%d-%H%M%S", time.gmtime())
    run_dir.mkdir(parents=args.run_dir is None, exist_ok=True)

    def progress(r: RunResult) -> None:
        print(
            f"  {r.robot:6s} {r.label:32s} {r.outcome:12s} {r.duration_s:6.1f} s simulated "
            f"in {r.wall_time_s:5.1f} s",
            file=sys.stderr,
        )

    print(f"vservo reproduce: {len(robots) * len(variants) * len(modes)} runs, camera {args.camera}, "
          f"control period {settings.period:g} s, features {'/'.join(modes)}", file=sys.stderr)
    results = run_all(robots, variants, settings, features=modes, progress=progress, scenarios=scenarios)
    data = report(results, settings, scenarios)
    (run_dir / "results.json").write_text(json.dumps(data, indent=2) + "\n")
    figures: list[Path] = []
    if not args.no_figures:
        from sim.experiments.figures import draw_all

        figures = draw_all(results, run_dir)
    if args.json:
        print(json.dumps(data, indent=2))
    else:
        print(format_table(results))
        for r in results:
            c = r.continuity
            if r.variant == Variant.FULL.value and c.get("qdot_law_jump_at_events") is not None:
                print(
                    f"{r.robot} {r.label}: largest velocity change over one cycle at a stack event: law "
                    f"{c['qdot_law_jump_at_events']:.2e}, sent {c['qdot_jump_at_events']:.2e} "
                    f"(99th percentile per cycle over the run: {c['qdot_law_change_p99']:.2e}, "
                    f"{c['qdot_change_p99']:.2e}) [rad/s or m/s]"
                )
        print(f"run directory: {run_dir}")
        for path in figures:
            print(f"  {path}")
    return 0
