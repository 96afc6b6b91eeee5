"""Objective terms of the step QP: each gives a :class:`~kdqp.terms.Cost` of
``½xᵀPx + cᵀx`` (the base class is :class:`kdqp.terms.Objective`)."""

from kdqp.objectives.centering import JointCentering
from kdqp.objectives.manipulability import Manipulability, manipulability, manipulability_gradient
from kdqp.objectives.reference import PathReference
from kdqp.objectives.speed import SlackPenalty, SpeedNorm
from kdqp.terms import Objective

__all__ = ["JointCentering", "Manipulability", "Objective", "PathReference", "SlackPenalty",
           "SpeedNorm",
           "manipulability", "manipulability_gradient"]
