"""Python client of the kdqp planning service (``kdqp serve``).

Example::

    import kdqp
    from kdqp.paper import paper_request

    with kdqp.Client("http://127.0.0.1:8000") as client:
        result = client.plan(paper_request())       # PlanResult, q/qd as numpy arrays
        print(result.status, result.robots[0].q.shape)

:class:`Client` and :class:`AsyncClient` have the same methods: both build their
requests and read the answers in :class:`_BaseClient` and only add the transport calls.

Exceptions (all :class:`~kdqp.errors.KdqpError`)::

    RemoteError                  an error answer of the service, or no answer at all
    ├── RemoteRequestError       413, 415, 422 about the request (also a RequestError)
    ├── RemoteUnreachableError   422 UnreachableError (also an UnreachableError)
    ├── AuthError                401
    ├── NotFoundError            404
    ├── PlanTimeoutError         504, or no answer within the client's read timeout
    └── ServiceUnavailableError  503 (Overloaded, WorkerCrashed, InternalError, ...)
        └── ServiceUnreachableError  no connection (refused, DNS, connect timeout)

so code written for :func:`kdqp.plan` keeps working.

URDF robots are converted here, before a plan is sent: the service reads URDF text only
and refuses collision meshes it cannot read, so every ``robots[i].urdf`` (text or a
file path) becomes its joints, tool and collision links on this machine, meshes read
through ``package_dirs``/``mesh_dir`` and their hulls simplified to
``max_hull_vertices`` (:func:`kdqp.models.convert.convert_request`). The conversion's
wall time is added to the result's ``diagnostics.setup_time_s``.
"""

from __future__ import annotations

import asyncio
import json
import os
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import TYPE_CHECKING, Any, Generic, TypeVar

import httpx
from pydantic import ValidationError

from kdqp.errors import KdqpError, RequestError, UnreachableError
from kdqp.models.convert import Converted, convert_request
from kdqp.models.hulls import DEFAULT_MAX_HULL_VERTICES, check_budget
from kdqp.models.urdf import PackageDirs
from kdqp.schemas import PlanRequest, PlanResult, RobotSpec
from kdqp.service.errors import PLANNING_ERRORS, read_envelope, status_of

if TYPE_CHECKING:
    from kdqp.control_client import AsyncControlSession, ControlSession

#: Default timeout of one HTTP exchange [s] (a plan through ``POST /v1/plan`` included).
DEFAULT_TIMEOUT = 300.0
#: Interval between two polls of a job [s].
POLL_INTERVAL = 0.1
#: Retries of an idempotent call answered 503 with ``Retry-After`` (``retries=``).
DEFAULT_RETRIES = 3
#: Longest wait before a retry [s], whatever ``Retry-After`` says.
MAX_RETRY_WAIT = 30.0

ProgressArg = bool | Callable[[int, int], None]
T = TypeVar("T")


class RemoteError(KdqpError):
    """An error answer of the service, or no answer at all.

    Attributes:
        status: HTTP status, or ``None`` when the service gave no answer.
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


class RemoteRequestError(RemoteError, RequestError):
    """The service refused the request (422, 413, 415); ``field`` names where."""


class RemoteUnreachableError(RemoteError, UnreachableError):
    """The service found the task unreachable (422 ``UnreachableError``)."""

    residual = float("nan")


class ServiceUnavailableError(RemoteError):
    """The service is overloaded, its worker crashed or it failed (503; retry later)."""


class ServiceUnreachableError(ServiceUnavailableError):
    """No connection to the service (refused, unknown host, connect timeout)."""


class PlanTimeoutError(RemoteError):
    """The plan passed the service's deadline (504), or no answer came in time."""


class AuthError(RemoteError):
    """Missing or wrong bearer token (401)."""


class NotFoundError(RemoteError):
    """Unknown robot model or job (404)."""


#: Exception class of an error status (a 422 is refined by ``error.type``).
_CLASS_OF_STATUS: dict[int, type[RemoteError]] = {
    401: AuthError, 404: NotFoundError, 413: RemoteRequestError, 415: RemoteRequestError,
    422: RemoteRequestError, 503: ServiceUnavailableError, 504: PlanTimeoutError,
}


def remote_error(status: int, body: Any, retry_after: float | None = None,
                 text: str = "") -> RemoteError:
    """The exception for an error answer: the one status → exception mapper.

    Args:
        status: HTTP status of the answer.
        body: Its decoded JSON (an error envelope, see :mod:`kdqp.service.errors`).
        retry_after: Its ``Retry-After`` [s].
        text: Its text, shown when the body is not an envelope.
    """
    error = read_envelope(body) or {}
    kind = error.get("type")
    cls = _CLASS_OF_STATUS.get(status, RemoteError)
    if status == 422 and kind == "UnreachableError":
        cls = RemoteUnreachableError
    elif status == 422 and kind in PLANNING_ERRORS:
        cls = RemoteError
    field, message = error.get("field"), error.get("message") or text[:500] or f"HTTP {status}"
    out = cls(str(message), status=status, body=body if error else None,
              field=field if isinstance(field, str) else None, kind=kind,
              retry_after=retry_after)
    if isinstance(out, RequestError):  # every invalid field, as the library lists them
        listed = error.get("errors")
        out.errors = [{"field": str(e.get("field")), "reason": str(e.get("reason"))}
                      for e in listed if isinstance(e, dict)] if isinstance(listed, list) else []
        out.errors = out.errors or [{"field": str(out.field), "reason": out.message}]
    return out


def _retry_after(response: httpx.Response) -> float | None:
    value = response.headers.get("retry-after")
    return float(value) if value and value.replace(".", "", 1).isdigit() else None


def _transport_error(exc: httpx.TransportError) -> RemoteError:
    """The exception for an exchange that got no answer."""
    if isinstance(exc, httpx.ConnectError | httpx.ConnectTimeout):
        return ServiceUnreachableError(f"cannot reach the service: {exc}", status=None)
    if isinstance(exc, httpx.ReadTimeout):
        return PlanTimeoutError(f"no answer within the client's timeout: {exc}", status=None)
    return ServiceUnavailableError(f"the service did not answer: {type(exc).__name__}: {exc}",
                                   status=None)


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


def _checked(response: httpx.Response) -> httpx.Response:
    """``response`` itself, or its error raised."""
    if response.status_code >= 400:
        try:
            body = response.json()
        except ValueError:
            body = None
        raise remote_error(response.status_code, body, _retry_after(response),
                           response.text if body is None else "")
    return response


def _json_object(response: httpx.Response) -> dict[str, Any]:
    out: dict[str, Any] = _checked(response).json()
    return out


def _result(content: bytes | dict[str, Any], status: int = 200) -> PlanResult:
    """A plan result from its JSON (or decoded JSON), with numpy arrays."""
    try:
        if isinstance(content, dict):
            return PlanResult.model_validate(content).arrays()
        return PlanResult.model_validate_json(content).arrays()
    except ValidationError as exc:
        raise RemoteError(f"the service answered a result that is not a PlanResult: "
                          f"{exc.errors()[0].get('msg', 'invalid')}", status=status,
                          kind="InvalidResult") from None


def _with_setup(result: PlanResult, local: Converted) -> PlanResult:
    """``result`` with the local conversion's time added to its ``setup_time_s``."""
    result.diagnostics.setup_time_s += local.setup_time_s
    return result


def _job_result(job: dict[str, Any]) -> PlanResult:
    """Result of a finished job, or its error raised."""
    if job["state"] == "done":
        return _result(job["result"])
    error = job.get("error")
    if not isinstance(error, dict):
        raise RemoteError(f"job {job.get('id')} {job['state']}", status=None,
                          kind=f"Job{str(job['state']).capitalize()}")
    status = job.get("error_status") or status_of(error.get("type"))
    raise remote_error(int(status), {"error": error})


@dataclass(frozen=True)
class _Call(Generic[T]):
    """One HTTP exchange: what to send and how to read the answer."""

    method: str
    path: str
    parse: Callable[[httpx.Response], T]
    content: bytes | None = None
    headers: dict[str, str] = field(default_factory=dict)
    idempotent: bool = True  # safe to repeat after a 503 (every call of this client is)


def _plan_call(path: str, request: PlanRequest | dict[str, Any],
               parse: Callable[[httpx.Response], T]) -> _Call[T]:
    return _Call("POST", path, parse, _encode(request), {"Content-Type": "application/json"})


class _Bar:
    """A tqdm bar over samples (``progress=True``), a user callback, or nothing (``False``)."""

    def __init__(self, progress: ProgressArg) -> None:
        self.callback = progress if callable(progress) else None
        self.enabled = progress is True
        self.bar: Any = None

    def update(self, done: int, total: int) -> None:
        if self.callback is not None:
            self.callback(done, total)
            return
        if not self.enabled or not total:
            return
        if self.bar is None:
            from tqdm import tqdm

            self.bar = tqdm(total=total, unit="sample", desc="planning", leave=False)
        if done > self.bar.n:
            self.bar.update(done - self.bar.n)  # samples, so that the rate is samples/s

    def close(self) -> None:
        if self.bar is not None:
            self.bar.close()


class _Poll:
    """The state of waiting for a job: progress display and deadline."""

    def __init__(self, progress: ProgressArg, timeout: float | None) -> None:
        self.bar = _Bar(progress)
        self.deadline = None if timeout is None else time.monotonic() + timeout

    def outcome(self, job: dict[str, Any]) -> PlanResult | None:
        """The job's result (or its error raised) once it ended; ``None`` while it runs."""
        self.bar.update(job["done_samples"], job["total_samples"])
        if job["state"] in ("done", "failed", "cancelled"):
            return _job_result(job)
        if self.deadline is not None and time.monotonic() > self.deadline:
            raise PlanTimeoutError("job still running", status=None)
        return None


class _BaseClient:
    """What both clients share: the calls, the headers, the reading of every answer.

    Args:
        token: Bearer token (the service's ``KDQP_API_TOKEN``), if any.
        retries: How many times an idempotent call answered 503 with ``Retry-After`` is
            repeated, after waiting that long (at most :data:`MAX_RETRY_WAIT`); 0: never.
        urdf: Options of the local URDF conversion (``package_dirs``, ``mesh_dir``,
            ``max_hull_vertices``; see :func:`kdqp.models.convert.convert_request`).
    """

    def __init__(self, token: str | None, retries: int = DEFAULT_RETRIES,
                 urdf: dict[str, Any] | None = None) -> None:
        self._headers = {"Accept": "application/json"}
        if token:
            self._headers["Authorization"] = f"Bearer {token}"
        if isinstance(retries, bool) or not isinstance(retries, int) or retries < 0:
            raise ValueError("retries must be an integer ≥ 0")
        self._retries = retries
        self._urdf = dict(urdf or {})
        check_budget(self._urdf.get("max_hull_vertices", DEFAULT_MAX_HULL_VERTICES))

    def _local(self, request: PlanRequest | dict[str, Any]) -> Converted:
        """The request with its URDF robots converted here (meshes read, hulls built)."""
        return convert_request(request, **self._urdf)

    def _retry_wait(self, call: _Call[Any], response: httpx.Response, attempt: int
                    ) -> float | None:
        """How long to wait before repeating ``call`` [s], or ``None`` not to repeat it."""
        if response.status_code != 503 or not call.idempotent or attempt >= self._retries:
            return None
        after = _retry_after(response)
        return None if after is None else min(after, MAX_RETRY_WAIT)

    @staticmethod
    def _health() -> _Call[dict[str, Any]]:
        return _Call("GET", "/v1/health", _json_object)

    @staticmethod
    def _info() -> _Call[dict[str, Any]]:
        return _Call("GET", "/v1/info", _json_object)

    @staticmethod
    def _robots() -> _Call[list[str]]:
        return _Call("GET", "/v1/robots", lambda r: list(_json_object(r)["robots"]))

    @staticmethod
    def _robot(name: str) -> _Call[RobotSpec]:
        return _Call("GET", f"/v1/robots/{name}",
                     lambda r: RobotSpec.model_validate(_json_object(r)))

    @staticmethod
    def _plan(local: Converted) -> _Call[PlanResult]:
        return _plan_call("/v1/plan", local.request, lambda r: _with_setup(
            _result(_checked(r).content), local))

    @staticmethod
    def _submit(local: Converted) -> _Call[str]:
        return _plan_call("/v1/plans", local.request, lambda r: str(_json_object(r)["id"]))

    @staticmethod
    def _job(job_id: str) -> _Call[dict[str, Any]]:
        return _Call("GET", f"/v1/plans/{job_id}", _json_object)

    @staticmethod
    def _cancel(job_id: str) -> _Call[dict[str, Any]]:
        return _Call("DELETE", f"/v1/plans/{job_id}", _json_object)

    def _control_headers(self) -> dict[str, str]:
        """Handshake headers of a control session (the token only)."""
        return {k: v for k, v in self._headers.items() if k == "Authorization"}

    @staticmethod
    def _arguments(call: _Call[Any]) -> dict[str, Any]:
        """Keyword arguments of ``httpx.(Async)Client.request`` for ``call``."""
        return {"content": call.content, "headers": call.headers or None}


class Client(_BaseClient):
    """Synchronous client.

    Args:
        base_url: Service address, e.g. ``"http://127.0.0.1:8000"``.
        token: Bearer token (the service's ``KDQP_API_TOKEN``), if any.
        timeout: Timeout of one HTTP exchange [s], a whole ``POST /v1/plan`` included.
        transport: An httpx transport (tests: a transport over the app in process).
        retries: Retries of a call answered 503 with ``Retry-After`` (every call of the
            client is idempotent: reads, plans and cancels); 0 turns them off.
        package_dirs: Where ``package://`` mesh URIs of a robot's URDF resolve
            (``{package: folder}`` or folders holding packages).
        mesh_dir: Folder relative mesh paths of URDF *text* resolve from (a URDF file's
            own folder otherwise).
        max_hull_vertices: Vertex budget of each mesh's convex hull (default
            :data:`~kdqp.models.hulls.DEFAULT_MAX_HULL_VERTICES`; 4 … 4096).
    """

    def __init__(self, base_url: str = "http://127.0.0.1:8000", token: str | None = None,
                 timeout: float = DEFAULT_TIMEOUT,
                 transport: httpx.BaseTransport | None = None,
                 retries: int = DEFAULT_RETRIES, *,
                 package_dirs: PackageDirs = (), mesh_dir: str | os.PathLike[str] | None = None,
                 max_hull_vertices: int = DEFAULT_MAX_HULL_VERTICES) -> None:
        super().__init__(token, retries, {"package_dirs": package_dirs, "mesh_dir": mesh_dir,
                                          "max_hull_vertices": max_hull_vertices})
        self._http = httpx.Client(base_url=base_url, headers=self._headers, timeout=timeout,
                                  transport=transport)

    def __enter__(self) -> Client:
        return self

    def __exit__(self, *_exc: object) -> None:
        self.close()

    def close(self) -> None:
        """Close the connections."""
        self._http.close()

    def _do(self, call: _Call[T]) -> T:
        for attempt in range(self._retries + 1):
            try:
                response = self._http.request(call.method, call.path, **self._arguments(call))
            except httpx.TransportError as exc:
                raise _transport_error(exc) from None
            wait = self._retry_wait(call, response, attempt)
            if wait is None:
                break
            time.sleep(wait)
        return call.parse(response)

    def health(self) -> dict[str, Any]:
        """``GET /v1/health``: liveness and worker counts."""
        return self._do(self._health())

    def info(self) -> dict[str, Any]:
        """``GET /v1/info``: version, QP backends, robot models, limits in force."""
        return self._do(self._info())

    def robots(self) -> list[str]:
        """Names of the shipped robot models."""
        return self._do(self._robots())

    def robot(self, name: str) -> RobotSpec:
        """A shipped robot model as a request fragment."""
        return self._do(self._robot(name))

    def plan(self, request: PlanRequest | dict[str, Any], *,
             progress: ProgressArg = False) -> PlanResult:
        """Plan through the service.

        Args:
            request: The plan request; a robot's ``urdf`` (text or a file path) is
                converted here, meshes included (see the module notes).
            progress: ``True`` for a tqdm bar, or a callback ``(done, total)``; then the
                plan runs as a job (``POST /v1/plans``) polled until done.

        Returns:
            The result with numpy arrays for ``t``, ``q`` and ``qd``.

        Raises:
            RemoteError: an error answer (a subclass per status), or no answer.
        """
        local = self._local(request)
        if progress:
            return _with_setup(self.wait(self._do(self._submit(local)), progress=progress),
                               local)
        return self._do(self._plan(local))

    def submit(self, request: PlanRequest | dict[str, Any]) -> str:
        """Start a planning job (URDF robots converted here first); returns its id."""
        return self._do(self._submit(self._local(request)))

    def control(self, description: PlanRequest | dict[str, Any], *, framing: str = "json",
                timeout: float = 10.0) -> ControlSession:
        """Open an online control session (WebSocket ``/v1/control``): one
        :class:`kdqp.Controller` in the service, a tick per ``session.step(...)``.

        Args:
            description: The controller description (a plan request without trajectories;
                its URDF robots are converted here, as for :meth:`plan`).
            framing: ``"json"`` or ``"binary"`` messages.
            timeout: Longest wait for the session to open and for each answer [s].

        Returns:
            The session (:class:`kdqp.control_client.ControlSession`; a context manager).
        """
        from kdqp.control_client import ControlSession, control_url

        return ControlSession(control_url(str(self._http.base_url)),
                              self._local(description).request,
                              headers=self._control_headers(), framing=framing,
                              timeout=timeout)

    def job(self, job_id: str) -> dict[str, Any]:
        """State of a job (``JobView`` JSON)."""
        return self._do(self._job(job_id))

    def cancel(self, job_id: str) -> dict[str, Any]:
        """Cancel a job."""
        return self._do(self._cancel(job_id))

    def wait(self, job_id: str, *, progress: ProgressArg = False,
             poll_interval: float = POLL_INTERVAL, timeout: float | None = None) -> PlanResult:
        """Poll a job until it ends and return its result.

        Args:
            job_id: Job id from :meth:`submit`.
            progress: ``True`` for a tqdm bar, or a callback ``(done, total)``.
            poll_interval: Interval between polls [s].
            timeout: Longest wait [s] (``None``: no limit).
        """
        poll = _Poll(progress, timeout)
        try:
            while (result := poll.outcome(self.job(job_id))) is None:
                time.sleep(poll_interval)
            return result
        finally:
            poll.bar.close()


class AsyncClient(_BaseClient):
    """Asynchronous client: the methods of :class:`Client`, as coroutines.

    Args:
        base_url: Service address, e.g. ``"http://127.0.0.1:8000"``.
        token: Bearer token, if any.
        timeout: Timeout of one HTTP exchange [s].
        transport: An httpx async transport (tests: ``httpx.ASGITransport(app=app)``).
        retries: Retries of a call answered 503 with ``Retry-After`` (see :class:`Client`).
        package_dirs: Where ``package://`` mesh URIs resolve (see :class:`Client`).
        mesh_dir: Folder relative mesh paths of URDF text resolve from.
        max_hull_vertices: Vertex budget of each mesh's convex hull.
    """

    def __init__(self, base_url: str = "http://127.0.0.1:8000", token: str | None = None,
                 timeout: float = DEFAULT_TIMEOUT,
                 transport: httpx.AsyncBaseTransport | None = None,
                 retries: int = DEFAULT_RETRIES, *,
                 package_dirs: PackageDirs = (), mesh_dir: str | os.PathLike[str] | None = None,
                 max_hull_vertices: int = DEFAULT_MAX_HULL_VERTICES) -> None:
        super().__init__(token, retries, {"package_dirs": package_dirs, "mesh_dir": mesh_dir,
                                          "max_hull_vertices": max_hull_vertices})
        self._http = httpx.AsyncClient(base_url=base_url, headers=self._headers,
                                       timeout=timeout, transport=transport)

    async def __aenter__(self) -> AsyncClient:
        return self

    async def __aexit__(self, *_exc: object) -> None:
        await self.close()

    async def close(self) -> None:
        """Close the connections."""
        await self._http.aclose()

    async def _do(self, call: _Call[T]) -> T:
        for attempt in range(self._retries + 1):
            try:
                response = await self._http.request(call.method, call.path,
                                                    **self._arguments(call))
            except httpx.TransportError as exc:
                raise _transport_error(exc) from None
            wait = self._retry_wait(call, response, attempt)
            if wait is None:
                break
            await asyncio.sleep(wait)
        return call.parse(response)

    async def health(self) -> dict[str, Any]:
        """``GET /v1/health``."""
        return await self._do(self._health())

    async def info(self) -> dict[str, Any]:
        """``GET /v1/info``."""
        return await self._do(self._info())

    async def robots(self) -> list[str]:
        """Names of the shipped robot models."""
        return await self._do(self._robots())

    async def robot(self, name: str) -> RobotSpec:
        """A shipped robot model as a request fragment."""
        return await self._do(self._robot(name))

    async def plan(self, request: PlanRequest | dict[str, Any], *,
                   progress: ProgressArg = False) -> PlanResult:
        """Plan through the service (see :meth:`Client.plan`; URDF robots are converted
        in a worker thread)."""
        local = await asyncio.to_thread(self._local, request)
        if progress:
            job_id = await self._do(self._submit(local))
            return _with_setup(await self.wait(job_id, progress=progress), local)
        return await self._do(self._plan(local))

    async def submit(self, request: PlanRequest | dict[str, Any]) -> str:
        """Start a planning job (URDF robots converted here first); returns its id."""
        return await self._do(self._submit(await asyncio.to_thread(self._local, request)))

    async def control(self, description: PlanRequest | dict[str, Any], *,
                      framing: str = "json", timeout: float = 10.0) -> AsyncControlSession:
        """Open an online control session (see :meth:`Client.control`)."""
        from kdqp.control_client import AsyncControlSession, control_url

        local = await asyncio.to_thread(self._local, description)
        return await AsyncControlSession.open(
            control_url(str(self._http.base_url)), local.request,
            headers=self._control_headers(), framing=framing, timeout=timeout)

    async def job(self, job_id: str) -> dict[str, Any]:
        """State of a job."""
        return await self._do(self._job(job_id))

    async def cancel(self, job_id: str) -> dict[str, Any]:
        """Cancel a job."""
        return await self._do(self._cancel(job_id))

    async def wait(self, job_id: str, *, progress: ProgressArg = False,
                   poll_interval: float = POLL_INTERVAL,
                   timeout: float | None = None) -> PlanResult:
        """Poll a job until it ends and return its result (see :meth:`Client.wait`)."""
        poll = _Poll(progress, timeout)
        try:
            while (result := poll.outcome(await self.job(job_id))) is None:
                await asyncio.sleep(poll_interval)
            return result
        finally:
            poll.bar.close()


__all__ = ["AsyncClient", "AuthError", "Client", "NotFoundError", "PlanTimeoutError",
           "RemoteError", "RemoteRequestError", "RemoteUnreachableError",
           "ServiceUnavailableError", "ServiceUnreachableError", "remote_error"]
