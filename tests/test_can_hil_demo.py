"""The two-process HIL demo on the CAN path: ``vservo demo --backend can`` starts
``vservo can-bus``, ``vservo emulate-arm --camera analytic`` (the emulated CiA 402 drives on
the MuJoCo joints, publishing the eye-in-hand camera over Zenoh), ``vservo hal --backend can
--can-interface remote``, vision and the controller, each in its own process, and the whole
method converges through the CAN driver and the emulated drives."""

from __future__ import annotations

import json
import subprocess
import sys

import pytest

pytestmark = [pytest.mark.hil, pytest.mark.multiproc, pytest.mark.slow]


def test_the_demo_converges_on_the_can_path(tmp_path):
    from sim.experiments.replay import check

    run_dir = tmp_path / "run"
    proc = subprocess.run(
        [sys.executable, "-m", "hal.tools.cli", "demo", "--backend", "can", "--camera", "analytic", "--json", "--no-figures",
         "--run-dir", str(run_dir), "--timeout", "150"],
        capture_output=True, text=True, timeout=400,
    )  # fmt: skip
    logs = "\n".join(f"--- {p.name}\n{p.read_text()[-1500:]}" for p in sorted(run_dir.glob("*.log")))
    assert proc.returncode == 0, proc.stdout[-3000:] + proc.stderr[-3000:] + logs
    summary = json.loads(proc.stdout)
    print(f"CAN demo: converged={summary['converged']} final error {summary['final_error']:.2e} in {summary['duration_s']} s")
    assert summary["converged"] is True and summary["final_error"] < 2e-3
    assert summary["backend"] == "can"
    # every program came up and stopped cleanly, the bus and the emulated arm included
    assert set(summary["exit_codes"]) == {"can-bus", "emulate-arm", "hal", "vision", "controller"}, summary["exit_codes"]
    assert all(code == 0 for code in summary["exit_codes"].values()), summary["exit_codes"]
    pushes = [e["task"] for e in summary["events"] if e["kind"] == "push"]
    assert pushes == ["centre", "alpha", "area", "third_order"], summary["events"]
    # the HAL drove the CAN arm (not a MuJoCo one of its own) and the camera came from the emulator
    hal_log = (run_dir / "hal.log").read_text()
    assert "CAN supervision relaxed" in hal_log and "arm fault" not in hal_log, hal_log[-2000:]
    assert "camera analytic on vservo/demo/camera/" in (run_dir / "emulate-arm.log").read_text()
    info, problems = check(run_dir)
    assert problems == [], problems
    topics = {t: c["messages"] for t, c in info["channels"].items()}
    assert topics["/joints/state"] > 500 and topics["/camera/dots"] > 100 and topics["/vision/features"] > 100, topics
