"""Base class of constraint terms."""

from __future__ import annotations

from kdqp.qp.problem import StepContext
from kdqp.se3 import Array


class Constraint:
    """A family of hard constraints on the step's variables ``x``.

    Subclasses override :meth:`bounds` (box constraints ``lb ≤ x ≤ ub``) and/or
    :meth:`inequalities` (rows ``G x ≤ h``). Both default to ``None`` (nothing).

    Attributes:
        constant: Whether the bounds depend on no step state but the variable count (then
            a :class:`~kdqp.qp.problem.QPBuilder` evaluates them once); such a term has
            no inequalities.
    """

    constant: bool = False

    def bounds(self, context: StepContext) -> tuple[Array, Array] | None:
        """Box constraints ``(lb, ub)``, each (n_vars,), ``±inf`` where unbounded."""
        return None

    def inequalities(self, context: StepContext) -> tuple[Array, Array] | None:
        """Rows ``(G, h)`` of ``G x ≤ h``: (m × n_vars, m)."""
        return None

    def labels(self, context: StepContext) -> list[str] | None:
        """Optional name of each inequality row (for diagnostics)."""
        return None
