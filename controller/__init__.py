"""The control core: stack of tasks, continuity, joint-limit avoidance, stack controller.

- :mod:`controller.stack`: the stack law (eq. 6-8) and the removal criteria (eq. 21-27);
- :mod:`controller.avoidance`: the joint-limit cost and its gradient (eq. 37-38);
- :mod:`controller.tasks`: tasks (feature rows, posture);
- :mod:`controller.smoothing`: the Ruckig stage (jerk-limited joint velocities);
- :mod:`controller.servo`: :class:`~controller.servo.ServoController`, the object a loop
  steps (usage example at the top of that module);
- :mod:`hal.tools.bench.control`: ``vservo bench control``.

Pure numpy, no I/O: the same objects run in the simulation loop, the tests and the node.
"""
