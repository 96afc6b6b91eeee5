"""Dependencies of the routes, declared the FastAPI way (``Annotated[..., Depends(...)]``).

* :data:`ServiceDep`: the running :class:`~kdqp.service.state.Service` (pool, jobs);
* :data:`SettingsDep`: its :class:`~kdqp.service.settings.Settings`;
* :data:`TokenDep` (or ``dependencies=[Depends(require_token)]`` on a router): the bearer
  token, when ``KDQP_API_TOKEN`` is set (401 otherwise; constant-time comparison);
* :data:`RequestIdDep`: the id of the request (``X-Request-Id``).
"""

from __future__ import annotations

import hmac
from typing import Annotated

from fastapi import Depends, Request

from kdqp.service.errors import ApiError
from kdqp.service.middleware import request_id
from kdqp.service.settings import Settings
from kdqp.service.state import Service


def get_service(request: Request) -> Service:
    """The service the app runs (``app.state.service``)."""
    service: Service = request.app.state.service
    return service


ServiceDep = Annotated[Service, Depends(get_service)]


def get_settings(service: ServiceDep) -> Settings:
    """The settings in force."""
    return service.settings


SettingsDep = Annotated[Settings, Depends(get_settings)]


def get_request_id(request: Request) -> str | None:
    """The id of the request (see :class:`kdqp.service.middleware.GuardMiddleware`)."""
    return request_id(request)


RequestIdDep = Annotated[str | None, Depends(get_request_id)]


def require_token(request: Request, settings: SettingsDep) -> None:
    """Refuse a request without the configured bearer token (401).

    The scheme is case-insensitive (RFC 7235: ``bearer``, ``Bearer``, ``BEARER``); the
    token is compared in constant time.

    Raises:
        ApiError: 401 ``Unauthorized`` with ``WWW-Authenticate: Bearer``.
    """
    token = settings.api_token.get_secret_value() if settings.api_token is not None else ""
    if not token:
        return
    scheme, _, credentials = request.headers.get("authorization", "").partition(" ")
    given = credentials.strip(" ").encode("latin-1", "replace")
    matches = hmac.compare_digest(given, token.encode())
    if scheme.lower() != "bearer" or not matches:
        raise ApiError(401, "Unauthorized", "missing or wrong bearer token",
                       headers={"WWW-Authenticate": "Bearer"})


TokenDep = Annotated[None, Depends(require_token)]

__all__ = ["RequestIdDep", "ServiceDep", "SettingsDep", "TokenDep", "get_request_id",
           "get_service", "get_settings", "require_token"]
