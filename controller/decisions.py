"""What the stack controller sees of one cycle and what it decides
(:mod:`controller.supervisor`): :class:`Snapshot`, :class:`Probe`, :class:`Action`,
:class:`Decision`."""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from typing import NamedTuple

import numpy as np

from controller.events import EventKind
from controller.law import RemovalCriteria


class Probe(NamedTuple):
    """The law with a removed task back, for the look-ahead and the exchange: ``stack``
    the names with the task inserted, ``level`` its level, ``qdot_new`` (n,) that law's
    velocity (stack + avoidance), ``sigma_min`` per level, and per level the
    ``jacobians`` (m_i, n), ``errors`` (m_i,) and ``gains`` λ_i [1/s]."""

    stack: tuple[str, ...]
    level: int
    qdot_new: np.ndarray
    sigma_min: tuple[float, ...]
    jacobians: tuple[np.ndarray, ...]
    errors: tuple[np.ndarray, ...]
    gains: tuple[float, ...]


class Snapshot(NamedTuple):
    """What the supervisor sees of one cycle at ``stamp`` [s] (an immutable record).

    ``cost`` V(q) and ``predicted_cost`` V(q + Δt q̇_sent) [units of V]; ``speed``
    ‖q̇_new‖ (stack + avoidance) and ``stack_speed`` ‖q̇‖ of the stack alone [rad/s];
    ``criteria`` of the tasks of ``stack`` (None: none computed); ``stack``/``removed``/
    ``pending`` task names; ``q`` (n,); ``lost`` the reason the features cannot be used
    (None: they can); ``probe(name)`` the :class:`Probe` of ``name`` back in the stack,
    or None when it cannot be evaluated now; ``projected_gradient`` ‖P_k g‖ (dimensionless,
    g of the law, P_k the projector onto the null space of the whole stack): what of the
    avoidance gradient the stack leaves free (0.0, the default: none); ``depth_ahead`` how
    deep the law's prediction q + Δt q̇_new goes into the avoidance band (a fraction of the
    band, 1 = the joint limit, :meth:`controller.avoidance.JointLimitCost.depth_ahead`) and
    ``depth_joint`` its joint (-1: none); ``residual`` ‖e‖ of the whole stack and
    ``bound_joint`` a joint on an active damped bound of the HQP (-1: none), for the
    "stall" trigger; ``choose(pending)`` the online push order's choice (the task and
    why), None for the fixed order.
    """

    stamp: float
    cost: float = 0.0
    predicted_cost: float = 0.0
    speed: float = 0.0
    stack_speed: float = 0.0
    criteria: RemovalCriteria | None = None
    stack: tuple[str, ...] = ()
    removed: tuple[str, ...] = ()
    pending: tuple[str, ...] = ()
    q: np.ndarray | None = None
    lost: str | None = None
    probe: Callable[[str], Probe | None] | None = None
    projected_gradient: float = 0.0
    depth_ahead: float = 0.0
    depth_joint: int = -1
    residual: float = 0.0
    bound_joint: int = -1
    choose: Callable[[tuple[str, ...]], tuple[str, str] | None] | None = None


class Action(NamedTuple):
    """One stack change (or hold/resume) of a decision: ``kind``, ``task`` ("" for
    hold/resume), ``reason`` in words, ``exchange_for`` the task going back in its place
    (a removal made by the exchange rule)."""

    kind: EventKind
    task: str = ""
    reason: str = ""
    exchange_for: str | None = None


@dataclass(frozen=True)
class Decision:
    """The actions to apply this cycle, in order (empty: nothing to do); an exchange is
    the partner's removal then the re-insertion, with one continuity term."""

    actions: tuple[Action, ...] = ()

    def __bool__(self) -> bool:
        return bool(self.actions)

    @property
    def kinds(self) -> tuple[EventKind, ...]:
        return tuple(a.kind for a in self.actions)


NOTHING = Decision()
