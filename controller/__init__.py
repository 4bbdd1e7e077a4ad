"""The control core: stack of tasks, continuity, joint-limit avoidance, stack controller.

One module per concern:

- :mod:`controller.tasks`: tasks (feature rows, posture) and their stacked layout;
- :mod:`controller.task_stack`: the stack as data (in the stack, removed, pending);
- :mod:`controller.law`: the stack law (eq. 6-8) and the removal criteria (eq. 21-27);
- :mod:`controller.avoidance`: the joint-limit cost and its gradient (eq. 37-38);
- :mod:`controller.continuity`: the continuity term at stack events (eq. 12-16);
- :mod:`controller.hqp`: the hierarchical QP of the ``hqp`` variants (the limits as hard
  bounds, the tasks in strict priority);
- :mod:`controller.supervisor`: the stack controller's rules (push, remove, re-insert,
  look-ahead, band growth, exchange, minimum interval, hold, the stall), each switchable;
  :mod:`controller.decisions` what it sees and decides;
- :mod:`controller.smoothing`: the Ruckig stage (jerk-limited joint velocities);
- :mod:`controller.config` / :mod:`controller.events`: the settings and the reports;
- :mod:`controller.servo`: :class:`~controller.servo.ServoController`, the object a loop
  steps, composing the above (usage example at the top of that module);
  :mod:`controller.cycle` what one of its cycles computes;
- :mod:`hal.tools.bench.control`: ``vservo bench control``.

Pure numpy (``scipy.linalg.lapack`` for the stack law's Cholesky and the HQP's QR, quadprog
for its QPs), no I/O: the same
objects run in the simulation loop, the tests and the node.
"""
