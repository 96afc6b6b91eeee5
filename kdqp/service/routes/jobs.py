"""``/v1/plans``: plans run as jobs, polled for progress and result, or cancelled."""

from __future__ import annotations

from fastapi import APIRouter, Depends, Request
from fastapi.responses import Response

from kdqp.service import formats
from kdqp.service.admission import admit
from kdqp.service.deps import RequestIdDep, ServiceDep, require_token
from kdqp.service.errors import ApiError
from kdqp.service.routes.plan import plan_body
from kdqp.service.views import NOT_FOUND, PLAN_ERRORS, JobView

router = APIRouter(prefix="/v1/plans", tags=["plan"], dependencies=[Depends(require_token)])


def _unknown() -> ApiError:
    return ApiError(404, "NotFound", "unknown or expired job", field="job_id")


@router.post("", status_code=202, response_model=JobView, responses=PLAN_ERRORS,
             openapi_extra=plan_body("A plan request; the plan runs as a job."))
async def create_job(request: Request, service: ServiceDep, rid: RequestIdDep) -> Response:
    """Start a planning job; follow it with ``GET /v1/plans/{id}``."""
    admitted, place = await admit(request, service.settings, service.jobs.reserve,
                                  service.compilers, want_request=True, request_id=rid)
    job = service.jobs.create(admitted, place, hook=service.hook(request), request_id=rid)
    return Response(job.to_json(), status_code=202, media_type="application/json",
                    headers={"Location": f"/v1/plans/{job.id}"})


@router.get("/{job_id}", response_model=JobView | formats.ExportView,
            responses={**NOT_FOUND, **formats.JOB_RESPONSES})
async def get_job(job_id: str, service: ServiceDep, format: formats.FormatQuery = None,
                  robot: formats.RobotQuery = None) -> Response:
    """Progress of a job, then its result (state ``done``) or error (``failed``)."""
    job = service.jobs.get(job_id)
    if job is None:
        raise _unknown()
    if format is not None:  # the result exported (?format=)
        return await formats.job_answer(job, format, robot)
    return service.jobs.answer(job)  # a result is streamed from disk


@router.delete("/{job_id}", response_model=JobView, responses=NOT_FOUND)
async def cancel_job(job_id: str, service: ServiceDep) -> Response:
    """Cancel a job (its worker is replaced if it was planning)."""
    job = await service.jobs.cancel(job_id)
    if job is None:
        raise _unknown()
    return service.jobs.answer(job)
