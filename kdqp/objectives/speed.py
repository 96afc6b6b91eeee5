"""Weighted joint-speed norm, and the penalty on task slack."""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np

from kdqp.se3 import Array
from kdqp.terms import Cost, Objective, StepContext, zero_cost


class SpeedNorm(Objective):
    """``½ Σ w_i q̇_i²`` over the given variables (the paper's minimum speed norm).

    Args:
        weights: One positive weight per variable it covers, starting at variable
            ``offset``; with all weights 1 the unconstrained optimum is eq. 26.
        offset: Index of the first variable covered.
    """

    constant = True

    def __init__(self, weights: Sequence[float] | Array, offset: int = 0) -> None:
        self.weights = np.asarray(weights, dtype=float)
        self.offset = offset

    def cost(self, context: StepContext) -> Cost:
        """``P = diag(w)`` over the covered variables, ``c = 0``."""
        p, c = zero_cost(context.n_vars)
        n = self.weights.size
        diagonal = p.reshape(-1)[self.offset * (p.shape[0] + 1)::p.shape[0] + 1]
        diagonal[:n] += self.weights
        return Cost(p, c)


class SlackPenalty(SpeedNorm):
    """``½ ρ ‖σ‖²`` on the task slack variables: how hard the task is held when relaxing."""

    def __init__(self, weight: float, count: int, offset: int) -> None:
        super().__init__(np.full(count, weight), offset)
