"""What one cycle of :class:`controller.servo.ServoController` computes and knows: the law of
a stack (:class:`Law`), the cycle's shared evaluations and probes (:class:`Cycle`), and the
avoidance's read-out (:class:`AvoidanceReadout`)."""

from __future__ import annotations

from typing import TYPE_CHECKING, NamedTuple

import numpy as np

from controller.hqp import HQPSolution
from controller.inputs import ControlInputs
from controller.law import StackSolution
from controller.supervisor import Probe
from controller.tasks import StackedTasks

if TYPE_CHECKING:
    from controller.servo import ServoController


class AvoidanceReadout(NamedTuple):
    """The avoidance of the last cycle's law (:attr:`ServoController.avoidance`), read-only.

    ``gradient`` g (n,) of eq. 38 the law used (dimensionless; that of the widened band while
    a task is out); ``projected_gradient`` P_k g (n,), P_k the projector onto the null space
    of the whole stack (eq. 19 before the gain κ; P_0 = I for an empty stack), so
    ‖P_k g‖ <= ‖g‖; ``band`` ρ (n,) per joint: the fraction of each range, at both ends,
    where the law's avoidance acts (the fixed ρ, or the band widened by ``band_growth``)."""

    gradient: np.ndarray
    projected_gradient: np.ndarray
    band: np.ndarray


class Law(NamedTuple):
    """The law at one stamp for one stack (``solution`` None for an empty stack)."""

    layout: StackedTasks
    qdot_new: np.ndarray  # stack + avoidance, without the continuity term
    solution: StackSolution | None
    jacobian: np.ndarray | None  # stacked J (M, n)
    error: np.ndarray | None  # stacked e (M,)
    bounded: HQPSolution | None = None  # the HQP variants' solution (its active bounds)

    def task_arrays(self) -> list[tuple[np.ndarray, np.ndarray]]:
        """(e_i, J_i) per level."""
        return [(self.error[b], self.jacobian[b]) for b in self.layout.bounds]


class Cycle:
    """What one step knows: its inputs, the shared (s, L @ camera_jacobian) of the feature
    tasks, the (e, J) of the other tasks evaluated so far, and the probes made."""

    __slots__ = ("cache", "controller", "inputs", "probes", "shared")

    def __init__(self, controller: ServoController, inputs: ControlInputs) -> None:
        self.controller = controller
        self.inputs = inputs
        self.shared = None
        self.cache: dict[str, tuple[np.ndarray, np.ndarray]] = {}
        self.probes: dict[str, Probe | None] | None = None  # made on the first probe

    def probe(self, name: str) -> Probe | None:
        """The snapshot's ``probe``: the law with removed task ``name`` back (once a cycle)."""
        if self.probes is None:
            self.probes = {}
        if name not in self.probes:
            self.probes[name] = self.controller._probe(name, self)
        return self.probes[name]
