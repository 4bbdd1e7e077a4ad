"""The tools: :mod:`~hal.tools.cli` (the ``vservo`` command), :mod:`~hal.tools.doctor`,
:mod:`~hal.tools.status` and :mod:`hal.tools.bench` (the harness and one module a
benchmark group).  They sit on top: they may import anything, nothing imports them."""
