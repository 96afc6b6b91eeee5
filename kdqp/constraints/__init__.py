"""Constraint terms of the step QP: each gives :class:`~kdqp.terms.Bounds` or
:class:`~kdqp.terms.Inequalities` (the base class is :class:`kdqp.terms.Constraint`)."""

from kdqp.constraints.limits import PositionLimit, VelocityLimit
from kdqp.terms import Constraint

__all__ = ["Constraint", "PositionLimit", "VelocityLimit"]
