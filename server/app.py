"""The kdqp planning service: a FastAPI application.

Routes (all under ``/v1``; every route but ``/v1/health`` needs the bearer token when
``KDQP_API_TOKEN`` is set):

* ``POST /v1/plan``: a plan request in, the plan result out (200; an infeasible plan is
  a 200 with ``status: "infeasible"`` and the partial trajectory).
* ``POST /v1/plans``: start a job (202); ``GET /v1/plans/{id}``: its progress, then its
  result; ``DELETE /v1/plans/{id}``: cancel it.
* ``GET /v1/health``, ``GET /v1/info`` (version, QP backends, limits in force),
  ``GET /v1/robots``, ``GET /v1/robots/{name}`` (shipped models as request fragments).

Every error is ``{"error": {"type", "message", "field"}}`` (plus ``limit`` for a limit):

====  =====================================================================
401   missing or wrong bearer token (``Unauthorized``)
404   unknown route, robot model or job (``NotFound``)
413   body larger than ``max_body_bytes``, or a counted limit (``LimitExceeded``)
415   body not JSON (``UnsupportedMediaType``)
422   invalid request, non-finite number, or a :class:`kdqp.errors.KdqpError` of the
      planner (``RequestError``, ``JointLimitError``, ``UnreachableError``, ...)
503   queue full (``Overloaded``), worker crashed (``WorkerCrashed``, replaced),
      shutting down, or an unexpected server error (``InternalError``); with
      ``Retry-After`` except for ``InternalError``
504   plan past its deadline ``plan_timeout_s`` (``PlanTimeout``; worker replaced)
====  =====================================================================

No answer is a 500. Run with ``kdqp serve`` or ``uvicorn --factory server.app:create_app``.
"""

from __future__ import annotations

import asyncio
import contextlib
import hmac
import logging
from collections.abc import AsyncIterator, Awaitable, Callable
from contextlib import asynccontextmanager
from typing import Any

from fastapi import FastAPI, Request
from fastapi.exceptions import RequestValidationError
from fastapi.openapi.utils import get_openapi
from fastapi.responses import JSONResponse, Response
from pydantic import BaseModel, Field
from starlette.exceptions import HTTPException as StarletteHTTPException
from starlette.types import ASGIApp, Message, Receive, Scope, Send

import kdqp
from kdqp import models
from kdqp.errors import KdqpError
from kdqp.paper import paper_request
from kdqp.qp.solve import available_backends
from kdqp.schemas import PlanRequest, PlanResult, RobotSpec, field_path
from server.jobs import ErrorResponse, JobStore, JobView
from server.limits import ApiError, check_content_type, limit_error, validate_plan_request
from server.settings import Settings
from server.workers import PoolError, WorkerPool

log = logging.getLogger("kdqp.server")

#: Interval between two checks that the client of a running plan is still there [s].
DISCONNECT_POLL_S = 0.5

#: Header that selects a simulated failure when ``KDQP_TEST_HOOKS=1``.
TEST_HOOK_HEADER = "x-kdqp-test-hook"
_HOOKS = ("hang", "crash", "raise")


def error_json(status: int, kind: str, message: str, field: str | None = None, *,
               headers: dict[str, str] | None = None, **extra: Any) -> JSONResponse:
    """A structured error answer ``{"error": {"type", "message", "field", ...}}``."""
    body = {"error": {"type": kind, "message": message, "field": field, **extra}}
    return JSONResponse(body, status_code=status, headers=headers)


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


class GuardMiddleware:
    """Outermost checks of every HTTP request, and the catch-all error answer.

    * bearer token (when configured) on every path but ``/v1/health`` (401);
    * ``Content-Length`` above ``max_body_bytes``: 413 before reading the body;
    * any exception escaping the application: a structured 503 (``InternalError``),
      logged, instead of a 500.
    """

    def __init__(self, app: ASGIApp, settings: Settings) -> None:
        self.app = app
        self.settings = settings
        token = settings.api_token.get_secret_value() if settings.api_token else ""
        self.expected = f"Bearer {token}".encode() if token else b""

    async def __call__(self, scope: Scope, receive: Receive, send: Send) -> None:
        """ASGI entry point."""
        if scope["type"] != "http":
            await self.app(scope, receive, send)
            return
        started = False

        async def tracked(message: Message) -> None:
            nonlocal started
            if message["type"] == "http.response.start":
                started = True
            await send(message)

        try:
            refusal = self._refusal(scope)
            if refusal is not None:
                await refusal(scope, receive, tracked)
                return
            await self.app(scope, receive, tracked)
        except Exception:
            log.exception("unexpected error answering %s %s", scope.get("method"),
                          scope.get("path"))
            if not started:
                answer = error_json(503, "InternalError", "unexpected server error (logged)")
                await answer(scope, receive, send)

    def _refusal(self, scope: Scope) -> JSONResponse | None:
        headers = dict(scope.get("headers") or [])
        if self.expected and scope.get("path") != "/v1/health":
            given = headers.get(b"authorization", b"")
            if not hmac.compare_digest(given, self.expected):
                return error_json(401, "Unauthorized", "missing or wrong bearer token",
                                  headers={"WWW-Authenticate": "Bearer"})
        length = headers.get(b"content-length")
        if length is not None:
            try:
                size = int(length)
            except ValueError:
                return error_json(400, "BadRequest", "invalid Content-Length")
            if size > self.settings.max_body_bytes:
                err = limit_error("body", "bytes", size, "max_body_bytes", self.settings)
                return error_json(413, err.type, err.message, err.field, limit=err.limit,
                                  headers={"Connection": "close"})
        return None


class Service:
    """State of a running service: settings, worker pool and jobs."""

    def __init__(self, settings: Settings) -> None:
        self.settings = settings
        self.pool = WorkerPool(settings.workers, queue_size=settings.queue_size,
                               timeout=settings.plan_timeout_s,
                               retry_after=settings.retry_after_s)
        self.jobs = JobStore(self.pool, max_jobs=settings.max_jobs, ttl=settings.job_ttl_s,
                             retry_after=settings.retry_after_s)
        self.started = False

    async def start(self) -> None:
        """Start the workers."""
        await self.pool.start()
        self.started = True

    async def stop(self) -> None:
        """Cancel jobs and stop the workers."""
        await self.jobs.close()
        await self.pool.close()

    def hook(self, request: Request) -> str | None:
        """The test hook of a request (``None`` unless ``KDQP_TEST_HOOKS=1``)."""
        if not self.settings.test_hooks:
            return None
        value = request.headers.get(TEST_HOOK_HEADER)
        if value is None:
            return None
        if value in _HOOKS:
            return value
        if value.startswith("sleep:"):
            try:
                float(value[6:])
            except ValueError:
                return None
            return value
        return None

    async def run_while_connected(self, request: Request,
                                  doc: dict[str, Any]) -> tuple[int, bytes] | None:
        """Run a plan in the pool, abandoning it if the client disconnects.

        A plan whose client has gone leaves the queue, or has its worker replaced, so
        that it does not hold a place nobody waits for.

        Returns:
            ``(status, body)``, or ``None`` when the client disconnected first.
        """
        task = asyncio.ensure_future(self.pool.run(doc, hook=self.hook(request)))
        try:
            while True:
                done, _ = await asyncio.wait({task}, timeout=DISCONNECT_POLL_S)
                if done:
                    return task.result()
                if await request.is_disconnected():
                    log.info("client disconnected; plan abandoned")
                    task.cancel()
                    with contextlib.suppress(asyncio.CancelledError, PoolError):
                        await task
                    return None
        finally:
            if not task.done():  # this request itself was cancelled
                task.cancel()

    async def read_plan(self, request: Request) -> dict[str, Any]:
        """Read and validate a plan request body (see :mod:`server.limits`)."""
        check_content_type(request.headers.get("content-type"))
        limit = self.settings.max_body_bytes
        body = bytearray()
        async for chunk in request.stream():
            body += chunk
            if len(body) > limit:
                raise limit_error("body", "bytes (at least)", len(body), "max_body_bytes",
                                  self.settings)
        return validate_plan_request(bytes(body), self.settings)


_ERRORS: dict[int | str, dict[str, Any]] = {
    401: {"model": ErrorResponse, "description": "Missing or wrong bearer token."},
    503: {"model": ErrorResponse, "description": "Overloaded (Retry-After), worker crashed "
          "(Retry-After) or unexpected server error."},
}
_PLAN_ERRORS: dict[int | str, dict[str, Any]] = {
    **_ERRORS,
    413: {"model": ErrorResponse, "description": "Body or a counted limit too large."},
    415: {"model": ErrorResponse, "description": "Body is not JSON."},
    422: {"model": ErrorResponse, "description": "Invalid request or planning error."},
    504: {"model": ErrorResponse, "description": "Plan past its deadline."},
}
_NOT_FOUND: dict[int | str, dict[str, Any]] = {
    404: {"model": ErrorResponse, "description": "Unknown."},
    422: {"model": ErrorResponse, "description": "Invalid parameter."}}


def _plan_body(description: str) -> dict[str, Any]:
    return {"requestBody": {
        "required": True, "description": description,
        "content": {"application/json": {
            "schema": {"$ref": "#/components/schemas/PlanRequest"},
            "examples": {"paper": {
                "summary": "The paper's two Roboturbs carrying one part (dt = 0.01 s)",
                "value": paper_request()}}}}}}


def create_app(settings: Settings | None = None) -> FastAPI:
    """Build the application.

    Args:
        settings: Configuration; read from ``KDQP_*`` environment variables by default.

    Returns:
        The FastAPI app; its lifespan starts and stops the worker pool.
    """
    settings = settings or Settings()
    service = Service(settings)

    @asynccontextmanager
    async def lifespan(_app: FastAPI) -> AsyncIterator[None]:
        await service.start()
        try:
            yield
        finally:
            await service.stop()

    app = FastAPI(title="kdqp planning service", version=kdqp.__version__, lifespan=lifespan,
                  description=(__doc__ or "").split("\n\n", 1)[0], redoc_url=None)
    app.state.service = service
    _install_handlers(app)

    @app.get("/v1/health", response_model=HealthView, tags=["service"])
    async def health() -> dict[str, Any]:
        """Liveness and worker counts (no token needed)."""
        return {"status": "ok" if service.started else "starting", **service.pool.stats(),
                "jobs": len(service.jobs)}

    @app.get("/v1/info", response_model=InfoView, responses=_ERRORS, tags=["service"])
    async def info() -> dict[str, Any]:
        """Version, installed QP backends, shipped robots and the limits in force."""
        return {"version": kdqp.__version__, "backends": available_backends(),
                "robots": models.names(), "limits": settings.limits(),
                "auth": settings.api_token is not None}

    @app.get("/v1/robots", response_model=RobotsView, responses=_ERRORS, tags=["robots"])
    async def robots() -> dict[str, Any]:
        """Names of the shipped robot models."""
        return {"robots": models.names()}

    @app.get("/v1/robots/{name}", response_model=RobotSpec,
             responses={**_ERRORS, **_NOT_FOUND}, tags=["robots"])
    async def robot(name: str) -> Response:
        """A shipped robot model as a request fragment (``robots[i]`` of a plan request)."""
        if name not in models.names():
            raise ApiError(404, "NotFound", f"unknown robot model; shipped: {models.names()}",
                           field="name")
        spec = models.load(name)
        return Response(spec.model_dump_json(exclude_none=True), media_type="application/json")

    @app.post("/v1/plan", response_model=PlanResult, responses=_PLAN_ERRORS, tags=["plan"],
              openapi_extra=_plan_body("A plan request (kdqp.schemas.PlanRequest)."))
    async def plan(request: Request) -> Response:
        """Plan joint trajectories (blocking until the plan is done)."""
        doc = await service.read_plan(request)
        answer = await service.run_while_connected(request, doc)
        if answer is None:  # the client left: nobody reads this
            return error_json(503, "ClientDisconnected", "the client disconnected")
        status, body = answer
        return Response(body, status_code=status, media_type="application/json")

    @app.post("/v1/plans", status_code=202, response_model=JobView,
              responses=_PLAN_ERRORS, tags=["plan"],
              openapi_extra=_plan_body("A plan request; the plan runs as a job."))
    async def create_job(request: Request) -> Response:
        """Start a planning job; follow it with ``GET /v1/plans/{id}``."""
        doc = await service.read_plan(request)
        job = service.jobs.create(doc, hook=service.hook(request))
        return Response(job.to_json(), status_code=202, media_type="application/json",
                        headers={"Location": f"/v1/plans/{job.id}"})

    @app.get("/v1/plans/{job_id}", response_model=JobView,
             responses={**_ERRORS, **_NOT_FOUND}, tags=["plan"])
    async def get_job(job_id: str) -> Response:
        """Progress of a job, then its result (state ``done``) or error (``failed``)."""
        job = service.jobs.get(job_id)
        if job is None:
            raise ApiError(404, "NotFound", "unknown or expired job", field="job_id")
        return Response(job.to_json(), media_type="application/json")

    @app.delete("/v1/plans/{job_id}", response_model=JobView,
                responses={**_ERRORS, **_NOT_FOUND}, tags=["plan"])
    async def cancel_job(job_id: str) -> Response:
        """Cancel a job (its worker is replaced if it was planning)."""
        job = await service.jobs.cancel(job_id)
        if job is None:
            raise ApiError(404, "NotFound", "unknown or expired job", field="job_id")
        return Response(job.to_json(), media_type="application/json")

    if settings.test_hooks:
        @app.get("/v1/_test/raise", include_in_schema=False)
        async def _raise() -> None:
            raise RuntimeError("simulated bug in the server")

    app.openapi = lambda: _openapi(app)  # type: ignore[method-assign]
    app.add_middleware(GuardMiddleware, settings=settings)
    if settings.cors_origins:
        from fastapi.middleware.cors import CORSMiddleware

        app.add_middleware(CORSMiddleware, allow_origins=settings.cors_origins,
                           allow_methods=["GET", "POST", "DELETE"],
                           allow_headers=["Authorization", "Content-Type"])
    return app


def _openapi(app: FastAPI) -> dict[str, Any]:
    """OpenAPI document, with the request schema (the body is read by hand, not by FastAPI)."""
    if app.openapi_schema:
        return app.openapi_schema
    schema = get_openapi(title=app.title, version=app.version, description=app.description,
                         routes=app.routes)
    components = schema.setdefault("components", {}).setdefault("schemas", {})
    request_schema = PlanRequest.model_json_schema(ref_template="#/components/schemas/{model}")
    for name, sub in request_schema.pop("$defs", {}).items():
        components.setdefault(name, sub)
    components["PlanRequest"] = request_schema
    app.openapi_schema = schema
    return schema


def _install_handlers(app: FastAPI) -> None:
    async def api_error(_request: Request, exc: Exception) -> Response:
        assert isinstance(exc, ApiError)
        return JSONResponse({"error": exc.to_dict()}, status_code=exc.status,
                            headers=exc.headers or None)

    async def kdqp_error(_request: Request, exc: Exception) -> Response:
        assert isinstance(exc, KdqpError)
        return JSONResponse({"error": exc.to_dict()}, status_code=422)

    async def pool_error(_request: Request, exc: Exception) -> Response:
        assert isinstance(exc, PoolError)
        headers = {"Retry-After": str(exc.retry_after)} if exc.retry_after is not None else None
        return JSONResponse({"error": exc.to_dict()}, status_code=exc.status, headers=headers)

    async def validation_error(_request: Request, exc: Exception) -> Response:
        # FastAPI's own handler echoes the input, which fails on non-finite numbers.
        assert isinstance(exc, RequestValidationError)
        errors = list(exc.errors())
        first = errors[0] if errors else {}
        loc = [p for p in first.get("loc", ()) if p not in ("body", "path", "query", "header")]
        where = field_path(loc)
        message = str(first.get("msg", "invalid request"))
        return error_json(422, "RequestError", f"{where}: {message}", where)

    async def http_error(_request: Request, exc: Exception) -> Response:
        assert isinstance(exc, StarletteHTTPException)
        kinds = {404: "NotFound", 405: "MethodNotAllowed"}
        return error_json(exc.status_code, kinds.get(exc.status_code, "HTTPError"),
                          str(exc.detail), headers=dict(exc.headers or {}) or None)

    async def unexpected(_request: Request, exc: Exception) -> Response:
        log.error("unexpected error: %r", exc)
        return error_json(503, "InternalError", "unexpected server error (logged)")

    handlers: list[tuple[type[Exception], Callable[[Request, Exception], Awaitable[Response]]]] = [
        (ApiError, api_error), (KdqpError, kdqp_error), (PoolError, pool_error),
        (RequestValidationError, validation_error), (StarletteHTTPException, http_error),
        (Exception, unexpected),
    ]
    for cls, handler in handlers:
        app.add_exception_handler(cls, handler)


__all__ = ["GuardMiddleware", "Service", "create_app"]
