"""Joint-limit centering: a linear cost pushing joints toward the middle of their range."""

from __future__ import annotations

import numpy as np

from kdqp.terms import Cost, Objective, StepContext, zero_cost


class JointCentering(Objective):
    """Gradient-projection term for ``H(q) = ½ Σ ((q_i − m_i)/r_i)²``.

    Adds ``c += k ∇H`` so that, within the null space of the task, the speeds descend
    ``H``: ``m_i`` is the middle of joint ``i``'s range and ``r_i`` its half-width
    (joints without finite limits are skipped).

    Args:
        gain: ``k`` [1/s].
    """

    def __init__(self, gain: float) -> None:
        self.gain = gain

    def cost(self, context: StepContext) -> Cost:
        """``c = k ∇H`` on the robot joints, ``P = 0``."""
        p, c = zero_cost(context.n_vars)
        lower, upper, _ = context.joint_limits()
        finite = np.isfinite(lower) & np.isfinite(upper) & (upper > lower)
        with np.errstate(invalid="ignore"):  # −inf + inf on unlimited joints, masked out
            mid = np.where(finite, 0.5 * (lower + upper), 0.0)
            half = np.where(finite, 0.5 * (upper - lower), 1.0)
        grad = np.where(finite, (context.q - mid) / half**2, 0.0)
        c[: grad.size] += self.gain * grad
        return Cost(p, c)
