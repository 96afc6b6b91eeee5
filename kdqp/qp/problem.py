"""The step QP and how it is assembled from the records of objective and constraint terms.

The terms and their records are defined in :mod:`kdqp.terms`. :func:`build_qp` (and
:class:`QPBuilder`, which reuses the terms that do not change between steps) only stacks
them around the Kirchhoff–Davies equality; :func:`kdqp.qp.solve.solve` solves the result.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass, field

import numpy as np

from kdqp.se3 import Array
from kdqp.terms import Constraint, Objective, StepContext

__all__ = ["QPBuilder", "QuadraticProgram", "build_qp", "stacked_inequalities"]


@dataclass
class QuadraticProgram:
    """Dense QP ``min ½xᵀPx + cᵀx  s.t.  Ax = b, Gx ≤ h, lb ≤ x ≤ ub``."""

    P: Array
    c: Array
    A: Array
    b: Array
    lb: Array
    ub: Array
    G: Array | None = None
    h: Array | None = None
    #: Which term gave the rows of G, in order: ``(constraint, context, row count)``.
    sources: list[tuple[Constraint, StepContext, int]] = field(default_factory=list)

    @property
    def labels(self) -> list[str]:
        """Name of every row of ``G`` (built on demand: off the per-step path)."""
        out: list[str] = []
        for con, context, count in self.sources:
            out.extend(con.labels(context) or [type(con).__name__] * count)
        return out


def build_qp(context: StepContext, objectives: Sequence[Objective],
             constraints: Sequence[Constraint], a_eq: Array, b_eq: Array) -> QuadraticProgram:
    """Stack objective and constraint terms around the equality ``a_eq x = b_eq``.

    Args:
        context: The step's state.
        objectives: Terms adding to ``P`` and ``c``.
        constraints: Terms giving bounds or rows of ``G x ≤ h``.
        a_eq: Equality matrix (m × n_vars).
        b_eq: Equality right-hand side (m,).

    Returns:
        The assembled :class:`QuadraticProgram`.
    """
    return QPBuilder(objectives, constraints).build(context, a_eq, b_eq)


class QPBuilder:
    """Assembles the QPs of successive steps from fixed lists of terms.

    Terms marked ``constant`` (their contribution depends on no step state, e.g. the
    speed norm or the speed limits) are evaluated once per variable count and reused;
    the others are evaluated at every step. The QPs it returns may share ``P``, ``c``,
    ``lb`` and ``ub`` with each other: treat them as read-only (backends only read them;
    ``tests/qp/test_qp.py`` checks that solving leaves them unchanged).

    Args:
        objectives: Terms adding to ``P`` and ``c``.
        constraints: Terms giving bounds or rows of ``G x ≤ h``.
    """

    def __init__(self, objectives: Sequence[Objective],
                 constraints: Sequence[Constraint]) -> None:
        self.objectives = list(objectives)
        self.constraints = list(constraints)
        self._varying_objectives = [t for t in self.objectives if not t.constant]
        self._varying_constraints = [t for t in self.constraints if not t.constant]
        self._fixed: dict[int, tuple[Array, Array, Array, Array]] = {}

    def _constant_part(self, context: StepContext) -> tuple[Array, Array, Array, Array]:
        """``(P, c, lb, ub)`` of the constant terms for ``context.n_vars`` variables."""
        n = context.n_vars
        fixed = self._fixed.get(n)
        if fixed is None:
            p, c = np.zeros((n, n)), np.zeros(n)
            lb, ub = np.full(n, -np.inf), np.full(n, np.inf)
            for term in self.objectives:
                if term.constant:
                    cost = term.cost(context)
                    p += cost.P
                    c += cost.c
            for con in self.constraints:
                if con.constant:
                    bounds = con.bounds(context)
                    if bounds is not None:
                        np.maximum(lb, bounds.lower, out=lb)
                        np.minimum(ub, bounds.upper, out=ub)
            fixed = self._fixed[n] = (p, c, lb, ub)
        return fixed

    def build(self, context: StepContext, a_eq: Array, b_eq: Array) -> QuadraticProgram:
        """The QP of one step.

        Args:
            context: The step's state.
            a_eq: Equality matrix (m × n_vars).
            b_eq: Equality right-hand side (m,).

        Returns:
            The assembled :class:`QuadraticProgram`.
        """
        p, c, lb, ub = self._constant_part(context)
        if self._varying_objectives:
            p, c = p.copy(), c.copy()
            for term in self._varying_objectives:
                cost = term.cost(context)
                p += cost.P
                c += cost.c
        for con in self._varying_constraints:  # constant terms have no inequalities
            bounds = con.bounds(context)
            if bounds is not None:  # new arrays: the constant ones are shared
                lb, ub = np.maximum(lb, bounds.lower), np.minimum(ub, bounds.upper)
        g, h, sources = stacked_inequalities(self._varying_constraints, context)
        return QuadraticProgram(p, c, a_eq, b_eq, lb, ub, g, h, sources)


def stacked_inequalities(constraints: Sequence[Constraint], context: StepContext
                         ) -> tuple[Array | None, Array | None,
                                    list[tuple[Constraint, StepContext, int]]]:
    """The rows ``G x ≤ h`` of the terms at a step, stacked in their order
    (``(None, None, [])`` when there are none), and which term gave how many rows."""
    g_rows: list[Array] = []
    h_rows: list[Array] = []
    sources: list[tuple[Constraint, StepContext, int]] = []
    for con in constraints:
        ineq = con.inequalities(context)
        if ineq is not None and ineq.rows:
            g_rows.append(ineq.G)
            h_rows.append(ineq.h)
            sources.append((con, context, ineq.rows))
    if not g_rows:
        return None, None, sources
    g = g_rows[0] if len(g_rows) == 1 else np.vstack(g_rows)
    h = h_rows[0] if len(h_rows) == 1 else np.concatenate(h_rows)
    return g, h, sources
