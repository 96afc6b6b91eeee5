"""?format=joint_trajectory|csv on POST /v1/plan and GET /v1/plans/{id} (in process)."""

from __future__ import annotations

import csv
import io
import time
from collections.abc import Iterator
from typing import Any

import pytest

import kdqp
from kdqp import export
from kdqp.paper import paper_request
from kdqp.schemas import PlanResult
from kdqp.service.formats import STATUS_HEADER
from kdqp.service.settings import Settings
from kdqp.service.state import TEST_HOOK_HEADER
from kdqp.service.testing import LoopThread

REQUEST = paper_request(dt=0.1)


@pytest.fixture(scope="module")
def harness() -> Iterator[LoopThread]:
    with LoopThread(Settings(workers=1, queue_size=4, plan_timeout_s=30, test_hooks=True,
                             max_jobs=8, job_ttl_s=60)) as h:
        yield h


@pytest.fixture(scope="module")
def expected() -> PlanResult:
    return kdqp.plan(REQUEST)


def finished_job(h: LoopThread, hook: str | None = None) -> tuple[str, dict[str, Any]]:
    headers = {TEST_HOOK_HEADER: hook} if hook else {}
    job_id = h.request("POST", "/v1/plans", json=REQUEST, headers=headers).json()["id"]
    deadline = time.monotonic() + 60
    while time.monotonic() < deadline:
        job = h.request("GET", f"/v1/plans/{job_id}").json()
        if job["state"] in ("done", "failed", "cancelled"):
            return job_id, job
        time.sleep(0.02)
    raise AssertionError("job did not finish")


def test_plan_as_joint_trajectories(harness: LoopThread, expected: PlanResult) -> None:
    r = harness.request("POST", "/v1/plan?format=joint_trajectory", json=REQUEST)
    assert r.status_code == 200 and r.headers["content-type"] == "application/json"
    assert r.headers[STATUS_HEADER] == "ok"
    assert r.json() == export.to_joint_trajectories(expected)


def test_plan_as_one_robots_csv(harness: LoopThread, expected: PlanResult) -> None:
    r = harness.request("POST", "/v1/plan?format=csv&robot=right", json=REQUEST)
    assert r.status_code == 200 and r.headers["content-type"].startswith("text/csv")
    assert r.text == export.to_csv(expected, "right")
    rows = list(csv.reader(io.StringIO(r.text)))
    assert rows[0][0] == "t" and len(rows) == 1 + len(expected.t)


def test_plan_without_format_is_unchanged(harness: LoopThread, expected: PlanResult) -> None:
    r = harness.request("POST", "/v1/plan", json=REQUEST)
    assert r.status_code == 200 and STATUS_HEADER not in r.headers
    assert r.json()["robots"][0]["q"] == expected.robots[0].q


@pytest.mark.parametrize(("query", "field"), [
    ("format=yaml", "format"), ("format=csv", "robot"),
    ("format=joint_trajectory&robot=nope", "robot"), ("format=csv&robot=" + "x" * 200, "robot"),
])
def test_plan_format_errors_are_422(harness: LoopThread, query: str, field: str) -> None:
    r = harness.request("POST", f"/v1/plan?{query}", json=REQUEST)
    assert r.status_code == 422, r.text
    error = r.json()["error"]
    assert error["field"] == field and error["type"] == "RequestError"
    assert len(error["message"]) < 240 and "x" * 120 not in error["message"]


def test_job_result_formats(harness: LoopThread, expected: PlanResult) -> None:
    job_id, job = finished_job(harness)
    assert job["state"] == "done"
    r = harness.request("GET", f"/v1/plans/{job_id}?format=joint_trajectory&robot=left")
    assert r.status_code == 200 and r.headers[STATUS_HEADER] == "ok"
    assert r.json() == export.to_joint_trajectory(expected, "left")
    r = harness.request("GET", f"/v1/plans/{job_id}", params={"format": "csv", "robot": "left"})
    assert r.status_code == 200 and r.text == export.to_csv(expected, "left")
    assert harness.request("GET", f"/v1/plans/{job_id}").json()["result"]["status"] == "ok"


def test_job_format_errors(harness: LoopThread) -> None:
    job_id, _ = finished_job(harness)
    r = harness.request("GET", f"/v1/plans/{job_id}?format=pdf")
    assert r.status_code == 422 and r.json()["error"]["field"] == "format"
    r = harness.request("GET", f"/v1/plans/{job_id}?format=csv")
    assert r.status_code == 422 and r.json()["error"]["field"] == "robot"
    r = harness.request("GET", "/v1/plans/0123456789abcdef?format=csv")
    assert r.status_code == 404


def test_running_job_with_format_is_409(harness: LoopThread) -> None:
    headers = {TEST_HOOK_HEADER: "sleep:1.5"}
    job_id = harness.request("POST", "/v1/plans", json=REQUEST, headers=headers).json()["id"]
    r = harness.request("GET", f"/v1/plans/{job_id}?format=joint_trajectory")
    assert r.status_code == 409, r.text
    assert r.json()["error"]["type"] == "JobNotDone"
    harness.request("DELETE", f"/v1/plans/{job_id}")
