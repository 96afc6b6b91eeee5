"""The outermost ASGI layer of the service: request id, early body-size refusal, catch-all.

* every HTTP request gets an id (a sane incoming ``X-Request-Id``, or a fresh one),
  kept in ``request.state.request_id``, returned in the ``X-Request-Id`` header and
  logged with the answer's status and duration (one info line per request);
* a client that disconnects before its request is read is one info line (Starlette's
  ``ClientDisconnect``), not an error with a traceback;
* a ``Content-Length`` above ``max_body_bytes`` is refused (413) before the body is read;
* any exception escaping the application is logged with the request id and its
  traceback, and answered 503 ``InternalError`` carrying only the id (never a 500, never
  the exception's text).
"""

from __future__ import annotations

import json
import logging
import re
import time
import uuid

from starlette.requests import ClientDisconnect, Request
from starlette.types import ASGIApp, Message, Receive, Scope, Send

from kdqp.service.admission import limit_error
from kdqp.service.errors import ApiError, internal_answer
from kdqp.service.settings import Settings

log = logging.getLogger("kdqp.service")

REQUEST_ID_HEADER = "X-Request-Id"
_SANE_ID = re.compile(rb"[A-Za-z0-9._-]{1,64}")


def request_id(request: Request) -> str | None:
    """The id :class:`GuardMiddleware` gave ``request``."""
    value = getattr(request.state, "request_id", None)
    return value if isinstance(value, str) else None


async def send_json(send: Send, status: int, body: dict[str, object],
                    headers: dict[str, str] | None = None) -> None:
    """Answer with a JSON body through raw ASGI messages."""
    data = json.dumps(body).encode()
    raw = [(b"content-type", b"application/json"), (b"content-length", str(len(data)).encode())]
    raw += [(k.lower().encode(), v.encode()) for k, v in (headers or {}).items()]
    await send({"type": "http.response.start", "status": status, "headers": raw})
    await send({"type": "http.response.body", "body": data})


class GuardMiddleware:
    """Request id, ``Content-Length`` cap and the catch-all error answer (see the module).

    Args:
        app: The wrapped application.
        settings: The configuration (``max_body_bytes``).
    """

    def __init__(self, app: ASGIApp, settings: Settings) -> None:
        self.app = app
        self.settings = settings

    async def __call__(self, scope: Scope, receive: Receive, send: Send) -> None:
        """ASGI entry point."""
        if scope["type"] != "http":
            await self.app(scope, receive, send)
            return
        rid = self._request_id(scope)
        began = time.perf_counter()
        status: int | None = None

        async def tracked(message: Message) -> None:
            nonlocal status
            if message["type"] == "http.response.start":
                status = int(message["status"])
                message["headers"] = [*message.get("headers", []),
                                      (b"x-request-id", rid.encode())]
            await send(message)

        try:
            refusal = self._refusal(scope)
            if refusal is not None:
                await send_json(tracked, refusal.status, refusal.body(), refusal.headers)
            else:
                await self.app(scope, receive, tracked)
        except ClientDisconnect:
            log.info("%s %s: the client disconnected (request_id %s)", scope.get("method"),
                     scope.get("path"), rid)
            return
        except Exception:
            log.exception("unexpected error answering %s %s (request_id %s)",
                          scope.get("method"), scope.get("path"), rid)
            if status is None:
                answer_status, body = internal_answer(rid)
                await send_json(tracked, answer_status, body)
        log.info("%s %s %s %.3f s (request_id %s)", scope.get("method"), scope.get("path"),
                 status, time.perf_counter() - began, rid)

    @staticmethod
    def _request_id(scope: Scope) -> str:
        given = dict(scope.get("headers") or []).get(b"x-request-id", b"")
        rid = given.decode() if _SANE_ID.fullmatch(given) else uuid.uuid4().hex
        scope.setdefault("state", {})["request_id"] = rid
        return rid

    def _refusal(self, scope: Scope) -> ApiError | None:
        length = dict(scope.get("headers") or []).get(b"content-length")
        if length is None:
            return None
        try:
            size = int(length)
        except ValueError:
            return ApiError(400, "BadRequest", "invalid Content-Length")
        if size > self.settings.max_body_bytes:
            err = limit_error("body", "bytes", size, "max_body_bytes", self.settings)
            err.headers["Connection"] = "close"
            return err
        return None


__all__ = ["REQUEST_ID_HEADER", "GuardMiddleware", "request_id", "send_json"]
