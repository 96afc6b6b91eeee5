"""Singularity dodging: the gradient of Yoshikawa's manipulability from screw derivatives."""

from __future__ import annotations

import numpy as np

from kdqp.robot import Robot
from kdqp.se3 import Array
from kdqp.terms import Cost, Objective, StepContext, zero_cost


def manipulability(screws_in_world: Array) -> float:
    """Yoshikawa's measure ``w = sqrt(det(J Jᵀ))`` of a 6×n screw matrix (n ≥ 6)."""
    return float(np.sqrt(max(np.linalg.det(screws_in_world @ screws_in_world.T), 0.0)))


def manipulability_gradient(robot: Robot, screws_in_world: Array) -> Array:
    """``∂w/∂q`` (n,), from ``∂$_j/∂q_i = [$_i, $_j]`` (i < j).

    ``∂w/∂q_i = w · tr(J⁺ ∂J/∂q_i)`` with ``J⁺ = Jᵀ(JJᵀ)⁻¹``.
    """
    jac = screws_in_world
    gram = jac @ jac.T
    w = float(np.sqrt(max(np.linalg.det(gram), 0.0)))
    pinv = jac.T @ np.linalg.inv(gram)  # n×6
    deriv = robot.screw_derivatives(jac)  # n(i)×6×n(j)
    return w * np.einsum("jk,ikj->i", pinv, deriv)


class Manipulability(Objective):
    """Adds ``c −= k ∇w`` per robot so the null-space motion climbs manipulability.

    Args:
        gain: ``k``.
    """

    def __init__(self, gain: float) -> None:
        self.gain = gain

    def cost(self, context: StepContext) -> Cost:
        """``c = −k ∇w`` per robot of six or more joints, ``P = 0``."""
        p, c = zero_cost(context.n_vars)
        for robot, screws, sl in zip(context.robots, context.screws, context.robot_slices,
                                     strict=True):
            if robot.dof >= 6:
                c[sl] -= self.gain * manipulability_gradient(robot, screws)
        return Cost(p, c)
