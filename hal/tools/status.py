"""``vservo status``: which vservo programs are alive, their rates and their last errors.

Queries the liveliness tokens ``vservo/<robot>/alive/*`` (a program's token disappears
when it stops or its session is lost) and listens to the programs' health messages
(:class:`hal.messages.NodeHealth`, published about once a second) for ``--wait`` seconds,
with the HAL's gate and the controller's mode and stack when they run.
Prints a table, or JSON with ``--json``; exits 0 when at least one program is alive
(``--expect NAME`` repeatable: 0 only when all of those are alive). The HAL's line shows
the gate, its owner, the last stop reason (kept after a re-arm), whether it is latched
and what an automatic resume waits for; each live controller is listed by its id
(``alive/controller/<id>``).
"""

from __future__ import annotations

import argparse
import json
import sys
import time

import zenoh

from controller.messages import ControllerStatus
from hal.messages import HalStatus
from hal.runtime.cli_args import guarded, positive_float
from hal.runtime.codec import DecodeError, decode
from hal.runtime.config import add_zenoh_arguments, config_from_args
from hal.runtime.health import NodeHealth
from hal.runtime.keys import Keys

PROGRAM = "status"


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--wait", type=positive_float, default=1.5, help="how long to listen for health messages [s] (default 1.5)")
    parser.add_argument("--json", action="store_true", help="print JSON")
    parser.add_argument("--expect", action="append", default=[], metavar="PROGRAM", help="fail unless this program is alive (repeatable)")
    add_zenoh_arguments(parser)
    parser.set_defaults(robot=None)  # unset: the robot of a running demo (hal.runtime.discovery), else arm


#: the programs of vservo, for --expect's hint
PROGRAMS = ("hal", "camera", "vision", "controller", "router")


def collect(session: zenoh.Session, keys: Keys, wait_s: float) -> dict:
    """Live programs (liveliness) and their latest health, listening ``wait_s`` [s]."""
    health: dict[str, NodeHealth] = {}
    hal_status: list[HalStatus] = []
    bad = [0]

    def on_health(sample: zenoh.Sample) -> None:
        try:
            msg = decode(sample.payload.to_bytes(), NodeHealth)
        except DecodeError:
            bad[0] += 1
            return
        health[msg.program] = msg

    ctl_status: list[ControllerStatus] = []

    def on_hal(sample: zenoh.Sample) -> None:
        try:
            hal_status.append(decode(sample.payload.to_bytes(), HalStatus))
        except DecodeError:
            bad[0] += 1

    def on_controller(sample: zenoh.Sample) -> None:
        try:
            ctl_status.append(decode(sample.payload.to_bytes(), ControllerStatus))
        except DecodeError:
            bad[0] += 1

    subs = [
        session.declare_subscriber(keys.all_health, on_health),
        session.declare_subscriber(keys.hal_status, on_hal),
        session.declare_subscriber(keys.controller_status, on_controller),
    ]
    deadline = time.monotonic() + wait_s
    while time.monotonic() < deadline:
        time.sleep(0.05)
    alive: list[str] = []
    controllers: list[str] = []
    for reply in session.liveliness().get(f"{keys.root}/alive/**", timeout=max(1.0, wait_s)):
        if reply.ok is None:
            continue
        key = str(reply.ok.key_expr)
        instance = keys.instance_of("controller", key)
        if instance is not None:
            controllers.append(instance)
        elif key.count("/") == keys.alive("x").count("/") and "*" not in key:
            alive.append(key.rsplit("/", 1)[-1])
    for s in subs:
        s.undeclare()
    programs = {}
    for name in sorted(set(alive) | set(health)):
        h = health.get(name)
        programs[name] = {
            "alive": name in alive,
            "state": h.state if h else "",
            "rate_hz": round(h.rate_hz, 2) if h else None,
            "target_rate_hz": h.target_rate_hz if h else None,
            "late_cycles": h.late_cycles if h else None,
            "dropped": h.dropped if h else None,
            "drops": h.drops if h else {},
            "last_error": h.last_error if h else "",
            "uptime_s": round(h.uptime_s, 1) if h else None,
        }
    out = {"robot": keys.robot, "programs": programs, "controllers": sorted(controllers), "undecodable_messages": bad[0]}
    if hal_status:
        hs = hal_status[-1]
        out["hal"] = {
            "gate": hs.gate, "lifecycle": hs.lifecycle, "controller_id": hs.controller_id, "owner_alive": hs.owner_alive,
            "stop_reason": hs.stop_reason, "last_stop": hs.last_stop, "latched": hs.latched, "recovery": hs.recovery,
            "rejected_commands": hs.rejected_commands, "foreign_commands": hs.foreign_commands,
            "refused_requests": hs.refused_requests, "resumes": hs.resumes, "arm_count": hs.arm_count,
        }  # fmt: skip
    if ctl_status:
        cs = ctl_status[-1]
        out["controller"] = {
            "mode": cs.mode, "reason": cs.reason, "stack": list(cs.stack),
            "feature_error": None if cs.feature_error < 0 else cs.feature_error, "events": cs.event_count,
        }  # fmt: skip
    return out


def run(args: argparse.Namespace) -> int:
    return guarded(PROGRAM, lambda: _run(args))


def _run(args: argparse.Namespace) -> int:
    from hal.runtime.node import SessionOpenError, zenoh_error_text

    from hal.runtime.discovery import apply_discovery

    apply_discovery(args, PROGRAM)
    if args.tls is not None and args.identity is None:
        args.identity = "monitor"
    keys = Keys(args.robot)
    conf = config_from_args(args, PROGRAM)
    try:
        session = zenoh.open(conf)
    except zenoh.ZError as exc:
        raise SessionOpenError(PROGRAM, zenoh_error_text(exc), list(args.listen), list(args.connect)) from None
    with session:
        report = collect(session, keys, args.wait)
    alive = {n for n, p in report["programs"].items() if p["alive"]}
    missing = [p for p in args.expect if p not in alive]
    report["missing"] = missing
    if args.json:
        print(json.dumps(report, indent=2))
    else:
        if not report["programs"]:
            where = ", ".join(args.connect) or "no endpoint (--connect)"
            print(f"vservo status: no vservo program alive for robot {keys.robot!r} through {where}: are --robot and --connect right? "
                  "(a running vservo demo is found with no flags)", file=sys.stderr)  # fmt: skip
        else:
            print(f"{'program':<12}{'alive':<7}{'state':<11}{'rate [Hz]':>14}{'late':>7}{'dropped':>9}  last error")
            for name, p in report["programs"].items():
                rate = "-" if p["rate_hz"] is None else f"{p['rate_hz']:.1f}/{p['target_rate_hz']:.0f}"
                late = "-" if p["late_cycles"] is None else str(p["late_cycles"])
                dropped = "-" if p["dropped"] is None else str(p["dropped"])
                print(f"{name:<12}{'yes' if p['alive'] else 'NO':<7}{p['state']:<11}{rate:>14}{late:>7}{dropped:>9}  {p['last_error']}")
            for name, p in report["programs"].items():
                if p["drops"]:
                    print(f"{name} dropped: " + ", ".join(f"{n} {reason}" for reason, n in sorted(p["drops"].items())))
        if report["controllers"]:
            print(f"controllers alive: {', '.join(report['controllers'])}")
        if "hal" in report:
            h = report["hal"]
            owner = f", owner {h['controller_id']} ({'alive' if h['owner_alive'] else 'gone'})" if h["controller_id"] else ""
            print(f"hal gate: {h['gate']} (arm {h['lifecycle']}){owner}" + (f", {h['stop_reason']}" if h["stop_reason"] else ""))
            if h["last_stop"]:
                print(f"hal last stop: {h['last_stop']}" + (" [latched: re-arm needed]" if h["latched"] else "") + (f"; {h['recovery']}" if h["recovery"] else ""))
            print(f"hal counters: {h['arm_count']} arming(s), {h['resumes']} automatic resume(s), {h['refused_requests']} arm request(s) refused, "
                  f"{h['foreign_commands']} command(s) from a controller not owning the arm dropped (before its arming, or another controller's)")  # fmt: skip
        if "controller" in report:
            c = report["controller"]
            err = "-" if c["feature_error"] is None else f"{c['feature_error']:.2e}"
            print(f"controller: {c['mode']} stack [{', '.join(c['stack'])}] |s-s*| {err}, {c['events']} event(s)" + (f" ({c['reason']})" if c["reason"] else ""))
        if missing and report["programs"]:
            import difflib

            hints = [f"{m} (did you mean {close[0]}?)" if (close := difflib.get_close_matches(m, PROGRAMS, n=1)) and m not in PROGRAMS else m for m in missing]
            print(f"vservo status: missing: {', '.join(hints)}", file=sys.stderr)
    if missing or not alive:
        return 1
    return 0
