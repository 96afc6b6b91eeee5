"""The service itself: health, info, the OpenAPI document and its docs page, test hooks."""

from __future__ import annotations

from typing import Any

from fastapi import APIRouter, Depends, FastAPI, Request
from fastapi.openapi.docs import get_redoc_html, get_swagger_ui_html
from fastapi.openapi.utils import get_openapi
from fastapi.responses import HTMLResponse, JSONResponse

import kdqp
from kdqp import models
from kdqp.qp.solve import available_backends
from kdqp.schemas import PlanRequest
from kdqp.service.deps import ServiceDep, SettingsDep, require_token
from kdqp.service.routes.view import DOCS_ASSETS
from kdqp.service.views import ERRORS, HealthView, InfoView

#: Routes without the token (liveness only).
public = APIRouter(prefix="/v1", tags=["service"])
#: Routes behind the token.
router = APIRouter(tags=["service"], dependencies=[Depends(require_token)])
#: Routes present only with ``KDQP_TEST_HOOKS=1``.
test_hooks = APIRouter(prefix="/v1/_test", include_in_schema=False,
                       dependencies=[Depends(require_token)])


@public.get("/health", response_model=HealthView)
async def health(service: ServiceDep) -> dict[str, Any]:
    """Liveness and worker counts (no token needed)."""
    return {"status": "ok" if service.started else "starting", **service.pool.stats(),
            "jobs": len(service.jobs)}


@router.get("/v1/info", response_model=InfoView, responses=ERRORS)
async def info(settings: SettingsDep) -> dict[str, Any]:
    """Version, installed QP backends, shipped robots and the limits in force."""
    return {"version": kdqp.__version__, "backends": available_backends(),
            "robots": models.names(), "limits": settings.limits(),
            "auth": settings.api_token is not None}


@router.get("/openapi.json", include_in_schema=False)
async def openapi(request: Request) -> JSONResponse:
    """The OpenAPI document."""
    return JSONResponse(request.app.openapi())


@router.get("/docs", include_in_schema=False)
async def docs(request: Request) -> HTMLResponse:
    """Swagger UI over ``/openapi.json`` (its files served by the service: works offline)."""
    return get_swagger_ui_html(openapi_url="/openapi.json", title=f"{request.app.title} docs",
                               **DOCS_ASSETS["swagger"])


@router.get("/redoc", include_in_schema=False)
async def redoc(request: Request) -> HTMLResponse:
    """ReDoc over ``/openapi.json`` (served by the service: works offline)."""
    return get_redoc_html(openapi_url="/openapi.json", title=f"{request.app.title} reference",
                          **DOCS_ASSETS["redoc"])


@test_hooks.get("/raise")
async def raise_() -> None:
    """Raise an unexpected exception (the catch-all answer's test)."""
    raise RuntimeError("simulated bug in the server")


def openapi_document(app: FastAPI) -> dict[str, Any]:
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
