"""Constraint terms of the step QP: each gives bounds or rows of ``G x ≤ h``."""

from kdqp.constraints.base import Constraint
from kdqp.constraints.limits import PositionLimit, VelocityLimit

__all__ = ["Constraint", "PositionLimit", "VelocityLimit"]
