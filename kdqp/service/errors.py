"""The one error envelope of the service and the error type → HTTP status table.

Every error answer of the service is ::

    {"error": {"type": "LimitExceeded", "message": "...", "field": "robots", "limit": ...}}

(a 422 about the request also lists every invalid field: ``"errors": [{"field",
"reason"}, ...]``, the first being ``field``)

built by :func:`envelope` only, which caps what of the input an answer can echo. The
table :data:`STATUS_OF` gives the HTTP status of each ``error.type``; the server answers
with it and :mod:`kdqp.client` reads it back. This module imports the standard library
and :mod:`kdqp.errors` only, so the client can use it without FastAPI.

====  =====================================================================
401   missing or wrong bearer token (``Unauthorized``)
404   unknown route, robot model or job (``NotFound``)
405   wrong method (``MethodNotAllowed``)
409   the job is not done yet, for a route that needs its result (``Conflict``,
      ``JobNotDone``)
413   body larger than ``max_body_bytes``, or a counted limit (``LimitExceeded``)
415   body not JSON (``UnsupportedMediaType``)
422   invalid request, non-finite number, or a :class:`kdqp.errors.KdqpError` of the
      planner (``RequestError``, ``JointLimitError``, ``UnreachableError``, ...)
429   more control ticks per second than ``control_max_rate_hz`` (``RateLimited``;
      a WebSocket close code 4429, see :mod:`kdqp.service.routes.control`)
503   queue full (``Overloaded``), worker crashed (``WorkerCrashed``, replaced),
      shutting down, or an unexpected error (``InternalError``, logged with its
      ``request_id``); with ``Retry-After`` except for ``InternalError``
504   plan past its deadline ``plan_timeout_s`` (``PlanTimeout``; worker replaced)
====  =====================================================================
"""

from __future__ import annotations

from typing import Any

from kdqp.errors import KdqpError

#: HTTP status of each ``error.type`` the service answers. A :class:`~kdqp.errors.KdqpError`
#: not listed (its class name and those of its bases are looked up) is a 422.
STATUS_OF: dict[str, int] = {
    "BadRequest": 400,
    "Unauthorized": 401,
    "NotFound": 404,
    "MethodNotAllowed": 405,
    "RequestTimeout": 408,
    "Conflict": 409,
    "JobNotDone": 409,
    "LimitExceeded": 413,
    "RateLimited": 429,
    "HeadersTooLarge": 431,
    "UnsupportedMediaType": 415,
    "RequestError": 422,
    "JointLimitError": 422,
    "UnreachableError": 422,
    "SolverError": 422,
    "InfeasibleError": 422,
    "KdqpError": 422,
    "Overloaded": 503,
    "WorkerCrashed": 503,
    "MemoryExceeded": 503,
    "ServiceUnavailable": 503,
    "ShuttingDown": 503,
    "ClientDisconnected": 503,
    "InternalError": 503,
    "PlanTimeout": 504,
}

#: 422 types about planning, not about the request's content (the client does not raise
#: them as :class:`~kdqp.errors.RequestError`).
PLANNING_ERRORS = frozenset({"SolverError", "InfeasibleError"})

#: Longest ``error.field`` of an answer [characters] (a field name may be user input).
MAX_FIELD_CHARS = 100
#: Longest ``error.message`` of an answer [characters] (at most ≈100 of them input).
MAX_MESSAGE_CHARS = 200

#: Message of every ``InternalError`` (never the exception's text).
INTERNAL_MESSAGE = "unexpected server error (logged with its request_id)"


def _shorten(text: str, limit: int) -> str:
    return text if len(text) <= limit else text[: limit - 1] + "…"


def envelope(kind: str, message: str, field: str | None = None,
             **extra: Any) -> dict[str, Any]:
    """The body of an error answer, echoing at most ≈100 characters of the input.

    Args:
        kind: ``error.type`` (a key of :data:`STATUS_OF`).
        message: Human-readable reason; cut to :data:`MAX_MESSAGE_CHARS`.
        field: Request field at fault; cut to :data:`MAX_FIELD_CHARS` (its long form is
            shortened inside the message too).
        **extra: Further members of ``error`` (``limit``, ``request_id``, ...); ``None``
            values are left out.

    Returns:
        ``{"error": {"type", "message", "field", ...}}``.
    """
    if field is not None and len(field) > MAX_FIELD_CHARS:
        short = _shorten(field, MAX_FIELD_CHARS)
        message = message.replace(field, short)
        field = short
    error: dict[str, Any] = {"type": kind, "message": _shorten(message, MAX_MESSAGE_CHARS),
                             "field": field}
    error.update({k: v for k, v in extra.items() if v is not None})
    return {"error": error}


def status_of(kind: str | None, default: int = 503) -> int:
    """HTTP status of an ``error.type`` (``default`` when unknown)."""
    return STATUS_OF.get(kind or "", default)


class ApiError(KdqpError):
    """An error answer of the service: status, ``error.type`` and the envelope's members.

    Args:
        status: HTTP status.
        kind: ``error.type``.
        message: ``error.message``.
        field: ``error.field``.
        limit: Name of the setting whose limit was passed, if any.
        headers: Extra response headers.
    """

    def __init__(self, status: int, kind: str, message: str, *, field: str | None = None,
                 limit: str | None = None, headers: dict[str, str] | None = None) -> None:
        super().__init__(message, field=field)
        self.status = status
        self.type = kind
        self.limit = limit
        self.headers = dict(headers or {})

    def body(self) -> dict[str, Any]:
        """The answer's JSON body (see :func:`envelope`)."""
        return envelope(self.type, self.message, self.field, limit=self.limit)

    def to_dict(self) -> dict[str, Any]:
        """The ``error`` object of the answer."""
        error: dict[str, Any] = self.body()["error"]
        return error


class ServiceError(ApiError):
    """A plan could not be run to its end (pool, worker or job store); 503 or 504.

    Subclasses fix ``type``; the status comes from :data:`STATUS_OF`.

    Args:
        message: ``error.message``.
        retry_after: ``Retry-After`` header [s], or ``None``.
    """

    type = "ServiceUnavailable"

    def __init__(self, message: str, *, retry_after: int | None = None) -> None:
        kind = type(self).type
        headers = {"Retry-After": str(retry_after)} if retry_after is not None else None
        super().__init__(status_of(kind), kind, message, headers=headers)
        self.retry_after = retry_after


class OverloadedError(ServiceError):
    """Every worker is busy and the queue is full (503 with ``Retry-After``)."""

    type = "Overloaded"


class WorkerCrashedError(ServiceError):
    """The worker died while planning (503 with ``Retry-After``); it has been replaced."""

    type = "WorkerCrashed"


class DeadlineError(ServiceError):
    """The plan outlived its deadline; its worker was killed and replaced (504)."""

    type = "PlanTimeout"


class ShuttingDownError(ServiceError):
    """The service is shutting down (503)."""

    type = "ShuttingDown"


class AnswerError(Exception):
    """An error answer already built (by a worker): its status and JSON body.

    Args:
        status: HTTP status.
        body: The envelope's JSON.
    """

    def __init__(self, status: int, body: bytes) -> None:
        super().__init__(f"HTTP {status}")
        self.status = status
        self.body = body


def kdqp_error_answer(exc: KdqpError) -> tuple[int, dict[str, Any]]:
    """Status and body for a :class:`~kdqp.errors.KdqpError` raised by kdqp.

    A limit error (one with a ``limit`` attribute, e.g. ``kdqp.errors.LimitError``) is a
    413 ``LimitExceeded`` naming the field and the setting; an :class:`ApiError` keeps
    its own status; any other :class:`~kdqp.errors.KdqpError` is looked up by the names
    of its class and bases in :data:`STATUS_OF` (422 when none is listed).
    """
    if isinstance(exc, ApiError):
        return exc.status, exc.body()
    limit = getattr(exc, "limit", None)
    if isinstance(limit, str):
        variable = f"KDQP_{limit.upper()}"
        message = exc.message if variable in exc.message else f"{exc.message} ({variable})"
        return 413, envelope("LimitExceeded", message, exc.field, limit=limit)
    status = next((STATUS_OF[c.__name__] for c in type(exc).__mro__ if c.__name__ in STATUS_OF),
                  422)
    return status, envelope(type(exc).__name__, exc.message, exc.field, errors=_errors(exc))


#: Most entries of ``error.errors`` in an answer.
MAX_ERRORS = 20


def _errors(exc: KdqpError) -> list[dict[str, str]] | None:
    """``error.errors`` of a request error: every invalid field and why (each cut short)."""
    found = getattr(exc, "errors", None)
    if not isinstance(found, list):
        return None
    return [{"field": _shorten(str(e.get("field")), MAX_FIELD_CHARS),
             "reason": _shorten(str(e.get("reason")), MAX_MESSAGE_CHARS)}
            for e in found[:MAX_ERRORS] if isinstance(e, dict)]


def internal_answer(request_id: str | None) -> tuple[int, dict[str, Any]]:
    """Status and body of an unexpected exception: 503 ``InternalError`` with the id only."""
    return 503, envelope("InternalError", INTERNAL_MESSAGE, request_id=request_id)


def read_envelope(body: object) -> dict[str, Any] | None:
    """The ``error`` object of an error body, or ``None`` when ``body`` is not an envelope."""
    error = body.get("error") if isinstance(body, dict) else None
    if (isinstance(error, dict) and isinstance(error.get("type"), str)
            and isinstance(error.get("message"), str)):
        return error
    return None


__all__ = [
    "INTERNAL_MESSAGE", "PLANNING_ERRORS", "STATUS_OF", "AnswerError", "ApiError",
    "DeadlineError",
    "OverloadedError", "ServiceError", "ShuttingDownError", "WorkerCrashedError", "envelope",
    "internal_answer", "kdqp_error_answer", "read_envelope", "status_of",
]
