"""Exception handlers: every error the routes raise becomes one envelope answer.

Each handler builds its body with :func:`kdqp.service.errors.envelope` (through
:class:`~kdqp.service.errors.ApiError` or
:func:`~kdqp.service.errors.kdqp_error_answer`), so no answer is built twice.
"""

from __future__ import annotations

import logging
from collections.abc import Awaitable, Callable

from fastapi import FastAPI, Request
from fastapi.exceptions import RequestValidationError
from fastapi.responses import JSONResponse, Response
from starlette.exceptions import HTTPException as StarletteHTTPException

from kdqp.errors import ECHO_LIMIT, KdqpError, abbreviate
from kdqp.schemas import field_path
from kdqp.service.errors import (
    AnswerError,
    ApiError,
    envelope,
    internal_answer,
    kdqp_error_answer,
)
from kdqp.service.middleware import request_id

log = logging.getLogger("kdqp.service")

Handler = Callable[[Request, Exception], Awaitable[Response]]

#: ``error.type`` of Starlette's own HTTP errors.
_HTTP_KINDS = {400: "BadRequest", 404: "NotFound", 405: "MethodNotAllowed"}


async def kdqp_error(_request: Request, exc: Exception) -> Response:
    """An :class:`ApiError` or another :class:`~kdqp.errors.KdqpError`."""
    assert isinstance(exc, KdqpError)
    status, body = kdqp_error_answer(exc)
    headers = exc.headers if isinstance(exc, ApiError) else None
    return JSONResponse(body, status_code=status, headers=headers or None)


async def answer_error(_request: Request, exc: Exception) -> Response:
    """An error answer a worker built (its envelope as is)."""
    assert isinstance(exc, AnswerError)
    return Response(exc.body, status_code=exc.status, media_type="application/json")


async def validation_error(_request: Request, exc: Exception) -> Response:
    """A FastAPI parameter error (its own handler echoes the input, even non-finite)."""
    assert isinstance(exc, RequestValidationError)
    errors = list(exc.errors())
    first = errors[0] if errors else {}
    if first.get("type") == "json_invalid":  # a declared body that is not JSON
        return _invalid_json()
    loc = [p for p in first.get("loc", ()) if p not in ("body", "path", "query", "header")]
    where = field_path(loc)
    message = abbreviate(first.get("msg", "invalid request"), 2 * ECHO_LIMIT)
    return JSONResponse(envelope("RequestError", f"{where}: {message}", where), status_code=422)


async def http_error(_request: Request, exc: Exception) -> Response:
    """Starlette's 404 and 405 (and any other ``HTTPException``).

    FastAPI's 400 for a body it cannot parse (routes with a declared body) is the
    service's 422 ``RequestError`` for malformed JSON, as on the plan routes.
    """
    assert isinstance(exc, StarletteHTTPException)
    if exc.status_code == 400:
        return _invalid_json()
    kind = _HTTP_KINDS.get(exc.status_code, "HTTPError")
    return JSONResponse(envelope(kind, str(exc.detail)), status_code=exc.status_code,
                        headers=dict(exc.headers or {}) or None)


def _invalid_json() -> Response:
    return JSONResponse(envelope("RequestError", "request: invalid JSON body", "request"),
                        status_code=422)


async def unexpected(request: Request, exc: Exception) -> Response:
    """Any other exception: logged with the request id and traceback, 503 ``InternalError``."""
    rid = request_id(request)
    log.error("unexpected error (request_id %s)", rid, exc_info=exc)
    status, body = internal_answer(rid)
    return JSONResponse(body, status_code=status)


def install(app: FastAPI) -> None:
    """Register the handlers on ``app``."""
    handlers: list[tuple[type[Exception], Handler]] = [
        (KdqpError, kdqp_error), (AnswerError, answer_error),
        (RequestValidationError, validation_error),
        (StarletteHTTPException, http_error), (Exception, unexpected),
    ]
    for cls, handler in handlers:
        app.add_exception_handler(cls, handler)


__all__ = ["install"]
