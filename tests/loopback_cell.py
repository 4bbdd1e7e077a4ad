"""The programs of a multi-process test on loopback, for the tests that run ``vservo hal``,
``vservo vision`` and controllers as separate processes (``tests/test_zenoh_programs.py``,
``tests/test_ownership.py``).

:class:`LoopbackCell` starts ``vservo hal`` (analytic camera, listening on a free
``tcp/127.0.0.1`` port) and waits for its first status through a watcher session, then
starts ``vservo vision``; controllers are started by the test. :func:`cells` is the body of a
fixture that makes cells and closes every one at the end of the test.
"""

from __future__ import annotations

from contextlib import contextmanager

import numpy as np
import zenoh

from hal.runtime.config import make_config
from hal.runtime.keys import Keys
from hal.runtime.processes import Program, Watcher, free_tcp_port

#: the goal pose the tests teach (``desired_file`` in tests/conftest.py) [rad]
Q_GOAL = np.array([-1.5708, -1.5708, 1.5708, -1.5708, -1.5708, 0.0])
#: a start off the goal on every joint, from which the method converges [rad]
Q_START = Q_GOAL + np.array([0.3, 0.15, -0.25, 0.2, -0.15, 0.8])


class LoopbackCell:
    """hal + vision on loopback under robot name ``robot``, and a watcher session on the joint
    state, the HAL's and the controller's status and ``watch_keys``; ``hal_args`` are added
    to the HAL's command line. Every program gets ``--robot``; :meth:`close` stops them, the
    last started first."""

    def __init__(self, tmp_path, desired, robot: str, q_start, *, hal_args=(), watch_keys=()) -> None:
        self.tmp, self.desired, self.keys = tmp_path, str(desired), Keys(robot)
        self.endpoint = f"tcp/127.0.0.1:{free_tcp_port()}"
        self.common = ["--robot", robot]
        self.programs: dict[str, Program] = {}
        self.start("hal", ["hal", "--camera", "analytic", *hal_args, "--q-start", *map(str, q_start), "--listen", self.endpoint])
        self.session = zenoh.open(make_config(connect=[self.endpoint]))
        k = self.keys
        self.watch = Watcher(self.session, [k.joint_state, k.hal_status, k.controller_status, *watch_keys])
        assert self.watch.wait_for(lambda: self.watch.latest(k.hal_status) is not None, 40), self.programs["hal"].log_tail()
        self.start("vision", ["vision", "--desired", self.desired, "--connect", self.endpoint])

    def start(self, name: str, argv: list[str]) -> Program:
        self.programs[name] = Program(name, [*argv, *self.common], self.tmp)
        return self.programs[name]

    def controller(self, name: str = "controller", *extra: str) -> Program:
        """Start ``vservo controller`` (gain 1) as program ``name``, with ``extra`` arguments."""
        return self.start(name, ["controller", "--desired", self.desired, "--gain", "1.0", "--connect", self.endpoint, *extra])

    def logs(self) -> str:
        return "\n".join(f"--- {n}\n{p.log_tail(15)}" for n, p in self.programs.items())

    def close(self) -> None:
        for p in reversed(list(self.programs.values())):
            if p.alive():
                p.stop()
        self.watch.close()
        self.session.close()


@contextmanager
def cells(cls, tmp_path, desired):
    """``make(*args, **kw)``: a new ``cls(tmp_path, desired, *args, **kw)``; every cell made is
    closed on exit."""
    made = []

    def make(*args, **kw):
        made.append(cls(tmp_path, desired, *args, **kw))
        return made[-1]

    try:
        yield make
    finally:
        for c in made:
            c.close()
