"""The ``vservo`` command line and ``vservo doctor``."""

import json
import subprocess
import sys

import pytest

from hal import __version__
from hal.tools.cli import SUBCOMMANDS, main
from hal.tools.doctor import check_dependency, run_checks


def run_vservo(*args, prelude=""):
    code = f"{prelude}\nimport sys\nfrom hal.tools.cli import main\nsys.exit(main({list(args)!r}))"
    return subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120)


def test_version(capsys):
    with pytest.raises(SystemExit) as exc:
        main(["--version"])
    assert exc.value.code == 0
    assert capsys.readouterr().out.strip() == f"vservo {__version__}"


def test_no_command_prints_help_and_fails(capsys):
    assert main([]) == 2
    assert "doctor" in capsys.readouterr().out


def test_every_subcommand_module_has_the_entry_points():
    import importlib

    for name, (module_name, _help) in SUBCOMMANDS.items():
        module = importlib.import_module(module_name)
        assert callable(module.add_arguments), name
        assert callable(module.run), name


def test_doctor_passes_on_this_machine():
    proc = run_vservo("doctor", "--json")
    assert proc.returncode == 0, proc.stdout + proc.stderr
    report = json.loads(proc.stdout)
    assert report["ok"] is True
    names = {c["name"] for c in report["checks"]}
    assert {"python", "numpy", "mujoco", "ruckig", "eclipse-zenoh", "zenoh on loopback", "offscreen rendering",
            "compiled vision"} <= names


def test_doctor_reports_vision_built_without_compiler_as_a_warning():
    proc = run_vservo("doctor", "--no-render", prelude="import sys; sys.modules['vision._frame_math'] = None")
    assert proc.returncode == 0, proc.stdout
    line = next(l for l in proc.stdout.splitlines() if "compiled vision" in l)
    assert line.startswith("warn") and "vision._frame_math not built" in line and "_window_moments" not in line
    assert "apt-get install -y gcc" in proc.stdout


def test_doctor_reports_a_missing_dependency_with_a_fix():
    # sys.modules[name] = None makes "import ruckig" fail as if it were not installed.
    proc = run_vservo("doctor", "--no-render", prelude="import sys; sys.modules['ruckig'] = None")
    assert proc.returncode == 1
    line = next(l for l in proc.stdout.splitlines() if "ruckig" in l and "FAIL" in l)
    assert "cannot import 'ruckig'" in line
    assert "pip install 'ruckig'" in proc.stdout
    assert "1 required check(s) failed" in proc.stdout


def test_doctor_reports_missing_rendering_as_a_warning_not_a_failure():
    proc = subprocess.run(
        [sys.executable, "-c", "import sys; from hal.tools.cli import main; sys.exit(main(['doctor']))"],
        capture_output=True,
        text=True,
        timeout=120,
        env={**__import__("os").environ, "MUJOCO_GL": "osmesa"},
    )
    assert proc.returncode == 0, proc.stdout
    line = next(l for l in proc.stdout.splitlines() if "offscreen rendering" in l)
    assert line.startswith("warn") and "analytic" in line
    assert "all required checks passed" in proc.stdout


def test_check_dependency_of_an_absent_module():
    r = check_dependency("not-a-real-distribution", "not_a_real_module_vservo")
    assert not r.ok and "not_a_real_module_vservo" in r.detail and "pip install" in r.fix


def test_run_checks_without_render_lists_every_dependency():
    results = run_checks(render=False)
    assert all(r.ok for r in results), [r for r in results if not r.ok]


def test_docs_cli_md_holds_the_shared_options_table_as_the_programs_define_it():
    """docs/cli.md's tables are what ``python -m hal.tools.flags`` prints from the programs'
    own parsers: every option two programs share has one meaning, and a reason where the
    defaults differ; no meaning or reason is written for an option that is not shared."""
    from pathlib import Path

    from hal.tools.flags import DEFAULT_REASONS, MEANINGS, shared_options, tables

    shared, aliases = shared_options()
    assert not [o for o in shared if o not in MEANINGS], "a shared option without its meaning in hal/tools/flags.py"
    differ = {o for o, d in shared.items() if len(set(d.values())) > 1}
    assert differ == set(DEFAULT_REASONS), (differ ^ set(DEFAULT_REASONS))
    assert set(MEANINGS) <= set(shared) | {o for d in aliases.values() for o in d.values()}
    doc = (Path(__file__).resolve().parents[1] / "docs" / "cli.md").read_text()
    assert tables() in doc, "docs/cli.md is not up to date: python -m hal.tools.flags"
