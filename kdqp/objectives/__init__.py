"""Objective terms of the step QP: each adds to ``P`` and ``c`` of ``½xᵀPx + cᵀx``."""

from kdqp.objectives.base import Objective
from kdqp.objectives.centering import JointCentering
from kdqp.objectives.manipulability import Manipulability, manipulability, manipulability_gradient
from kdqp.objectives.speed import SlackPenalty, SpeedNorm

__all__ = ["JointCentering", "Manipulability", "Objective", "SlackPenalty", "SpeedNorm",
           "manipulability", "manipulability_gradient"]
