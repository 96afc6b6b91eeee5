"""The plan viewer (:mod:`kdqp.viewer`) served by the service.

* ``GET /v1/plans/{id}/view``: the 3D viewer page of a finished job (404 unknown or
  expired job, 409 job not done);
* ``POST /v1/view``: the page of a posted ``{"request": …, "result": …}`` (422 when the
  result does not belong to the request, or either is invalid; 413 beyond the limits).

Both answer one self-contained HTML page (three.js inlined, no network needed) and sit
behind the bearer token like the other routes.

:data:`assets` serves the vendored Swagger UI and ReDoc files (``/v1/assets/{name}``,
public: they are the libraries' own release files) so that ``/docs`` and ``/redoc`` work
without internet; :data:`DOCS_ASSETS` gives their URLs to the docs routes.
"""

from __future__ import annotations

import json
from functools import lru_cache
from typing import Any

from fastapi import APIRouter, Depends, Request
from fastapi.responses import HTMLResponse, Response
from starlette.concurrency import run_in_threadpool

from kdqp.service.admission import decode_json, read_body, validate_plan_request
from kdqp.service.deps import ServiceDep, require_token
from kdqp.service.errors import ApiError
from kdqp.service.settings import Settings
from kdqp.viewer import page_html
from kdqp.viewer.page import static_bytes

router = APIRouter(tags=["view"], dependencies=[Depends(require_token)])
#: The docs pages' static files (no token: public library files, loaded by the browser).
assets = APIRouter(prefix="/v1/assets", include_in_schema=False)

#: Served name → (file in ``kdqp/viewer/static``, media type).
_ASSET_FILES = {
    "swagger-ui-bundle.js": ("swagger-ui/swagger-ui-bundle.js", "text/javascript"),
    "swagger-ui.css": ("swagger-ui/swagger-ui.css", "text/css"),
    "swagger-favicon.png": ("swagger-ui/favicon-32x32.png", "image/png"),
    "redoc.standalone.js": ("redoc/redoc.standalone.js", "text/javascript"),
}
#: ReDoc's side menu shows Redocly's logo from their CDN: served with an empty inline
#: image instead (no request leaves the page; the vendored file itself is unchanged).
_OFFLINE_PATCHES = {
    "redoc.standalone.js": (b"https://cdn.redoc.ly/redoc/logo-mini.svg",
                            b"data:image/svg+xml,%3Csvg xmlns=%27http://www.w3.org/2000/svg%27/%3E"),
}
#: Keyword arguments of FastAPI's ``get_swagger_ui_html`` / ``get_redoc_html`` that point
#: them at the served files.
DOCS_ASSETS: dict[str, dict[str, Any]] = {
    "swagger": {"swagger_js_url": "/v1/assets/swagger-ui-bundle.js",
                "swagger_css_url": "/v1/assets/swagger-ui.css",
                "swagger_favicon_url": "/v1/assets/swagger-favicon.png",
                "swagger_ui_parameters": {"validatorUrl": None}},
    "redoc": {"redoc_js_url": "/v1/assets/redoc.standalone.js",
              "redoc_favicon_url": "/v1/assets/swagger-favicon.png",
              "with_google_fonts": False},
}

_HTML: dict[int | str, dict[str, Any]] = {
    200: {"content": {"text/html": {}}, "description": "The viewer page (HTML)."}}


def _errors(**described: str) -> dict[int | str, dict[str, Any]]:
    """OpenAPI ``responses`` of error answers: the JSON envelope (these routes answer
    HTML otherwise, so the envelope's media type is given explicitly)."""
    schema = {"$ref": "#/components/schemas/ErrorResponse"}
    return {int(code[1:]): {"description": text,
                            "content": {"application/json": {"schema": schema}}}
            for code, text in described.items()}


_COMMON = {"s401": "Missing or wrong bearer token.",
           "s503": "Overloaded or unexpected server error."}
_JOB_ERRORS = _errors(**_COMMON, s404="Unknown or expired job.", s422="Invalid job id.",
                      s409="The job is not done (queued, running, failed or cancelled): "
                      "there is no result to show.")
_POST_ERRORS = _errors(**_COMMON, s413="Body or a counted limit too large.",
                       s415="Body is not JSON.", s422="Invalid request or result, or a "
                       "result that does not belong to the request.")


def _job_request(job: Any) -> Any:
    """The validated request a job planned (kept on the job as its compiled problem)."""
    problem = getattr(job, "problem", None)
    return getattr(problem, "request", None)


@router.get("/v1/plans/{job_id}/view", response_class=HTMLResponse,
            responses={**_HTML, **_JOB_ERRORS})
async def job_view(job_id: str, service: ServiceDep) -> HTMLResponse:
    """The 3D viewer page of a finished job (robots, object, obstacles, clearance)."""
    job = service.jobs.get(job_id)
    if job is None:
        raise ApiError(404, "NotFound", "unknown or expired job", field="job_id")
    request = _job_request(job)
    if job.state != "done" or request is None:
        raise ApiError(409, "Conflict", f"job is {job.state}, not done: no result to show "
                       "yet", field="job_id")
    text = await run_in_threadpool(_job_page, job, request)
    return HTMLResponse(text)


def _job_page(job: Any, request: Any) -> str:
    """The page of a done job (blocking: reads its stored result; run it in a thread)."""
    body = job.body
    if body is None:
        raise ApiError(404, "NotFound", "the job's result expired", field="job_id")
    return page_html(request, json.loads(body), "job " + job.id[:12])


def _posted_pair(body: bytes, settings: Settings) -> str:
    """The page of a posted request + result (blocking: run it in a thread)."""
    doc = decode_json(body)
    if not isinstance(doc, dict) or not {"request", "result"} <= set(doc):
        raise ApiError(422, "RequestError", 'expected an object {"request": …, "result": …}',
                       field="request")
    # The request goes through the plan routes' own admission (counts, limits, schema).
    admitted: Any = validate_plan_request(json.dumps(doc["request"]).encode(), settings)
    return page_html(getattr(admitted, "request", admitted), doc["result"])


@router.post("/v1/view", response_class=HTMLResponse, responses={**_HTML, **_POST_ERRORS},
             openapi_extra={"requestBody": {"required": True, "content": {
                 "application/json": {"schema": {
                     "type": "object", "required": ["request", "result"],
                     "properties": {"request": {"$ref": "#/components/schemas/PlanRequest"},
                                    "result": {"$ref": "#/components/schemas/PlanResult"}}}}}}})
async def posted_view(request: Request, service: ServiceDep) -> HTMLResponse:
    """The 3D viewer page of a posted plan request and its result."""
    body = await read_body(request, service.settings)
    text = await run_in_threadpool(_posted_pair, body, service.settings)
    return HTMLResponse(text)


@assets.get("/{name}")
async def asset(name: str) -> Response:
    """A vendored Swagger UI or ReDoc file (cached for a day)."""
    entry = _ASSET_FILES.get(name)
    if entry is None:
        raise ApiError(404, "NotFound", "unknown asset", field="name")
    return Response(_asset_bytes(name), media_type=entry[1],
                    headers={"Cache-Control": "public, max-age=86400"})


@lru_cache(maxsize=len(_ASSET_FILES))
def _asset_bytes(name: str) -> bytes:
    data = static_bytes(_ASSET_FILES[name][0])
    patch = _OFFLINE_PATCHES.get(name)
    return data.replace(*patch) if patch else data
