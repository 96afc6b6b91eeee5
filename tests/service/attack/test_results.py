"""The big-result job and a polling storm (issue 15): a finished job with a ≈ 25 MB
result fetched by 20 clients at once. The result must be streamed from the job store,
not copied per request, so the server's memory stays under its figure and health keeps
answering (see :mod:`.harness`)."""

from __future__ import annotations

import concurrent.futures
import json
import math
import time

import httpx
import pytest

from kdqp.paper import paper_request
from tests.service.attack.harness import Monitor, attack_server, next_plan_succeeds

pytestmark = [pytest.mark.attack, pytest.mark.slow, pytest.mark.timeout(180)]

#: Samples of the big plan (the paper's two 7-joint arms): ≈ 25 MB of result JSON.
SAMPLES = 36_000
#: Concurrent GETs of the finished job.
POLLERS = 20


def wait_done(client: httpx.Client, url: str, timeout: float = 120.0) -> None:
    """Poll a job (its progress answers are small) until it is done."""
    end = time.monotonic() + timeout
    while time.monotonic() < end:
        with client.stream("GET", url) as r:
            assert r.status_code == 200
            head = b""
            for chunk in r.iter_bytes():
                head += chunk
                if len(head) > 4096:
                    break
        state = json.loads(head)["state"] if len(head) <= 4096 else "done"
        assert state in ("queued", "running", "done"), head[:300]
        if state == "done":
            return
        time.sleep(0.5)
    raise AssertionError(f"job not done within {timeout} s")


def fetch(client: httpx.Client, url: str) -> tuple[int, int]:
    """GET ``url`` streamed: status and bytes received."""
    size = 0
    with client.stream("GET", url) as r:
        for chunk in r.iter_bytes(1 << 16):
            size += len(chunk)
        return r.status_code, size


def test_big_result_polling_storm() -> None:
    env = {"KDQP_MAX_SAMPLES": str(SAMPLES + 100), "KDQP_MAX_RESULT_MB": "64",
           "KDQP_PLAN_TIMEOUT_S": "90"}
    request = paper_request(dt=2.0 * math.pi / (SAMPLES - 1))
    with attack_server(env) as server, httpx.Client(timeout=60) as client:
        r = client.post(f"{server.url}/v1/plans", json=request)
        assert r.status_code == 202, r.text[:300]
        url = f"{server.url}/v1/plans/{r.json()['id']}"
        wait_done(client, url)
        limits = httpx.Limits(max_connections=POLLERS, max_keepalive_connections=POLLERS)
        with Monitor(server) as mon, httpx.Client(timeout=120, limits=limits) as storm, \
                concurrent.futures.ThreadPoolExecutor(POLLERS) as pool:
            answers = list(pool.map(lambda _: fetch(storm, url), range(POLLERS)))
        assert {status for status, _ in answers} == {200}, answers
        sizes = {size for _, size in answers}
        assert len(sizes) == 1 and sizes.pop() > 20_000_000, answers
        job = client.get(url).json()
        assert job["state"] == "done" and abs(len(job["result"]["t"]) - SAMPLES) <= 1
        mon.check()
        next_plan_succeeds(server)
