"""Constraint terms of the step QP: each gives :class:`~kdqp.terms.Bounds` or
:class:`~kdqp.terms.Inequalities` (the base class is :class:`kdqp.terms.Constraint`)."""

from kdqp.constraints.limits import AccelerationLimit, JerkLimit, PositionLimit, VelocityLimit
from kdqp.terms import Constraint

__all__ = ["AccelerationLimit", "Constraint", "JerkLimit", "PositionLimit", "VelocityLimit"]
