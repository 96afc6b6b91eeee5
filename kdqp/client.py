"""Python client of the kdqp planning service (``kdqp serve``).

Example::

    import kdqp
    from kdqp.paper import paper_request

    with kdqp.Client("http://127.0.0.1:8000") as client:
        result = client.plan(paper_request())       # PlanResult, q/qd as numpy arrays
        print(result.status, result.robots[0].q.shape)

:class:`Client` and :class:`AsyncClient` have the same methods. Errors answered by the
service are raised as :class:`HTTPError` (a :class:`~kdqp.errors.KdqpError`) carrying
the HTTP status and the server's error body; a 422 about the request is also a
:class:`~kdqp.errors.RequestError`, an unreachable task also an
:class:`~kdqp.errors.UnreachableError`, so code written for :func:`kdqp.plan` keeps
working.
"""

from __future__ import annotations

import asyncio
import json
import time
from collections.abc import Callable
from typing import Any

import httpx
from pydantic import ValidationError

from kdqp.errors import KdqpError, RequestError, UnreachableError
from kdqp.schemas import PlanRequest, PlanResult, RobotSpec

#: Default timeout of one HTTP exchange [s] (a plan through ``POST /v1/plan`` included).
DEFAULT_TIMEOUT = 300.0
#: Interval between two polls of a job [s].
POLL_INTERVAL = 0.1

ProgressArg = bool | Callable[[int, int], None]


class HTTPError(KdqpError):
    """An error answer of the service, or no answer at all.

    Attributes:
        status: HTTP status, or ``None`` when the service could not be reached.
        body: The server's JSON error body (``{"error": {"type", "message", "field"}}``),
            or ``None``.
        type: ``error.type`` of the body (``"RequestError"``, ``"Overloaded"``, ...).
        retry_after: ``Retry-After`` [s] of a 503, or ``None``.
    """

    def __init__(self, message: str, *, status: int | None, body: dict[str, Any] | None = None,
                 field: str | None = None, kind: str | None = None,
                 retry_after: float | None = None) -> None:
        KdqpError.__init__(self, message, field=field)
        self.status = status
        self.body = body
        self.type = kind
        self.retry_after = retry_after
        self.reason = message

    def __str__(self) -> str:
        where = f"HTTP {self.status}" if self.status is not None else "no answer"
        return f"{self.message} ({where})"


class RemoteRequestError(HTTPError, RequestError):
    """The service refused the request (422, 413, 415); ``field`` names where."""


class RemoteUnreachableError(HTTPError, UnreachableError):
    """The service found the task unreachable (422 ``UnreachableError``)."""

    residual = float("nan")


class ServiceUnavailableError(HTTPError):
    """The service is overloaded, its worker crashed, or it is unreachable (retry later)."""


class PlanTimeoutError(HTTPError):
    """The plan passed the service's deadline (504)."""


class AuthError(HTTPError):
    """Missing or wrong bearer token (401)."""


class NotFoundError(HTTPError):
    """Unknown robot model or job (404)."""


#: 422 error types that are not about the request's content (no RequestError).
_NOT_REQUEST_ERRORS = ("SolverError", "InfeasibleError", "PlanError")


def _error(response: httpx.Response) -> HTTPError:
    """The exception for an error answer."""
    try:
        body = response.json()
        err = body["error"]
        message, field, kind = str(err["message"]), err.get("field"), str(err["type"])
    except (ValueError, KeyError, TypeError):
        body, message, field, kind = None, response.text[:500] or response.reason_phrase, None, None
    retry = response.headers.get("retry-after")
    retry_after = float(retry) if retry and retry.replace(".", "", 1).isdigit() else None
    status = response.status_code
    cls: type[HTTPError] = HTTPError
    if status == 401:
        cls = AuthError
    elif status == 404:
        cls = NotFoundError
    elif status == 504:
        cls = PlanTimeoutError
    elif status == 503:
        cls = ServiceUnavailableError
    elif status == 422 and kind == "UnreachableError":
        cls = RemoteUnreachableError
    elif status in (413, 415) or (status == 422 and kind not in _NOT_REQUEST_ERRORS):
        cls = RemoteRequestError
    return cls(message, status=status, body=body, field=field, kind=kind,
               retry_after=retry_after)


def _encode(request: PlanRequest | dict[str, Any]) -> bytes:
    """The JSON body of a plan request (non-finite numbers refused here)."""
    doc = request.model_dump(mode="json", exclude_unset=True) if isinstance(
        request, PlanRequest) else request
    try:
        return json.dumps(doc, separators=(",", ":"), allow_nan=False).encode()
    except ValueError:
        raise RequestError("request", "non-finite numbers cannot be sent as JSON") from None
    except TypeError as exc:
        raise RequestError("request", f"not JSON-serialisable: {exc}") from None


def _result(content: bytes | dict[str, Any], status: int = 200) -> PlanResult:
    """A plan result from its JSON (or decoded JSON), with numpy arrays."""
    try:
        if isinstance(content, dict):
            return PlanResult.model_validate(content).arrays()
        return PlanResult.model_validate_json(content).arrays()
    except ValidationError as exc:
        raise HTTPError(f"the service answered a result that is not a PlanResult: "
                        f"{exc.errors()[0].get('msg', 'invalid')}", status=status,
                        kind="InvalidResult") from None


def _json(response: httpx.Response) -> Any:
    if response.status_code >= 400:
        raise _error(response)
    return response.json()


def _job_result(job: dict[str, Any]) -> PlanResult:
    """Result of a finished job, or its error raised."""
    if job["state"] == "done":
        return _result(job["result"])
    err = job.get("error") or {"type": "HTTPError", "message": f"job {job['state']}"}
    status = job.get("error_status")
    fake = httpx.Response(status or 503, json={"error": err})
    raise _error(fake)


class _Bar:
    """A tqdm bar over samples, or a user callback."""

    def __init__(self, progress: ProgressArg) -> None:
        self.callback = progress if callable(progress) else None
        self.bar: Any = None
        self.enabled = bool(progress)

    def update(self, done: int, total: int) -> None:
        if self.callback is not None:
            self.callback(done, total)
            return
        if not total:
            return
        if self.bar is None:
            from tqdm import tqdm

            self.bar = tqdm(total=total, unit="sample", desc="planning", leave=False)
        self.bar.n = done
        self.bar.refresh()

    def close(self) -> None:
        if self.bar is not None:
            self.bar.close()


def _headers(token: str | None) -> dict[str, str]:
    headers = {"Accept": "application/json"}
    if token:
        headers["Authorization"] = f"Bearer {token}"
    return headers


class Client:
    """Synchronous client.

    Args:
        base_url: Service address, e.g. ``"http://127.0.0.1:8000"``.
        token: Bearer token (the service's ``KDQP_API_TOKEN``), if any.
        timeout: Timeout of one HTTP exchange [s], a whole ``POST /v1/plan`` included.
        transport: An httpx transport (tests: a transport over the app in process).
    """

    def __init__(self, base_url: str = "http://127.0.0.1:8000", token: str | None = None,
                 timeout: float = DEFAULT_TIMEOUT,
                 transport: httpx.BaseTransport | None = None) -> None:
        self._http = httpx.Client(base_url=base_url, headers=_headers(token), timeout=timeout,
                                  transport=transport)

    def __enter__(self) -> Client:
        return self

    def __exit__(self, *_exc: object) -> None:
        self.close()

    def close(self) -> None:
        """Close the connections."""
        self._http.close()

    def _send(self, method: str, path: str, **kwargs: Any) -> httpx.Response:
        try:
            return self._http.request(method, path, **kwargs)
        except httpx.TimeoutException as exc:
            raise PlanTimeoutError(f"no answer in time: {exc}", status=None) from None
        except httpx.TransportError as exc:
            raise ServiceUnavailableError(f"cannot reach the service: {exc}",
                                          status=None) from None

    def health(self) -> dict[str, Any]:
        """``GET /v1/health``: liveness and worker counts."""
        out: dict[str, Any] = _json(self._send("GET", "/v1/health"))
        return out

    def info(self) -> dict[str, Any]:
        """``GET /v1/info``: version, QP backends, robot models, limits in force."""
        out: dict[str, Any] = _json(self._send("GET", "/v1/info"))
        return out

    def robots(self) -> list[str]:
        """Names of the shipped robot models."""
        return list(_json(self._send("GET", "/v1/robots"))["robots"])

    def robot(self, name: str) -> RobotSpec:
        """A shipped robot model as a request fragment."""
        return RobotSpec.model_validate(_json(self._send("GET", f"/v1/robots/{name}")))

    def plan(self, request: PlanRequest | dict[str, Any], *,
             progress: ProgressArg = False) -> PlanResult:
        """Plan through the service.

        Args:
            request: The plan request.
            progress: ``True`` for a tqdm bar, or a callback ``(done, total)``; then the
                plan runs as a job (``POST /v1/plans``) polled until done.

        Returns:
            The result with numpy arrays for ``t``, ``q`` and ``qd``.

        Raises:
            HTTPError: an error answer (a subclass per status).
        """
        if progress:
            return self.wait(self.submit(request), progress=progress)
        response = self._send("POST", "/v1/plan", content=_encode(request),
                              headers={"Content-Type": "application/json"})
        if response.status_code >= 400:
            raise _error(response)
        return _result(response.content)

    def submit(self, request: PlanRequest | dict[str, Any]) -> str:
        """Start a planning job; returns its id."""
        response = self._send("POST", "/v1/plans", content=_encode(request),
                              headers={"Content-Type": "application/json"})
        return str(_json(response)["id"])

    def job(self, job_id: str) -> dict[str, Any]:
        """State of a job (``JobView`` JSON)."""
        out: dict[str, Any] = _json(self._send("GET", f"/v1/plans/{job_id}"))
        return out

    def cancel(self, job_id: str) -> dict[str, Any]:
        """Cancel a job."""
        out: dict[str, Any] = _json(self._send("DELETE", f"/v1/plans/{job_id}"))
        return out

    def wait(self, job_id: str, *, progress: ProgressArg = False,
             poll_interval: float = POLL_INTERVAL, timeout: float | None = None) -> PlanResult:
        """Poll a job until it ends and return its result.

        Args:
            job_id: Job id from :meth:`submit`.
            progress: ``True`` for a tqdm bar, or a callback ``(done, total)``.
            poll_interval: Interval between polls [s].
            timeout: Longest wait [s] (``None``: no limit).
        """
        bar = _Bar(progress)
        deadline = None if timeout is None else time.monotonic() + timeout
        try:
            while True:
                job = self.job(job_id)
                bar.update(job["done_samples"], job["total_samples"])
                if job["state"] in ("done", "failed", "cancelled"):
                    return _job_result(job)
                if deadline is not None and time.monotonic() > deadline:
                    raise PlanTimeoutError("job still running", status=None)
                time.sleep(poll_interval)
        finally:
            bar.close()


class AsyncClient:
    """Asynchronous client: the methods of :class:`Client`, as coroutines.

    Args:
        base_url: Service address, e.g. ``"http://127.0.0.1:8000"``.
        token: Bearer token, if any.
        timeout: Timeout of one HTTP exchange [s].
        transport: An httpx async transport (tests: ``httpx.ASGITransport(app=app)``).
    """

    def __init__(self, base_url: str = "http://127.0.0.1:8000", token: str | None = None,
                 timeout: float = DEFAULT_TIMEOUT,
                 transport: httpx.AsyncBaseTransport | None = None) -> None:
        self._http = httpx.AsyncClient(base_url=base_url, headers=_headers(token),
                                       timeout=timeout, transport=transport)

    async def __aenter__(self) -> AsyncClient:
        return self

    async def __aexit__(self, *_exc: object) -> None:
        await self.close()

    async def close(self) -> None:
        """Close the connections."""
        await self._http.aclose()

    async def _send(self, method: str, path: str, **kwargs: Any) -> httpx.Response:
        try:
            return await self._http.request(method, path, **kwargs)
        except httpx.TimeoutException as exc:
            raise PlanTimeoutError(f"no answer in time: {exc}", status=None) from None
        except httpx.TransportError as exc:
            raise ServiceUnavailableError(f"cannot reach the service: {exc}",
                                          status=None) from None

    async def health(self) -> dict[str, Any]:
        """``GET /v1/health``."""
        out: dict[str, Any] = _json(await self._send("GET", "/v1/health"))
        return out

    async def info(self) -> dict[str, Any]:
        """``GET /v1/info``."""
        out: dict[str, Any] = _json(await self._send("GET", "/v1/info"))
        return out

    async def robots(self) -> list[str]:
        """Names of the shipped robot models."""
        return list(_json(await self._send("GET", "/v1/robots"))["robots"])

    async def robot(self, name: str) -> RobotSpec:
        """A shipped robot model as a request fragment."""
        return RobotSpec.model_validate(_json(await self._send("GET", f"/v1/robots/{name}")))

    async def plan(self, request: PlanRequest | dict[str, Any], *,
                   progress: ProgressArg = False) -> PlanResult:
        """Plan through the service (see :meth:`Client.plan`)."""
        if progress:
            return await self.wait(await self.submit(request), progress=progress)
        response = await self._send("POST", "/v1/plan", content=_encode(request),
                                    headers={"Content-Type": "application/json"})
        if response.status_code >= 400:
            raise _error(response)
        return _result(response.content)

    async def submit(self, request: PlanRequest | dict[str, Any]) -> str:
        """Start a planning job; returns its id."""
        response = await self._send("POST", "/v1/plans", content=_encode(request),
                                    headers={"Content-Type": "application/json"})
        return str(_json(response)["id"])

    async def job(self, job_id: str) -> dict[str, Any]:
        """State of a job."""
        out: dict[str, Any] = _json(await self._send("GET", f"/v1/plans/{job_id}"))
        return out

    async def cancel(self, job_id: str) -> dict[str, Any]:
        """Cancel a job."""
        out: dict[str, Any] = _json(await self._send("DELETE", f"/v1/plans/{job_id}"))
        return out

    async def wait(self, job_id: str, *, progress: ProgressArg = False,
                   poll_interval: float = POLL_INTERVAL,
                   timeout: float | None = None) -> PlanResult:
        """Poll a job until it ends and return its result (see :meth:`Client.wait`)."""
        bar = _Bar(progress)
        deadline = None if timeout is None else time.monotonic() + timeout
        try:
            while True:
                job = await self.job(job_id)
                bar.update(job["done_samples"], job["total_samples"])
                if job["state"] in ("done", "failed", "cancelled"):
                    return _job_result(job)
                if deadline is not None and time.monotonic() > deadline:
                    raise PlanTimeoutError("job still running", status=None)
                await asyncio.sleep(poll_interval)
        finally:
            bar.close()


__all__ = ["AsyncClient", "AuthError", "Client", "HTTPError", "NotFoundError",
           "PlanTimeoutError", "RemoteRequestError", "RemoteUnreachableError",
           "ServiceUnavailableError"]
