"""``/v1/batches``: batches in the service, results streamed as NDJSON."""

from __future__ import annotations

import json
import time
from collections.abc import Iterator
from typing import Any

import httpx
import pytest

from kdqp.batch import strip_timing
from kdqp.service.settings import Settings
from kdqp.service.testing import LoopThread, serve
from tests.batch.cases import in_process, short_request

JSON = {"Content-Type": "application/json"}
NDJSON = {"Content-Type": "application/x-ndjson"}


@pytest.fixture(scope="module")
def harness() -> Iterator[LoopThread]:
    settings = Settings(workers=1, batch_workers=2, max_batch=5, max_batches=2,
                        max_samples=5000, max_robots=3, plan_timeout_s=60, job_ttl_s=60)
    with LoopThread(settings) as h:
        yield h


def wait_done(h: LoopThread, batch_id: str) -> dict[str, Any]:
    for _ in range(600):
        view: dict[str, Any] = h.request("GET", f"/v1/batches/{batch_id}").json()
        if view["state"] != "running":
            return view
        time.sleep(0.1)
    raise AssertionError("the batch did not finish in 60 s")


def test_batch_answers_every_request_like_the_plan_route(harness: LoopThread) -> None:
    good = short_request() | {"id": "good"}
    too_long = short_request() | {"dt": 1e-4, "id": "long"}  # 62833 samples > 5000
    bad = {"robots": [], "id": 3}
    r = harness.request("POST", "/v1/batches", json=[good, too_long, bad, [1]], headers=JSON)
    assert r.status_code == 202, r.text
    view = r.json()
    assert view["total"] == 4 and view["executor"] == "local"
    assert r.headers["location"] == f"/v1/batches/{view['id']}"
    final = wait_done(harness, view["id"])
    assert final["state"] == "done" and final["done"] == 4
    assert final["counts"] == {"ok": 1, "error": 3}
    lines = harness.request("GET", view["results"]).text.splitlines()
    records = {rec["index"]: rec for rec in map(json.loads, lines)}
    assert sorted(records) == [0, 1, 2, 3]
    assert [records[i]["id"] for i in range(4)] == ["good", "long", 3, None]
    assert strip_timing(records[0]["result"]) == in_process(good)[1]
    assert records[1]["error"]["type"] == "LimitExceeded"
    assert records[1]["error"]["limit"] == "max_samples"
    assert records[2]["error"]["field"] == "robots"
    assert records[3]["error"]["type"] == "RequestError"


def test_ndjson_body_and_bad_lines(harness: LoopThread) -> None:
    body = (json.dumps(short_request()) + "\n\n{oops\n").encode()
    r = harness.request("POST", "/v1/batches", content=body, headers=NDJSON)
    assert r.status_code == 202, r.text
    final = wait_done(harness, r.json()["id"])
    assert final["total"] == 2 and final["counts"] == {"ok": 1, "error": 1}
    lines = harness.request("GET", final["results"]).text.splitlines()
    bad = next(rec for rec in map(json.loads, lines) if rec["status"] == "error")
    assert bad["index"] == 1 and bad["error"]["message"].startswith("line 3: invalid JSON")


@pytest.mark.parametrize(("body", "headers", "status", "kind"), [
    (b"[]", JSON, 422, "RequestError"),
    (b'{"robots": []}', JSON, 422, "RequestError"),
    (b"[1, 2, 3, 4, 5, 6]", JSON, 413, "LimitExceeded"),
    (b"[NaN]", JSON, 422, "RequestError"),
    (b"[]", {"Content-Type": "text/plain"}, 415, "UnsupportedMediaType"),
])
def test_bad_batches_are_refused_whole(harness: LoopThread, body: bytes,
                                       headers: dict[str, str], status: int,
                                       kind: str) -> None:
    r = harness.request("POST", "/v1/batches", content=body, headers=headers)
    assert r.status_code == status and r.json()["error"]["type"] == kind


def test_unknown_batch_is_404_and_cancel_stops_a_batch(harness: LoopThread) -> None:
    assert harness.request("GET", "/v1/batches/nope").status_code == 404
    assert harness.request("GET", "/v1/batches/nope/results").status_code == 404
    slow = [short_request() | {"dt": 2e-3}] * 5  # 3142 samples each
    r = harness.request("POST", "/v1/batches", json=slow, headers=JSON)
    view = harness.request("DELETE", f"/v1/batches/{r.json()['id']}").json()
    assert view["state"] == "cancelled" and view["done"] < 5


def test_results_stream_before_the_batch_is_done() -> None:
    """A real server: the first result line arrives while a long plan still runs."""
    env = {"KDQP_WORKERS": "1", "KDQP_BATCH_WORKERS": "2", "KDQP_MAX_SAMPLES": "200000"}
    # the long plan (12567 samples, ≈ 1 s) starts first, the short ones beside it
    requests = [short_request() | {"dt": 5e-4, "id": "long"}]
    requests += [short_request() | {"id": i} for i in range(3)]
    with serve(env, workers=1) as server, httpx.Client(base_url=server.url,
                                                        timeout=60) as client:
        batch_id = client.post("/v1/batches", json=requests).json()["id"]
        seen: list[dict[str, Any]] = []
        states = []
        with client.stream("GET", f"/v1/batches/{batch_id}/results") as stream:
            for line in stream.iter_lines():
                if line.strip():
                    seen.append(json.loads(line))
                    states.append(client.get(f"/v1/batches/{batch_id}").json()["state"])
        assert states[0] == "running"  # streamed while the long plan still ran
        assert seen[-1]["id"] == "long" and len(seen) == 4
        assert all(rec["status"] == "ok" for rec in seen)
        assert client.get(f"/v1/batches/{batch_id}").json()["state"] == "done"
