"""The kdqp planning service: a FastAPI application assembled from its parts.

Routes (all under ``/v1``; every route but ``/v1/health`` needs the bearer token when
``KDQP_API_TOKEN`` is set), one module per resource in :mod:`kdqp.service.routes`:

* ``POST /v1/plan``: a plan request in, the plan result out (200; an infeasible plan is
  a 200 with ``status: "infeasible"`` and the partial trajectory).
* ``POST /v1/plans``: start a job (202); ``GET /v1/plans/{id}``: its progress, then its
  result; ``DELETE /v1/plans/{id}``: cancel it.
* ``GET /v1/health``, ``GET /v1/info`` (version, QP backends, limits in force),
  ``GET /v1/robots``, ``GET /v1/robots/{name}`` (shipped models as request fragments).
* ``/v1/control`` (WebSocket): one :class:`kdqp.Controller` per session, a tick per
  message (:mod:`kdqp.service.routes.control`).

Errors are one envelope with one status table (:mod:`kdqp.service.errors`); no answer is
a 500. Run with ``kdqp serve``, ``uvicorn --factory kdqp.service.app:create_app`` or
``uvicorn server.asgi:app``.
"""

from __future__ import annotations

import logging
from collections.abc import AsyncIterator
from contextlib import asynccontextmanager

from fastapi import FastAPI

import kdqp
from kdqp.service import handlers
from kdqp.service.middleware import GuardMiddleware
from kdqp.service.routes import batches, control, jobs, kinematics, meta, plan, robots, view
from kdqp.service.settings import Settings
from kdqp.service.state import Service


@asynccontextmanager
async def lifespan(app: FastAPI) -> AsyncIterator[None]:
    """Start the workers before the first request; stop jobs and workers at the end."""
    service: Service = app.state.service
    await service.start()
    try:
        yield
    finally:
        await service.stop()


def configure_logging(level: str) -> None:
    """Show the service's ``kdqp`` log lines at ``level``, unless logging is set up already.

    uvicorn configures its own loggers only; without a handler here, the service's info
    lines (one per request, client disconnects) would not be shown.
    """
    logger = logging.getLogger("kdqp")
    if logger.handlers or logging.getLogger().handlers:
        return
    handler = logging.StreamHandler()
    handler.setFormatter(logging.Formatter("%(levelname)s:     %(name)s: %(message)s"))
    logger.addHandler(handler)
    numeric = logging.getLevelName(level.upper())  # uvicorn's "trace": below DEBUG
    logger.setLevel(numeric if isinstance(numeric, int) else logging.DEBUG)


def create_app(settings: Settings | None = None) -> FastAPI:
    """Build the application.

    Args:
        settings: Configuration; read from ``KDQP_*`` environment variables by default.

    Returns:
        The FastAPI app; its lifespan starts and stops the worker pool.
    """
    settings = settings or Settings()
    configure_logging(settings.log_level)
    app = FastAPI(title="kdqp planning service", version=kdqp.__version__, lifespan=lifespan,
                  description=(__doc__ or "").split("\n\n", 1)[0], openapi_url=None,
                  docs_url=None, redoc_url=None)
    app.state.service = Service(settings)
    handlers.install(app)
    for router in (meta.public, meta.router, robots.router, plan.router, jobs.router,
                   view.router, view.assets):
        app.include_router(router)
    app.include_router(batches.router)  # /v1/batches (kdqp.batch in the service)
    app.include_router(kinematics.router)  # /v1/fk, /v1/ik (kdqp.kinematics_api)
    app.include_router(control.router)  # WebSocket /v1/control (kdqp.Controller sessions)
    if settings.test_hooks:
        app.include_router(meta.test_hooks)
    app.openapi = lambda: meta.openapi_document(app)  # type: ignore[method-assign]
    app.add_middleware(GuardMiddleware, settings=settings)
    if settings.cors_origins:
        from fastapi.middleware.cors import CORSMiddleware

        app.add_middleware(CORSMiddleware, allow_origins=settings.cors_origins,
                           allow_methods=["GET", "POST", "DELETE"],
                           allow_headers=["Authorization", "Content-Type"])
    return app


__all__ = ["configure_logging", "create_app", "lifespan"]
