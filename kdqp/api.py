"""``kdqp.plan``: a planning request in, a plan result out (compile, start, run, report)."""

from __future__ import annotations

from typing import Any

from kdqp.collision import collision_terms
from kdqp.compile import PlanProblem, compile_request
from kdqp.diagnostics import to_result
from kdqp.planner import Planner, ProgressCallback
from kdqp.schemas import PlanRequest, PlanResult
from kdqp.start import start_configuration

__all__ = ["plan", "planner_of", "run_problem"]


def plan(request: PlanRequest | dict[str, Any], *,
         progress: ProgressCallback | None = None) -> PlanResult:
    """Plan joint trajectories for a request.

    Args:
        request: A :class:`~kdqp.schemas.PlanRequest` or its JSON-compatible dict.
        progress: Optional callback ``(done_samples, total_samples)``.

    Returns:
        The :class:`~kdqp.schemas.PlanResult`: ``status`` ``"ok"``, or ``"infeasible"`` /
        ``"solver_failed"`` with ``failed_step`` and the partial trajectory.

    Raises:
        RequestError: invalid input, naming the field (``JointLimitError`` for a ``q0``
            outside the limits).
        UnreachableError: no start configuration reaches the task at its first sample.
    """
    return run_problem(compile_request(request), progress=progress)


def planner_of(problem: PlanProblem) -> Planner:
    """The planner of a compiled problem, with its collision terms."""
    constraints, objectives = collision_terms(problem.scene, problem.system, problem.collision)
    return Planner(problem.system, problem.solver, problem.times, problem.weights,
                   constraints, objectives)


def run_problem(problem: PlanProblem, *, progress: ProgressCallback | None = None
                ) -> PlanResult:
    """Plan a compiled problem (:func:`kdqp.compile.compile_request`).

    Raises:
        UnreachableError: no start configuration reaches the task at its first sample.
    """
    q0 = start_configuration(problem.system, problem.q0)
    out = planner_of(problem).run(q0, progress)
    return to_result(problem, out)
