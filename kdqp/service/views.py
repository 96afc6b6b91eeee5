"""Response models of the service (its OpenAPI document); bodies are built elsewhere."""

from __future__ import annotations

from typing import Any, Literal

from pydantic import BaseModel, Field

from kdqp.schemas import PlanResult

JobState = Literal["queued", "running", "done", "failed", "cancelled"]


class ErrorInfo(BaseModel):
    """The ``error`` object of every error answer (:func:`kdqp.service.errors.envelope`)."""

    type: str = Field(description="Error class, e.g. RequestError, LimitExceeded.")
    message: str
    field: str | None = Field(None, description="Request field at fault, e.g. "
                              "robots[0].joints[1].axis.")
    limit: str | None = Field(None, description="Setting whose limit was passed, if any.")
    request_id: str | None = Field(None, description="Id of the request (InternalError), as "
                                   "logged by the service.")


class ErrorResponse(BaseModel):
    """Body of every error answer."""

    error: ErrorInfo


class JobView(BaseModel):
    """State of a planning job."""

    id: str
    state: JobState
    done_samples: int = Field(0, description="Samples planned so far.")
    total_samples: int = Field(0, description="Samples of the plan (0 until it starts).")
    created_at: float = Field(description="Unix time [s].")
    finished_at: float | None = Field(None, description="Unix time [s].")
    result: PlanResult | None = Field(None, description="The plan result (state done).")
    error: ErrorInfo | None = Field(None, description="Why the job failed (state failed).")
    error_status: int | None = Field(None, description="HTTP status POST /v1/plan would "
                                     "have answered (state failed).")


class HealthView(BaseModel):
    """Answer of ``GET /v1/health``."""

    status: str = Field(description="'ok'.")
    workers: int
    alive: int
    idle: int
    busy: int
    queued: int
    replaced: int
    timeouts: int
    crashes: int
    jobs: int


class InfoView(BaseModel):
    """Answer of ``GET /v1/info``."""

    version: str
    backends: list[str] = Field(description="Installed QP backends (solver.backend).")
    robots: list[str] = Field(description="Shipped robot models.")
    limits: dict[str, int | float] = Field(description="Limits in force (see the README).")
    auth: bool = Field(description="Whether a bearer token is required.")


class RobotsView(BaseModel):
    """Answer of ``GET /v1/robots``."""

    robots: list[str]


#: OpenAPI ``responses`` of every route that needs the token.
ERRORS: dict[int | str, dict[str, Any]] = {
    401: {"model": ErrorResponse, "description": "Missing or wrong bearer token."},
    503: {"model": ErrorResponse, "description": "Overloaded (Retry-After), worker crashed "
          "(Retry-After) or unexpected server error."},
}
#: OpenAPI ``responses`` of the routes taking a plan request.
PLAN_ERRORS: dict[int | str, dict[str, Any]] = {
    **ERRORS,
    413: {"model": ErrorResponse, "description": "Body or a counted limit too large."},
    415: {"model": ErrorResponse, "description": "Body is not JSON."},
    422: {"model": ErrorResponse, "description": "Invalid request or planning error."},
    504: {"model": ErrorResponse, "description": "Plan past its deadline."},
}
#: OpenAPI ``responses`` of the routes naming a resource.
NOT_FOUND: dict[int | str, dict[str, Any]] = {
    **ERRORS,
    404: {"model": ErrorResponse, "description": "Unknown."},
    422: {"model": ErrorResponse, "description": "Invalid parameter."}}
