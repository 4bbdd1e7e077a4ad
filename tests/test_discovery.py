"""Finding a running demo (hal.runtime.discovery): the file a demo writes in the user's
runtime folder, read by ``vservo status`` and ``vservo viz`` given no robot and no endpoint.
(That ``vservo status`` finds a real running demo: tests/test_demo_exits.py.)"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
from pathlib import Path

import pytest

from hal.runtime import discovery


@pytest.fixture
def runtime(tmp_path, monkeypatch):
    monkeypatch.setenv("XDG_RUNTIME_DIR", str(tmp_path))
    return tmp_path


def _args(*argv: str) -> argparse.Namespace:
    from hal.runtime.config import add_zenoh_arguments

    parser = argparse.ArgumentParser()
    add_zenoh_arguments(parser)
    parser.set_defaults(robot=None)
    return parser.parse_args(list(argv))


def test_no_demo_means_the_default_robot_and_no_endpoint(runtime):
    args = _args()
    assert discovery.apply_discovery(args, "status") is None
    assert args.robot == "arm" and args.connect == []
    assert not (runtime / "vservo").exists()  # reading creates nothing


def test_a_running_demo_is_found_and_a_gone_one_forgotten(runtime, capsys):
    path = discovery.announce("demo", "tcp/127.0.0.1:7777", runtime / "run", desired=runtime / "run" / "desired.json")
    assert path.parent == runtime / "vservo" and (path.parent.stat().st_mode & 0o777) == 0o700
    gone = subprocess.run([sys.executable, "-c", "import os; print(os.getpid())"], capture_output=True, text=True).stdout.strip()
    stale = runtime / "vservo" / f"demo-{gone}.json"
    stale.write_text(json.dumps({**json.loads(path.read_text()), "pid": int(gone), "started": 1e12}))
    (runtime / "vservo" / "demo-junk.json").write_text("{half")
    args = _args()
    demo = discovery.apply_discovery(args, "status")
    assert demo is not None and demo.pid == os.getpid()
    assert args.robot == "demo" and args.connect == ["tcp/127.0.0.1:7777"]
    assert demo.desired == (runtime / "run" / "desired.json").resolve()
    assert f"found the demo of pid {os.getpid()} (robot 'demo' on tcp/127.0.0.1:7777" in capsys.readouterr().err
    assert not stale.exists()  # its process is gone: removed
    discovery.withdraw(path)
    assert discovery.running_demos() == []


def test_explicit_options_win_and_a_connect_to_the_demo_takes_its_name(runtime):
    path = discovery.announce("demo7", "tcp/127.0.0.1:7777", runtime)
    try:
        args = _args("--robot", "arm2")
        assert discovery.apply_discovery(args, "viz") is None
        assert args.robot == "arm2" and args.connect == []
        args = _args("--connect", "tcp/127.0.0.1:9999")
        assert discovery.apply_discovery(args, "viz") is None
        assert args.robot == "arm" and args.connect == ["tcp/127.0.0.1:9999"]
        args = _args("--connect", "tcp/127.0.0.1:7777")
        assert discovery.apply_discovery(args, "viz").robot == "demo7"
        assert args.robot == "demo7"
    finally:
        discovery.withdraw(path)


def test_the_newest_of_two_demos_and_a_tls_demo_brings_its_certificates(runtime, capsys):
    older = discovery.announce("demo", "tcp/127.0.0.1:1111", runtime)
    record = json.loads(older.read_text())
    newer = runtime / "vservo" / "demo-1.json"  # pid 1 is alive (init): stands for a second demo
    newer.write_text(json.dumps({**record, "pid": 1, "endpoint": "tls/127.0.0.1:2222", "tls": str(runtime / "certs"), "started": record["started"] + 5}))
    try:
        args = _args()
        demo = discovery.apply_discovery(args, "status")
        assert demo.pid == 1 and args.connect == ["tls/127.0.0.1:2222"]
        assert args.tls == runtime / "certs" and args.identity == "monitor"
        assert "1 other demo(s) running" in capsys.readouterr().err
    finally:
        newer.unlink()
        discovery.withdraw(older)


@pytest.mark.skipif(os.getuid() != 0, reason="needs root to give a folder to another user")
def test_a_runtime_folder_of_another_user_is_not_used(runtime):
    folder = runtime / "vservo"
    folder.mkdir(mode=0o700)
    os.chown(folder, 12345, 12345)
    with pytest.raises(discovery.DiscoveryError):
        discovery.announce("demo", "tcp/127.0.0.1:1", runtime)
    assert discovery.running_demos() == []
