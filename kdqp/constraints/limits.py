"""Joint speed limits and joint position limits turned into speed bounds over a step."""

from __future__ import annotations

import numpy as np

from kdqp.terms import Bounds, Constraint, StepContext


class VelocityLimit(Constraint):
    """``−v_max ≤ q̇ ≤ v_max`` for every robot joint [rad/s] or [m/s]."""

    constant = True

    def bounds(self, context: StepContext) -> Bounds:
        """``±v_max`` on the robot joints' speeds, unbounded elsewhere."""
        vmax = context.joint_limits()[2]
        lb = np.full(context.n_vars, -np.inf)
        ub = np.full(context.n_vars, np.inf)
        lb[: vmax.size] = -vmax
        ub[: vmax.size] = vmax
        return Bounds(lb, ub)


class PositionLimit(Constraint):
    """Keep ``lower ≤ q + q̇ dt ≤ upper`` closing at most ``gain`` of the margin per step.

    Bounds ``gain (lower − q)/dt ≤ q̇ ≤ gain (upper − q)/dt`` (as in pink and mink).

    Args:
        gain: Share of the distance to a limit allowed per step, in (0, 1].
    """

    def __init__(self, gain: float = 0.95) -> None:
        if not 0.0 < gain <= 1.0:
            raise ValueError("gain must lie in (0, 1]")
        self.gain = gain

    def bounds(self, context: StepContext) -> Bounds:
        """Speed bounds keeping the joints inside their position limits over the step."""
        lower, upper, _ = context.joint_limits()
        scale = self.gain / context.dt
        lb = np.minimum((lower - context.q) * scale, 0.0)
        ub = np.maximum((upper - context.q) * scale, 0.0)
        extra = context.n_vars - lower.size
        if extra:
            lb = np.concatenate([lb, np.full(extra, -np.inf)])
            ub = np.concatenate([ub, np.full(extra, np.inf)])
        return Bounds(lb, ub)
