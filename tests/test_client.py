"""kdqp.Client / kdqp.AsyncClient against the app in process (httpx.ASGITransport)."""

from __future__ import annotations

import asyncio
import math
from collections.abc import Iterator
from typing import Any

import httpx
import numpy as np
import pytest
from pydantic import SecretStr

import kdqp
from kdqp.client import (
    AsyncClient,
    AuthError,
    Client,
    NotFoundError,
    PlanTimeoutError,
    RemoteError,
    RemoteRequestError,
    RemoteUnreachableError,
    ServiceUnavailableError,
    ServiceUnreachableError,
)
from kdqp.paper import paper_request
from kdqp.service.settings import Settings
from kdqp.service.testing import LoopThread


@pytest.fixture(scope="module")
def harness() -> Iterator[LoopThread]:
    settings = Settings(workers=2, queue_size=0, test_hooks=True, plan_timeout_s=2,
                        max_robots=2, api_token=SecretStr("tkn"))
    with LoopThread(settings) as h:
        yield h


def client(h: LoopThread, token: str | None = "tkn", retries: int = 3) -> AsyncClient:
    return AsyncClient("http://127.0.0.1", token=token,
                       transport=httpx.ASGITransport(app=h.app), retries=retries)


def test_lazy_exports() -> None:
    assert kdqp.Client is Client and kdqp.AsyncClient is AsyncClient
    assert issubclass(RemoteError, kdqp.KdqpError)
    assert not hasattr(kdqp.client, "HTTPError")  # no name shadowing httpx's
    assert issubclass(RemoteRequestError, kdqp.RequestError)
    assert issubclass(RemoteUnreachableError, kdqp.UnreachableError)


def test_service_methods(harness: LoopThread) -> None:
    async def go() -> tuple[Any, ...]:
        async with client(harness) as c:
            return await c.health(), await c.info(), await c.robots(), await c.robot("roboturb")

    health, info, robots, robot = harness.run(go())
    assert health["status"] == "ok" and health["workers"] == 2
    assert info["version"] == kdqp.__version__ and info["auth"] is True
    assert "roboturb" in robots
    assert isinstance(robot, kdqp.schemas.RobotSpec) and len(robot.joints) == 7


def test_plan_returns_arrays_equal_to_in_process(harness: LoopThread) -> None:
    request = paper_request(dt=0.05)

    async def go() -> kdqp.PlanResult:
        async with client(harness) as c:
            return await c.plan(kdqp.parse_request(request))  # a model is accepted too

    remote = harness.run(go())
    local = kdqp.plan(request).arrays()
    assert isinstance(remote.t, np.ndarray)
    for a, b in zip(remote.robots, local.robots, strict=True):
        assert isinstance(a.q, np.ndarray) and isinstance(a.qd, np.ndarray)
        assert a.q.dtype == np.float64
        np.testing.assert_allclose(a.q, b.q, rtol=0, atol=1e-9)
        np.testing.assert_allclose(a.qd, b.qd, rtol=0, atol=1e-7)


def test_errors_carry_status_and_body(harness: LoopThread) -> None:
    bad = paper_request(dt=0.05)
    bad["robots"][0]["joints"][1]["axis"] = [0, 0, 0]
    too_many = paper_request(dt=0.05)
    too_many["robots"].append(dict(too_many["robots"][0], name="third"))

    async def go() -> list[BaseException]:
        out: list[BaseException] = []
        async with client(harness) as c:
            for coro in (c.plan(bad), c.plan(too_many), c.robot("nope")):
                try:
                    await coro
                except BaseException as exc:
                    out.append(exc)
        async with client(harness, token=None) as c:
            try:
                await c.info()
            except BaseException as exc:
                out.append(exc)
        return out

    invalid, limit, missing, unauthorised = harness.run(go())
    assert isinstance(invalid, RemoteRequestError) and isinstance(invalid, kdqp.RequestError)
    assert invalid.status == 422 and invalid.field == "robots[0].joints[1].axis"
    assert invalid.body is not None and invalid.body["error"]["type"] == "RequestError"
    assert "HTTP 422" in str(invalid)
    assert isinstance(limit, RemoteRequestError) and limit.status == 413
    assert limit.body is not None and limit.body["error"]["limit"] == "max_robots"
    assert isinstance(missing, NotFoundError) and missing.status == 404
    assert isinstance(unauthorised, AuthError) and unauthorised.status == 401


def test_timeout_and_crash_map_to_exceptions(harness: LoopThread) -> None:
    async def go(hook: str) -> BaseException:
        async with client(harness, retries=0) as c:  # the answers themselves, not retried
            c._http.headers["X-Kdqp-Test-Hook"] = hook
            try:
                await c.plan(paper_request(dt=0.1))
            except BaseException as exc:
                return exc
        raise AssertionError("no error")

    timeout = harness.run(go("hang"))
    assert isinstance(timeout, PlanTimeoutError) and timeout.status == 504
    crash = harness.run(go("crash"))
    assert isinstance(crash, ServiceUnavailableError) and crash.status == 503
    assert crash.retry_after == 1.0 and crash.type == "WorkerCrashed"


def test_overload_is_service_unavailable(harness: LoopThread) -> None:
    async def go() -> list[Any]:
        async with client(harness, retries=0) as c:  # the answers themselves, not retried
            c._http.headers["X-Kdqp-Test-Hook"] = "sleep:0.3"
            return list(await asyncio.gather(*(c.plan(paper_request(dt=0.1))
                                               for _ in range(4)), return_exceptions=True))

    outcomes = harness.run(go())
    ok = [o for o in outcomes if isinstance(o, kdqp.PlanResult)]
    refused = [o for o in outcomes if isinstance(o, ServiceUnavailableError)]
    assert len(ok) == 2 and len(refused) == 2  # 2 workers, no queue
    assert all(e.type == "Overloaded" and e.retry_after == 1.0 for e in refused)


def test_progress_callback_and_bar(harness: LoopThread, capsys: pytest.CaptureFixture[str]
                                   ) -> None:
    seen: list[tuple[int, int]] = []

    async def go() -> tuple[kdqp.PlanResult, kdqp.PlanResult]:
        async with client(harness) as c:
            first = await c.plan(paper_request(dt=0.02), progress=lambda d, t: seen.append((d, t)))
            second = await c.plan(paper_request(dt=0.05), progress=True)
            return first, second

    first, second = harness.run(go())
    assert first.status == second.status == "ok"
    assert seen and seen[-1] == (len(first.t), len(first.t))
    assert [d for d, _ in seen] == sorted(d for d, _ in seen)
    assert "sample" in capsys.readouterr().err  # the tqdm bar wrote to stderr


def test_jobs_api(harness: LoopThread) -> None:
    async def go() -> tuple[dict[str, Any], kdqp.PlanResult, dict[str, Any]]:
        async with client(harness) as c:
            job_id = await c.submit(paper_request(dt=0.05))
            first = await c.job(job_id)
            result = await c.wait(job_id, poll_interval=0.02)
            c._http.headers["X-Kdqp-Test-Hook"] = "sleep:30"
            slow = await c.submit(paper_request(dt=0.05))
            await asyncio.sleep(0.2)
            cancelled = await c.cancel(slow)
            return first, result, cancelled

    first, result, cancelled = harness.run(go())
    assert first["state"] in ("queued", "running", "done")
    assert result.status == "ok" and isinstance(result.robots[0].q, np.ndarray)
    assert cancelled["state"] == "cancelled"


def test_failed_job_raises_like_plan(harness: LoopThread) -> None:
    refused = paper_request(dt=0.05)
    refused["solver"]["backend"] = "nope"  # refused when the job is submitted
    unreachable = paper_request(dt=0.05)  # valid: the job runs and fails in its worker
    for pose in unreachable["task"]["trajectory"]["poses"]:
        pose["position"][0] += 5.0

    async def go(request: dict[str, Any], progress: bool) -> BaseException:
        async with client(harness) as c:
            try:
                await c.plan(request, progress=progress)
            except BaseException as exc:
                return exc
        raise AssertionError("no error")

    exc = harness.run(go(refused, True))
    assert isinstance(exc, RemoteRequestError) and exc.status == 422
    assert exc.field == "solver.backend"
    as_job, direct = harness.run(go(unreachable, True)), harness.run(go(unreachable, False))
    for err in (as_job, direct):
        assert isinstance(err, RemoteUnreachableError) and err.status == 422
        assert isinstance(err, kdqp.UnreachableError)
    assert str(as_job) == str(direct)


def test_non_finite_request_refused_client_side() -> None:
    request = paper_request(dt=0.05)
    request["dt"] = math.nan

    async def go() -> None:
        async with AsyncClient("http://127.0.0.1", transport=httpx.MockTransport(
                lambda r: httpx.Response(500))) as c:
            await c.plan(request)

    with pytest.raises(kdqp.RequestError):
        asyncio.run(go())


def test_unreachable_service() -> None:
    def refuse(request: httpx.Request) -> httpx.Response:
        raise httpx.ConnectError("refused", request=request)

    with Client("http://127.0.0.1:9", transport=httpx.MockTransport(refuse)) as c, \
            pytest.raises(ServiceUnreachableError) as info:
        c.health()
    assert isinstance(info.value, ServiceUnavailableError)
    assert info.value.status is None and "cannot reach" in str(info.value)


@pytest.mark.parametrize(("error", "expected"), [
    (httpx.ConnectError, ServiceUnreachableError),
    (httpx.ConnectTimeout, ServiceUnreachableError),
    (httpx.ReadTimeout, PlanTimeoutError),
    (httpx.WriteTimeout, ServiceUnavailableError),
    (httpx.RemoteProtocolError, ServiceUnavailableError),
])
def test_transport_errors_told_apart(error: type[httpx.TransportError],
                                     expected: type[RemoteError]) -> None:
    """Connect failures, read timeouts and dropped connections are different exceptions."""
    def fail(request: httpx.Request) -> httpx.Response:
        raise error("boom", request=request)

    async def go() -> None:
        async with AsyncClient("http://127.0.0.1:9", transport=httpx.MockTransport(fail)) as c:
            await c.plan(paper_request(dt=0.1))

    with Client("http://127.0.0.1:9", transport=httpx.MockTransport(fail)) as c, \
            pytest.raises(RemoteError) as sync_info:
        c.plan(paper_request(dt=0.1))
    with pytest.raises(RemoteError) as async_info:
        asyncio.run(go())
    for info in (sync_info, async_info):
        assert type(info.value) is expected and info.value.status is None


def test_answer_without_envelope() -> None:
    """A proxy's HTML 502/503 is still mapped by its status, with its text."""
    def handler(request: httpx.Request) -> httpx.Response:
        code = 503 if request.url.path == "/v1/health" else 502
        return httpx.Response(code, text="<html>Bad Gateway</html>")

    with Client("http://127.0.0.1:1", transport=httpx.MockTransport(handler)) as c:
        with pytest.raises(ServiceUnavailableError) as unavailable:
            c.health()
        with pytest.raises(RemoteError) as gateway:
            c.info()
    assert unavailable.value.body is None and unavailable.value.type is None
    assert type(gateway.value) is RemoteError and gateway.value.status == 502
    assert "Bad Gateway" in gateway.value.message


@pytest.mark.parametrize(("job", "expected", "status"), [
    ({"state": "failed", "error": {"type": "WorkerCrashed", "message": "m", "field": None},
      "error_status": 503}, ServiceUnavailableError, 503),
    ({"state": "failed", "error": {"type": "LimitExceeded", "message": "m", "field": "dt",
                                   "limit": "max_samples"}, "error_status": None},
     RemoteRequestError, 413),
    ({"state": "cancelled", "error": None, "error_status": None}, RemoteError, None),
])
def test_job_errors_map_like_answers(job: dict[str, Any], expected: type[RemoteError],
                                     status: int | None) -> None:
    """A failed job raises what ``POST /v1/plan`` would have (status from the table)."""
    view = {"id": "j", "done_samples": 0, "total_samples": 0, "created_at": 0.0,
            "finished_at": 1.0, "result": None, **job}
    with Client("http://127.0.0.1:1", transport=httpx.MockTransport(
            lambda r: httpx.Response(200, json=view))) as c, \
            pytest.raises(RemoteError) as info:
        c.wait("j")
    assert type(info.value) is expected and info.value.status == status
    if job["error"] is not None:
        assert info.value.type == job["error"]["type"]
        assert info.value.body == {"error": job["error"]}


def test_sync_client_over_transport() -> None:
    """The synchronous client through a mock transport: requests and response handling."""
    sent: list[httpx.Request] = []
    result = kdqp.plan(paper_request(dt=0.1))

    def handler(request: httpx.Request) -> httpx.Response:
        sent.append(request)
        if request.url.path == "/v1/plan":
            return httpx.Response(200, content=result.model_dump_json().encode())
        if request.url.path == "/v1/robots":
            return httpx.Response(200, json={"robots": ["roboturb"]})
        return httpx.Response(422, json={"error": {"type": "UnreachableError",
                                                   "message": "no closure", "field": None}})

    with Client("http://127.0.0.1:1", token="abc", transport=httpx.MockTransport(handler)) as c:
        out = c.plan(paper_request(dt=0.1))
        assert c.robots() == ["roboturb"]
        with pytest.raises(RemoteUnreachableError) as info:
            c.info()
    assert isinstance(info.value, kdqp.UnreachableError) and info.value.status == 422
    assert sent[0].headers["authorization"] == "Bearer abc"
    assert sent[0].headers["content-type"] == "application/json"
    np.testing.assert_array_equal(out.robots[0].q, np.asarray(result.robots[0].q))


def test_non_conforming_result_is_http_error() -> None:
    def handler(request: httpx.Request) -> httpx.Response:
        return httpx.Response(200, json={"status": "ok", "t": [0.0], "robots": [],
                                         "diagnostics": {"max_task_error_m": None}})

    with Client("http://127.0.0.1:1", transport=httpx.MockTransport(handler)) as c, \
            pytest.raises(RemoteError) as info:
        c.plan(paper_request(dt=0.1))
    assert info.value.status == 200 and info.value.type == "InvalidResult"


@pytest.mark.parametrize(("status", "kind", "expected", "is_request_error"), [
    (422, "RequestError", RemoteRequestError, True),
    (422, "JointLimitError", RemoteRequestError, True),
    (413, "LimitExceeded", RemoteRequestError, True),
    (415, "UnsupportedMediaType", RemoteRequestError, True),
    (422, "UnreachableError", RemoteUnreachableError, False),
    (422, "SolverError", RemoteError, False),
    (422, "InfeasibleError", RemoteError, False),
    (503, "Overloaded", ServiceUnavailableError, False),
    (503, "InternalError", ServiceUnavailableError, False),
    (504, "PlanTimeout", PlanTimeoutError, False),
    (401, "Unauthorized", AuthError, False),
    (404, "NotFound", NotFoundError, False),
])
def test_error_mapping(status: int, kind: str, expected: type[RemoteError],
                       is_request_error: bool) -> None:
    body = {"error": {"type": kind, "message": "m", "field": "dt"}}
    with Client("http://127.0.0.1:1", transport=httpx.MockTransport(
            lambda r: httpx.Response(status, json=body, headers={"Retry-After": "2"}))) as c, \
            pytest.raises(RemoteError) as info:
        c.info()
    assert type(info.value) is expected
    assert isinstance(info.value, kdqp.RequestError) is is_request_error
    assert info.value.status == status and info.value.body == body
    assert info.value.type == kind and info.value.field == "dt" and info.value.retry_after == 2.0
