"""Following a resolved joint path: ``½ w ‖q̇ − q̇_ref‖²_W`` with
``q̇_ref = (q_ref(t_{k+1}) − q_ref(t_k))/dt + λ (q_ref(t_k) − q)``."""

from __future__ import annotations

from collections.abc import Callable

import numpy as np

from kdqp.se3 import Array
from kdqp.terms import Cost, Objective, StepContext, zero_cost


class PathReference(Objective):
    """Asks each step to move along a reference joint path (e.g. the path a retimed task
    was timed on) and to drift back to it at the rate ``λ``, so that redundancy is resolved
    as it was there; with the task equality hard, it acts in the null space only.

    Args:
        reference: ``q_ref(t)`` (K,) → (K × n_joints) [rad] or [m].
        times: The plan's sample times (K,) [s]; step ``k`` runs from ``times[k]``.
        weights: Per joint weights ``W`` (n_joints,).
        weight: ``w``, relative to the speed norm ``½ q̇ᵀ W q̇``.
        gain: ``λ`` [1/s]: how fast a drift from the reference is taken back.
    """

    def __init__(self, reference: Callable[[Array], Array], times: Array, weights: Array,
                 weight: float, gain: float = 5.0) -> None:
        self.weights = np.asarray(weights, dtype=float) * weight
        self.targets = np.asarray(reference(np.asarray(times, dtype=float)))
        self.gain = gain

    def cost(self, context: StepContext) -> Cost:
        """``P = w W``, ``c = −w W q̇_ref`` on the joint speeds."""
        p, c = zero_cost(context.n_vars)
        n = self.weights.size
        p.reshape(-1)[: n * (context.n_vars + 1): context.n_vars + 1] += self.weights
        c[:n] += self.linear(context.step, context.q, context.dt)
        return Cost(p, c)

    def linear(self, step: int, q: Array, dt: float) -> Array:
        """The cost's linear part ``c = −w W q̇_ref`` (n_joints,) of step ``step`` from
        joint values ``q`` (n_joints,) over ``dt`` [s] (its Hessian is ``w W``,
        :attr:`weights`)."""
        k = min(step, len(self.targets) - 2)
        here = self.targets[k]
        goal = (self.targets[k + 1] - here) / dt + self.gain * (here - q[: self.weights.size])
        return -(self.weights * goal)
