"""``kdqp.plan``: a planning request in, a plan result out (compile, start, run, report)."""

from __future__ import annotations

import dataclasses
from collections.abc import Sequence
from typing import Any

import numpy as np

from kdqp.collision import collision_terms
from kdqp.compile import PlanProblem, compile_request
from kdqp.diagnostics import to_result
from kdqp.objectives import PathReference
from kdqp.planner import Planner, PlanOutput, ProgressCallback
from kdqp.schemas import PlanRequest, PlanResult
from kdqp.se3 import Array
from kdqp.start import solve_start
from kdqp.terms import Objective
from kdqp.timing import (
    LIMIT_SHARES,
    MAX_TIMINGS,
    TimingError,
    export_excess,
    export_note,
    export_ratio,
    fitted_timing,
    keeps_pace,
    next_share,
    path_of,
    retime,
    slowed_to_export,
    tightened,
    time_path,
)

__all__ = ["REFERENCE_WEIGHT", "plan", "planner_of", "run_problem"]

#: Weight of the joint path a retimed task was timed on, against the speed norm [s²]: its
#: plan keeps that path's redundancy resolution (and so the timing's joint motion).
REFERENCE_WEIGHT = 1e3
#: Plans of a ``given`` task with lowered limits at most, while its export passes them.
GIVEN_RETRIES = 3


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


def planner_of(problem: PlanProblem, objectives: Sequence[Objective] = ()) -> Planner:
    """The planner of a compiled problem, with its collision terms (and ``objectives``)."""
    constraints, costs = collision_terms(problem.scene, problem.system, problem.collision)
    return Planner(problem.system, problem.solver, problem.times, problem.weights,
                   constraints, [*costs, *objectives])


def run_problem(problem: PlanProblem, *, progress: ProgressCallback | None = None
                ) -> PlanResult:
    """Plan a compiled problem (:func:`kdqp.compile.compile_request`).

    Raises:
        UnreachableError: no start configuration reaches the task at its first sample.
        LimitError: a retimed task (timing ``optimal`` or ``scaled``) needs more samples
            than the problem's ``max_samples``.
    """
    q0 = solve_start(problem)
    if problem.timing.mode == "given":
        return _run_given(problem, q0, progress)
    return _run_timed(problem, q0, progress)


def _run_given(problem: PlanProblem, q0: Array, progress: ProgressCallback | None,
               delay: float | None = None) -> PlanResult:
    """The plan at the given times; while its export, interpolated as a controller does,
    passes a speed, acceleration or jerk limit, planned again with those limits lowered
    by the excess (:func:`kdqp.timing.tightened`, at most :data:`GIVEN_RETRIES` times).
    Results are measured against the problem's own limits. When no lowering gets there
    (the lowered limits cannot follow the task), the ``ok`` plan whose export passes them
    least, its message naming the excess."""
    result = to_result(problem, planner_of(problem).run(q0, progress), delay=delay)
    excess = export_excess(problem, result)
    best, planned = (result, excess), problem
    for _ in range(GIVEN_RETRIES):
        lower = tightened(planned, excess) if result.status == "ok" and excess.ratio > 1.0 \
            else None
        if lower is None:
            break
        result = to_result(problem, planner_of(lower).run(q0, progress), delay=delay)
        if result.status != "ok":
            break
        planned, excess = lower, export_excess(problem, result)
        if excess.ratio < best[1].ratio:
            best = (result, excess)
    return _noted(best[0], best[1].ratio)


def _noted(result: PlanResult, ratio: float) -> PlanResult:
    """``result``, whose export passes its limits by ``ratio`` (``1 +`` the largest of its
    ``diagnostics.export_excess``): an ``ok`` plan whose export passes one says so in its
    message (:func:`kdqp.timing.export_note`)."""
    if ratio > 1.0 and result.status == "ok":
        return result.model_copy(update={"message": export_note(ratio)})
    return result


def _stopped_at_start(first: PlanOutput, message: str) -> PlanOutput:
    """An infeasible output holding only the first sample, at rest."""
    return dataclasses.replace(first, status="infeasible", message=message,
                               times=first.times[:1], q=first.q[:1],
                               qd=np.zeros_like(first.qd[:1]), failed_step=0,
                               tools=first.tools[:1], desired=first.desired[:1],
                               records=[], final_clearance=None)


def _run_timed(problem: PlanProblem, q0: Array, progress: ProgressCallback | None
               ) -> PlanResult:
    """Path, TOPP-RA timing, then the plan along the retimed task, retimed with lower
    shares of the limits until its export keeps them (:mod:`kdqp.timing`). When no share
    gets there, the last ``ok`` plan, its message naming the excess."""
    mode = problem.timing.mode
    path = path_of(problem, q0)
    if path.output.status != "ok":
        out = dataclasses.replace(path.output, message=f"on the path ({mode} timing): "
                                  f"{path.output.message}")
        return to_result(problem, out)
    share = LIMIT_SHARES[0]
    kept: tuple[PlanResult, float] | None = None  # the last ok plan, its export's ratio
    for _ in range(MAX_TIMINGS):
        try:
            first = time_path(problem, path, share) if mode == "scaled" else None
            if first is not None and keeps_pace(first):  # no limit binds: the given plan
                return _run_given(problem, q0, progress, delay=0.0)
            law = fitted_timing(problem, path, share, first)
            if mode == "optimal":
                law = slowed_to_export(problem, path, law)
        except TimingError as exc:
            if kept is not None:
                break
            return to_result(problem, _stopped_at_start(path.output, str(exc)))
        timed = retime(problem, law, problem.limits.max_samples)
        follow = PathReference(path.along(timed.timing), timed.problem.times,
                               np.concatenate(problem.weights), REFERENCE_WEIGHT)
        out = planner_of(timed.problem, [follow]).run(q0, progress)
        result = to_result(timed.problem, out, timed.task_time, timed.delay)
        ratio = export_ratio(timed.problem, result) if out.status == "ok" else 0.0
        if out.status == "ok":
            kept = (result, ratio)
        lower = next_share(share, out.status, ratio)
        if lower is None:
            break
        share = lower
    if kept is None:
        return _noted(result, export_ratio(problem, result))
    return _noted(*kept)
