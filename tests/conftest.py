"""Shared pytest configuration.

Test layers (markers, see pyproject.toml): unmarked tests are pure math and
codecs; ``sim`` closed loop on MuJoCo; ``hil`` CAN driver against emulated
drives on python-can's virtual bus; ``multiproc`` real programs over Zenoh on
loopback; ``docs`` the docs' commands run as written; ``slow`` anything that takes
more than a few seconds.
"""

import os

# MuJoCo reads MUJOCO_GL when it is first imported: choose EGL (software Mesa on
# headless machines) before any test imports it.
os.environ.setdefault("MUJOCO_GL", "egl")
