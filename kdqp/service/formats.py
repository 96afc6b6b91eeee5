"""``?format=joint_trajectory|csv[&robot=NAME]`` on ``POST /v1/plan`` and ``GET /v1/plans/{id}``.

Without ``format`` a route answers as before (the plan result, or the job). With it, a plan
result (``status`` ok or infeasible: the partial trajectory) is answered as

* ``joint_trajectory``: the ROS 2 ``trajectory_msgs/JointTrajectory`` JSON of ``robot``, or
  without ``robot`` an object keyed by robot name (:func:`kdqp.export.to_joint_trajectory`);
* ``csv``: ``text/csv`` of ``robot`` (:func:`kdqp.export.to_csv`); a plan of several robots
  needs ``robot`` (else 422 naming ``robot``).

The plan's ``status`` is in the ``X-Kdqp-Plan-Status`` header. An unknown format is a 422
naming ``format`` (checked before planning), an unknown robot a 422 naming ``robot``, and a
job that is not ``done`` a 409 ``JobNotDone``.
"""

from __future__ import annotations

import asyncio
import json
from typing import Annotated, Any, Literal

from fastapi import Query
from fastapi.responses import Response
from pydantic import BaseModel

from kdqp import export
from kdqp.errors import RequestError
from kdqp.schemas import PlanResult
from kdqp.service.errors import ApiError
from kdqp.service.views import ErrorResponse

Format = Literal["joint_trajectory", "csv"]

#: The ``format`` query parameter of the plan and job routes.
FormatQuery = Annotated[Format | None, Query(
    description="Answer the plan as a ROS 2 trajectory_msgs/JointTrajectory (JSON) or as "
    "CSV (t, <joint>.q…, <joint>.qd…, <joint>.qdd…) instead of the plan result.")]
#: The ``robot`` query parameter (with ``format``).
RobotQuery = Annotated[str | None, Query(
    max_length=100, description="The robot to export (with format; default: every robot "
    "for joint_trajectory, the only robot for csv).")]

#: Response header carrying the plan's status with a formatted answer.
STATUS_HEADER = "X-Kdqp-Plan-Status"


class TimeView(BaseModel):
    """``builtin_interfaces/Time`` or ``Duration``."""

    sec: int
    nanosec: int


class HeaderView(BaseModel):
    """``std_msgs/Header``."""

    stamp: TimeView
    frame_id: str


class PointView(BaseModel):
    """``trajectory_msgs/JointTrajectoryPoint``: the state at one sample."""

    positions: list[float]
    velocities: list[float]
    accelerations: list[float]
    effort: list[float]
    time_from_start: TimeView


class JointTrajectoryView(BaseModel):
    """``trajectory_msgs/JointTrajectory`` (``?format=joint_trajectory``)."""

    header: HeaderView
    joint_names: list[str]
    points: list[PointView]


#: JSON answers of a plan route with ``?format=joint_trajectory`` (for ``response_model``).
ExportView = JointTrajectoryView | dict[str, JointTrajectoryView]

#: OpenAPI ``responses`` members of the formatted answers (merge into a route's).
RESPONSES: dict[int | str, dict[str, Any]] = {
    200: {"description": "The plan result, the job, or with ?format= the exported plan.",
          "content": {"text/csv": {"schema": {"type": "string"}}},
          "headers": {STATUS_HEADER: {"description": "The plan's status (with ?format=).",
                                      "schema": {"type": "string"}}}},
}
#: ``responses`` of the job route: also 409 for a formatted job that is not done.
JOB_RESPONSES: dict[int | str, dict[str, Any]] = {
    **RESPONSES, 409: {"model": ErrorResponse, "description": "With ?format=: the job is "
                       "not done (poll without format until state is done)."}}


async def answer(status: int, body: bytes, fmt: str | None, robot: str | None) -> Response:
    """The answer of a plan route: the result ``body`` as is, or exported as ``fmt``.

    The export runs in a thread (a long plan takes seconds), off the event loop.

    Args:
        status: HTTP status of the plan's answer (only a 200 is exported).
        body: The answer's JSON (a :class:`~kdqp.schemas.PlanResult` when 200).
        fmt: ``format`` query parameter, or ``None``.
        robot: ``robot`` query parameter, or ``None``.

    Raises:
        RequestError: (422) ``robot`` unknown, or missing for CSV of several robots.
    """
    if fmt is None or status != 200:
        return Response(body, status_code=status, media_type="application/json")
    return await asyncio.to_thread(_exported, body, fmt, robot)


def _exported(body: bytes, fmt: str, robot: str | None) -> Response:
    result = PlanResult.model_validate_json(body)
    headers = {STATUS_HEADER: result.status}
    if fmt == "csv":
        return Response(export.to_csv(result, robot), media_type="text/csv; charset=utf-8",
                        headers=headers)
    if fmt != "joint_trajectory":  # the route's Literal refuses it first
        raise RequestError("format", "expected joint_trajectory or csv")
    doc = (export.to_joint_trajectories(result) if robot is None
           else export.to_joint_trajectory(result, robot))
    return Response(json.dumps(doc).encode(), media_type="application/json", headers=headers)


async def job_answer(job: Any, fmt: str, robot: str | None) -> Response:
    """The answer of ``GET /v1/plans/{id}?format=``: the job's result exported as ``fmt``.

    Args:
        job: The :class:`kdqp.service.jobs.Job`.
        fmt: ``format`` query parameter.
        robot: ``robot`` query parameter, or ``None``.

    Raises:
        ApiError: 409 ``JobNotDone`` when the job is not done; 404 when its result is gone.
        RequestError: (422) as :func:`answer`.
    """
    if job.state != "done":
        raise ApiError(409, "JobNotDone", f"the job is {job.state}; a format is answered for "
                       "a done job only", field="format")
    body = await asyncio.to_thread(lambda: job.body)  # read from the store on disk
    if body is None:
        raise ApiError(404, "NotFound", "the job's result is no longer kept", field="job_id")
    return await answer(200, body, fmt, robot)
