"""Joint speed limits and joint position limits turned into speed bounds over a step."""

from __future__ import annotations

import numpy as np

from kdqp.constraints.base import Constraint
from kdqp.qp.problem import StepContext
from kdqp.se3 import Array


class VelocityLimit(Constraint):
    """``−v_max ≤ q̇ ≤ v_max`` for every robot joint [rad/s] or [m/s]."""

    def __init__(self) -> None:
        self._cache: tuple[Array, Array, Array] | None = None

    def bounds(self, context: StepContext) -> tuple[Array, Array]:
        vmax = context.joint_limits()[2]
        cache = self._cache
        if cache is None or cache[0] is not vmax or cache[1].size != context.n_vars:
            lb = np.full(context.n_vars, -np.inf)
            ub = np.full(context.n_vars, np.inf)
            lb[: vmax.size] = -vmax
            ub[: vmax.size] = vmax
            cache = self._cache = (vmax, lb, ub)
        return cache[1], cache[2]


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

    def bounds(self, context: StepContext) -> tuple[Array, Array]:
        lower, upper, _ = context.joint_limits()
        n = lower.size
        lb = np.full(context.n_vars, -np.inf)
        ub = np.full(context.n_vars, np.inf)
        scale = self.gain / context.dt
        np.minimum(scale * (lower - context.q), 0.0, out=lb[:n])
        np.maximum(scale * (upper - context.q), 0.0, out=ub[:n])
        return lb, ub
