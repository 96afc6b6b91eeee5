"""Base class of objective terms."""

from __future__ import annotations

from kdqp.qp.problem import StepContext
from kdqp.se3 import Array


class Objective:
    """A term of the step cost ``½ xᵀ P x + cᵀ x``.

    Attributes:
        constant: Whether the term's contribution depends on no step state (then a
            :class:`~kdqp.qp.problem.QPBuilder` evaluates it once).
    """

    constant: bool = False

    def add_to(self, context: StepContext, p: Array, c: Array) -> None:
        """Add this term's Hessian to ``p`` (n×n) and linear part to ``c`` (n,) in place."""
        raise NotImplementedError
