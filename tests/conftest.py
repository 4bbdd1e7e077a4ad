"""Shared pytest configuration.

Test layers (markers, see pyproject.toml): unmarked tests are pure math and
codecs; ``sim`` closed loop on MuJoCo; ``hil`` CAN driver against emulated
drives on python-can's virtual bus; ``multiproc`` real programs over Zenoh on
loopback; ``docs`` the docs' commands run as written; ``slow`` anything that takes
more than a few seconds.
"""

import os

import pytest

# MuJoCo reads MUJOCO_GL when it is first imported: choose EGL (software Mesa on
# headless machines) before any test imports it.
os.environ.setdefault("MUJOCO_GL", "egl")


@pytest.fixture(scope="module")
def desired_file(tmp_path_factory):
    """``desired.json`` taught at :data:`loopback_cell.Q_GOAL` with the analytic camera, once per
    test module."""
    from loopback_cell import Q_GOAL
    from sim.experiments.demo import teach_goal

    d = tmp_path_factory.mktemp("desired")
    teach_goal(Q_GOAL, "analytic", d)
    return d / "desired.json"
