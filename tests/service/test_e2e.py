"""End to end: a real ``kdqp serve`` (uvicorn) on a free loopback port, driven over TCP."""

from __future__ import annotations

import concurrent.futures
import contextlib
import json
import os
import signal
import threading
import time
from collections.abc import Iterator
from typing import Any

import httpx
import numpy as np
import pytest

import kdqp
from kdqp.client import Client, RemoteRequestError, ServiceUnavailableError
from kdqp.paper import paper_request
from kdqp.service.testing import ServerProcess, serve

pytestmark = pytest.mark.slow

WORKERS = 2
DEADLINE_S = 3.0
JSON = {"Content-Type": "application/json"}


@pytest.fixture(scope="module")
def server() -> Iterator[ServerProcess]:
    env = {"KDQP_TEST_HOOKS": "1", "KDQP_PLAN_TIMEOUT_S": str(DEADLINE_S),
           "KDQP_QUEUE_SIZE": "2", "KDQP_LOG_LEVEL": "warning"}
    with serve(env, workers=WORKERS) as srv:
        yield srv


def test_binds_loopback(server: ServerProcess) -> None:
    assert server.url.startswith("http://127.0.0.1:")
    assert httpx.get(f"{server.url}/v1/health").json()["status"] == "ok"


def test_paper_request_same_trajectory_as_in_process(server: ServerProcess) -> None:
    request = paper_request()
    with Client(server.url) as client:
        remote = client.plan(request)
    local = kdqp.plan(request).arrays()
    assert remote.status == local.status == "ok"
    assert isinstance(remote.t, np.ndarray) and np.shape(remote.t) == np.shape(local.t) == (630,)
    np.testing.assert_allclose(remote.t, local.t, rtol=0, atol=1e-12)
    for a, b in zip(remote.robots, local.robots, strict=True):
        assert a.name == b.name and np.shape(a.q) == np.shape(b.q) == (630, 7)
        np.testing.assert_allclose(a.q, b.q, rtol=0, atol=1e-9)
        np.testing.assert_allclose(a.qd, b.qd, rtol=0, atol=1e-7)
    assert remote.diagnostics.steps == local.diagnostics.steps


def test_sync_client_methods(server: ServerProcess) -> None:
    with Client(server.url) as client:
        assert client.health()["workers"] == WORKERS
        assert client.info()["limits"]["plan_timeout_s"] == DEADLINE_S
        assert "roboturb" in client.robots()
        assert len(client.robot("roboturb").joints) == 7
        seen: list[tuple[int, int]] = []
        result = client.plan(paper_request(dt=0.05), progress=lambda d, t: seen.append((d, t)))
        assert result.status == "ok" and seen[-1][0] == seen[-1][1] == len(result.t)
        bad = paper_request(dt=0.05)
        bad["robots"][0]["joints"][0]["type"] = "spherical"
        with pytest.raises(RemoteRequestError) as info:
            client.plan(bad)
        assert info.value.status == 422 and info.value.field == "robots[0].joints[0].type"
        assert isinstance(info.value, kdqp.RequestError)


def test_worker_exception_logged_with_request_id(server: ServerProcess) -> None:
    """The worker logs the traceback under the request id; the answer carries the id only."""
    r = httpx.post(f"{server.url}/v1/plan", json=paper_request(dt=0.1), timeout=30,
                   headers={"X-Kdqp-Test-Hook": "raise", "X-Request-Id": "e2e-raise-7"})
    assert r.status_code == 503 and r.json()["error"]["request_id"] == "e2e-raise-7"
    assert "simulated" not in r.text
    assert _until(lambda: "e2e-raise-7" in server.log(), 5)
    log = server.log()
    after = log[log.index("e2e-raise-7"):]
    assert "Traceback" in after and "RuntimeError: simulated internal failure" in after


def test_50mb_body_refused_fast(server: ServerProcess) -> None:
    start = time.monotonic()
    r = httpx.post(f"{server.url}/v1/plan", content=b" " * 50_000_000, headers=JSON,
                   timeout=30)
    assert r.status_code == 413
    assert r.json()["error"]["limit"] == "max_body_bytes"
    assert time.monotonic() - start < 5.0
    assert httpx.get(f"{server.url}/v1/health").status_code == 200


def test_50mb_chunked_body_refused_fast(server: ServerProcess) -> None:
    def chunks() -> Iterator[bytes]:
        for _ in range(50):
            yield b" " * 1_000_000

    start = time.monotonic()
    r = httpx.post(f"{server.url}/v1/plan", content=chunks(), headers=JSON, timeout=30)
    assert r.status_code == 413
    assert time.monotonic() - start < 5.0


def test_million_waypoints_refused_fast(server: ServerProcess) -> None:
    request = paper_request(dt=0.05)
    trajectory = request["task"]["trajectory"]
    pose = trajectory["poses"][0]
    trajectory["times"] = [i * 1e-3 for i in range(1_000_000)]
    trajectory["poses"] = [pose] * 1_000_000
    body = json.dumps(request).encode()
    start = time.monotonic()
    r = httpx.post(f"{server.url}/v1/plan", content=body, headers=JSON, timeout=30)
    assert r.status_code == 413
    assert time.monotonic() - start < 5.0


def test_non_finite_literal_over_tcp(server: ServerProcess) -> None:
    text = json.dumps(paper_request(dt=0.05)).replace('"dt": 0.05', '"dt": NaN')
    r = httpx.post(f"{server.url}/v1/plan", content=text.encode(), headers=JSON)
    assert r.status_code == 422 and r.json()["error"]["field"] == "dt"
    assert "nan" not in r.text.lower()


def test_hang_killed_at_deadline_while_health_answers(server: ServerProcess) -> None:
    outcome: dict[str, Any] = {}

    def hang() -> None:
        start = time.monotonic()
        r = httpx.post(f"{server.url}/v1/plan", json=paper_request(dt=0.05),
                       headers={"X-Kdqp-Test-Hook": "hang"}, timeout=30)
        outcome.update(response=r, elapsed=time.monotonic() - start)

    thread = threading.Thread(target=hang)
    thread.start()
    time.sleep(0.5)
    latencies = []
    while thread.is_alive():
        start = time.monotonic()
        health = httpx.get(f"{server.url}/v1/health", timeout=5)
        latencies.append(time.monotonic() - start)
        assert health.status_code == 200
        # another plan is served by the other worker meanwhile
        if len(latencies) == 3:
            assert httpx.post(f"{server.url}/v1/plan", json=paper_request(dt=0.1),
                              timeout=10).status_code == 200
        time.sleep(0.1)
    thread.join()
    r = outcome["response"]
    assert r.status_code == 504
    assert r.json()["error"]["type"] == "PlanTimeout"
    assert DEADLINE_S - 0.1 <= outcome["elapsed"] < DEADLINE_S + 3.0
    assert len(latencies) >= 5 and max(latencies) < 1.0
    # the hung worker was replaced: the next plans succeed
    for _ in range(WORKERS + 1):
        assert httpx.post(f"{server.url}/v1/plan", json=paper_request(dt=0.1),
                          timeout=30).status_code == 200
    assert httpx.get(f"{server.url}/v1/health").json()["timeouts"] >= 1


def test_killed_worker_is_replaced(server: ServerProcess) -> None:
    before = server.worker_pids()
    assert len(before) == WORKERS
    compilers = server.worker_pids("compile")  # the process that admits requests
    assert len(compilers) == 1 and not set(compilers) & set(before)
    for pid in before + compilers:
        os.kill(pid, signal.SIGKILL)
    time.sleep(0.2)
    with Client(server.url) as client:
        result = client.plan(paper_request(dt=0.1))
        assert result.status == "ok"
        for _ in range(100):
            if client.health()["alive"] == WORKERS:
                break
            time.sleep(0.1)
        assert client.health()["alive"] == WORKERS
    after = server.worker_pids()
    assert len(after) == WORKERS and not set(after) & set(before)
    assert len(server.worker_pids("compile")) == 1
    assert server.worker_pids("compile") != compilers


def test_crash_gives_structured_503_then_next_plan_succeeds(server: ServerProcess) -> None:
    r = httpx.post(f"{server.url}/v1/plan", json=paper_request(dt=0.1),
                   headers={"X-Kdqp-Test-Hook": "crash"}, timeout=30)
    assert r.status_code == 503
    assert r.json()["error"]["type"] == "WorkerCrashed" and r.headers["Retry-After"] == "1"
    with Client(server.url) as client:
        assert client.plan(paper_request(dt=0.1)).status == "ok"


def test_load_only_200_or_503(server: ServerProcess) -> None:
    body = json.dumps(paper_request(dt=0.05)).encode()
    n = 4 * WORKERS

    def one(_: int) -> httpx.Response:
        return httpx.post(f"{server.url}/v1/plan", content=body, headers=JSON, timeout=60)

    start = time.monotonic()
    with concurrent.futures.ThreadPoolExecutor(n) as pool:
        responses = list(pool.map(one, range(n), timeout=90))
    assert time.monotonic() - start < 60
    codes = [r.status_code for r in responses]
    assert set(codes) <= {200, 503}, codes
    assert codes.count(200) >= WORKERS
    for r in responses:
        if r.status_code == 200:
            assert r.json()["status"] == "ok"
        else:
            assert r.json()["error"]["type"] == "Overloaded" and "Retry-After" in r.headers
    # the client turns a 503 into ServiceUnavailableError with retry_after
    with Client(server.url) as client, concurrent.futures.ThreadPoolExecutor(n) as pool:
        futures = [pool.submit(client.plan, paper_request(dt=0.05)) for _ in range(n)]
        for future in futures:
            try:
                assert future.result(timeout=90).status == "ok"
            except ServiceUnavailableError as exc:
                assert exc.status == 503 and exc.retry_after == 1.0


def _running(pid: int) -> bool:
    """Whether ``pid`` runs (a zombie does not)."""
    try:
        with open(f"/proc/{pid}/stat") as f:
            return f.read().rsplit(")", 1)[1].split()[0] != "Z"
    except FileNotFoundError:
        return False


@pytest.mark.parametrize("sig", [signal.SIGTERM, signal.SIGKILL])
def test_workers_end_with_the_server(sig: signal.Signals) -> None:
    """Even a worker hung in native code ends with the server (SIGTERM or SIGKILL)."""
    env = {"KDQP_LOG_LEVEL": "warning", "KDQP_TEST_HOOKS": "1", "KDQP_PLAN_TIMEOUT_S": "60"}
    with serve(env, workers=1) as srv:
        pids = srv.worker_pids()
        assert len(pids) == 1 and _running(pids[0])

        def hang() -> None:
            with contextlib.suppress(httpx.HTTPError):
                httpx.post(f"{srv.url}/v1/plan", json=paper_request(dt=0.1),
                           headers={"X-Kdqp-Test-Hook": "hang"}, timeout=30)

        thread = threading.Thread(target=hang)
        thread.start()
        for _ in range(100):
            if httpx.get(f"{srv.url}/v1/health").json()["busy"] == 1:
                break
            time.sleep(0.05)
        assert httpx.get(f"{srv.url}/v1/health").json()["busy"] == 1
        os.kill(srv.pid, sig)
        srv.process.wait(15)
        thread.join(30)
        deadline = time.monotonic() + 10
        while _running(pids[0]) and time.monotonic() < deadline:
            time.sleep(0.05)
        assert not _running(pids[0])


def _health(server: ServerProcess) -> dict[str, Any]:
    return dict(httpx.get(f"{server.url}/v1/health", timeout=5).json())


def _until(predicate: Any, timeout: float) -> bool:
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        if predicate():
            return True
        time.sleep(0.05)
    return bool(predicate())


def test_abandoned_plans_free_their_place(server: ServerProcess) -> None:
    """A client that gives up leaves the queue; a running plan's worker is replaced."""
    assert _until(lambda: _health(server)["idle"] == WORKERS, 10)
    replaced, timeouts = _health(server)["replaced"], _health(server)["timeouts"]

    def give_up(hook: str) -> None:
        with contextlib.suppress(httpx.TimeoutException):
            httpx.post(f"{server.url}/v1/plan", json=paper_request(dt=0.1),
                       headers={"X-Kdqp-Test-Hook": hook}, timeout=0.5)

    threads = [threading.Thread(target=give_up, args=("hang",)) for _ in range(WORKERS + 1)]
    for thread in threads:
        thread.start()
    for thread in threads:
        thread.join()
    # both hung plans are abandoned long before their deadline, the queued one too
    assert _until(lambda: _health(server)["busy"] == 0 and _health(server)["queued"] == 0,
                  DEADLINE_S - 1.0)
    assert _health(server)["timeouts"] == timeouts
    assert _until(lambda: _health(server)["replaced"] >= replaced + WORKERS, DEADLINE_S)
    assert _until(lambda: _health(server)["idle"] == WORKERS, 10)
    with Client(server.url) as client:
        assert client.plan(paper_request(dt=0.1)).status == "ok"
