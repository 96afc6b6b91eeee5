"""Solving the step QP through qpsolvers, and checking what the backend returns.

Backends are chosen by their qpsolvers name (``daqp`` by default: an exact dual
active-set solver, the fastest here). Tolerances are set per backend so that the
equality residual stays far below :data:`DEFAULT_EQUALITY_TOLERANCE`; every solution
is then checked here (finite, equality residual, bounds, inequalities) because
backends can report success with NaN or with a loose residual. A backend that finds no
solution is asked no more: a feasibility check (a phase-one QP with daqp) tells an
infeasible step (:class:`~kdqp.errors.InfeasibleError`) from a solver failure
(:class:`~kdqp.errors.SolverError`).
"""

from __future__ import annotations

import functools
import math
import time
import warnings
from dataclasses import dataclass
from typing import Any

import daqp
import numpy as np
import qpsolvers

from kdqp.errors import InfeasibleError, SolverError
from kdqp.qp.problem import QuadraticProgram
from kdqp.se3 import Array

#: Largest accepted ``‖A x − b‖∞`` of a solution [rad/s, m/s].
DEFAULT_EQUALITY_TOLERANCE = 1e-9
#: Largest accepted bound or inequality violation of a solution.
BOUND_TOLERANCE = 1e-9

_SETTINGS: dict[str, dict[str, Any]] = {
    "daqp": {"primal_tol": 1e-12},
    "proxqp": {"eps_abs": 1e-12, "eps_rel": 0.0, "max_iter": 100_000},
    "osqp": {"eps_abs": 1e-12, "eps_rel": 0.0, "polishing": True, "max_iter": 200_000,
             "verbose": False},
    "clarabel": {"tol_gap_abs": 1e-12, "tol_gap_rel": 1e-12, "tol_feas": 1e-12},
    "piqp": {"eps_abs": 1e-12, "eps_rel": 0.0},
    "highs": {},
    "quadprog": {},
}


def daqp_settings() -> dict[str, Any]:
    """The settings kdqp gives daqp (beyond its defaults), also used by the compiled step."""
    return dict(_SETTINGS["daqp"])


def available_backends() -> list[str]:
    """qpsolvers backends installed here (names accepted as ``solver.backend``)."""
    return sorted(qpsolvers.available_solvers)


@dataclass
class QPSolution:
    """A checked solution.

    Attributes:
        x: The variables (n,).
        equality_residual: ``‖A x − b‖∞``.
        solve_time: Wall time of the backend call [s].
        backend: Backend name.
    """

    x: Array
    equality_residual: float
    solve_time: float
    backend: str


#: daqp exit flag meaning "primal infeasible".
DAQP_INFEASIBLE = -1


def call_daqp(problem: QuadraticProgram) -> tuple[Array | None, float, int]:
    """daqp through its native API (the same solver qpsolvers calls, without conversions).

    Returns:
        ``(x or None, seconds, exit flag)``; a positive flag means solved.
    """
    n = problem.c.size
    m_in = 0 if problem.h is None else problem.h.size
    if problem.G is None or problem.h is None:
        a, upper_in, lower_in = problem.A, problem.b, problem.b
    else:
        a = np.vstack([problem.G, problem.A])
        upper_in = np.concatenate([problem.h, problem.b])
        lower_in = np.concatenate([np.full(m_in, -1e30), problem.b])
    # daqp reads ±inf as "no bound".
    upper = np.concatenate([problem.ub, upper_in])
    lower = np.concatenate([problem.lb, lower_in])
    sense = _daqp_sense(n + m_in, upper.size)
    start = time.perf_counter()
    x, _, flag, _ = daqp.solve(problem.P, problem.c, a, upper, lower, sense,
                               **_SETTINGS["daqp"])
    elapsed = time.perf_counter() - start
    return (np.asarray(x, dtype=float) if flag > 0 else None), elapsed, int(flag)


@functools.lru_cache(maxsize=64)
def _daqp_sense(inequalities: int, total: int) -> np.ndarray[Any, np.dtype[np.intc]]:
    """daqp's constraint types: bounds and inequalities first, then equalities.

    Shared between calls (daqp reads it only, but needs a writable buffer).
    """
    sense = np.zeros(total, dtype=np.intc)
    sense[inequalities:] = 5  # equality
    return sense


def call_backend(problem: QuadraticProgram, backend: str) -> tuple[Array | None, float]:
    """Run a backend once, unchecked: ``(x or None, seconds)``; exceptions are wrapped."""
    if backend == "daqp":
        x, elapsed, _ = call_daqp(problem)
        return x, elapsed
    return call_qpsolvers(problem, backend)


def call_qpsolvers(problem: QuadraticProgram, backend: str) -> tuple[Array | None, float]:
    """Run a backend through ``qpsolvers.solve_problem``: ``(x or None, seconds)``."""
    lb = problem.lb
    ub = problem.ub
    has_bounds = bool(np.isfinite(lb).any() or np.isfinite(ub).any())
    qp = qpsolvers.Problem(
        problem.P, problem.c, problem.G, problem.h, problem.A, problem.b,
        np.where(np.isfinite(lb), lb, -1e30) if has_bounds else None,
        np.where(np.isfinite(ub), ub, 1e30) if has_bounds else None,
    )
    start = time.perf_counter()
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        try:
            sol = qpsolvers.solve_problem(qp, solver=backend, **_SETTINGS.get(backend, {}))
        except Exception as exc:  # backend-specific failures are wrapped, never leaked
            raise SolverError(f"backend {backend!r} raised {type(exc).__name__}: {exc}",
                              backend=backend, status="exception") from None
    elapsed = time.perf_counter() - start
    if not sol.found or sol.x is None:
        return None, elapsed
    return np.asarray(sol.x, dtype=float), elapsed


def check(problem: QuadraticProgram, x: Array, tolerance: float) -> tuple[str | None, float]:
    """Check a candidate solution; return ``(failure or None, equality residual)``."""
    residual = float(np.abs(problem.A @ x - problem.b).max(initial=0.0))
    if not math.isfinite(residual) or not math.isfinite(float(x.sum())):
        return "non_finite", float("inf")
    if residual > tolerance:
        return "equality_residual", residual
    if (problem.lb - x).max() > BOUND_TOLERANCE or (x - problem.ub).max() > BOUND_TOLERANCE:
        return "bound_violation", residual
    if problem.G is not None and problem.h is not None and np.any(
            problem.G @ x > problem.h + BOUND_TOLERANCE):
        return "inequality_violation", residual
    return None, residual


def feasible(problem: QuadraticProgram) -> bool:
    """Whether the constraints of ``problem`` admit any point (phase-one QP, daqp)."""
    n = problem.c.size
    trial = QuadraticProgram(np.eye(n), np.zeros(n), problem.A, problem.b, problem.lb,
                             problem.ub, problem.G, problem.h)
    x, _, _ = call_daqp(trial)
    return x is not None and check(trial, x, 1e-6)[0] is None


def solve(problem: QuadraticProgram, backend: str = "daqp", *,
          tolerance: float = DEFAULT_EQUALITY_TOLERANCE, step: int | None = None) -> QPSolution:
    """Solve a step QP and check the result.

    Args:
        problem: The QP.
        backend: qpsolvers backend name.
        tolerance: Largest accepted equality residual.
        step: Step index, for error reports.

    Returns:
        The checked solution.

    Raises:
        InfeasibleError: the constraints admit no point.
        SolverError: the backend failed, or its answer fails a check.
    """
    if backend != "daqp" and backend not in qpsolvers.available_solvers:
        raise SolverError(f"unknown QP backend {backend!r}; installed: {available_backends()}",
                          backend=backend, status="unknown_backend", step=step)
    if backend == "daqp":
        x, elapsed, flag = call_daqp(problem)
        infeasible = x is None and flag == DAQP_INFEASIBLE
    else:
        x, elapsed = call_qpsolvers(problem, backend)
        infeasible = x is None and not feasible(problem)
    if x is None:
        if infeasible:
            raise InfeasibleError(f"step {step}: the limits cannot hold together with the task",
                                  step=step, reason="constraints")
        raise SolverError(f"backend {backend!r} found no solution at step {step}",
                          backend=backend, status="not_found", step=step)
    failure, residual = check(problem, x, tolerance)
    if failure is not None:
        raise SolverError(f"backend {backend!r} returned a solution failing the "
                          f"{failure.replace('_', ' ')} check at step {step} "
                          f"(equality residual {residual:.3g})",
                          backend=backend, status=failure, step=step)
    return QPSolution(x, residual, elapsed, backend)
