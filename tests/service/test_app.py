"""The planning service in process (httpx.ASGITransport): routes, errors, limits, jobs."""

from __future__ import annotations

import asyncio
import copy
import json
import logging
import math
import re
import time
from collections.abc import Coroutine, Iterator
from typing import Any, cast

import httpx
import numpy as np
import pytest
from fastapi.exceptions import RequestValidationError
from fastapi.responses import Response
from hypothesis import given
from hypothesis import settings as hyp_settings
from hypothesis import strategies as st
from pydantic import SecretStr
from starlette.requests import Request

import kdqp
from kdqp.paper import paper_request
from kdqp.service import admission
from kdqp.service.admission import decode_json, validate_plan_request
from kdqp.service.app import configure_logging, create_app
from kdqp.service.errors import INTERNAL_MESSAGE, kdqp_error_answer
from kdqp.service.settings import RESULT_BYTES_PER_VALUE, Settings
from kdqp.service.testing import LoopThread

JSON = {"Content-Type": "application/json"}


def small_request(**kwargs: Any) -> dict[str, Any]:
    """The paper's request on a coarse step (a few hundredths of a second to plan)."""
    return paper_request(dt=kwargs.pop("dt", 0.1), **kwargs)


@pytest.fixture(scope="module")
def harness() -> Iterator[LoopThread]:
    settings = Settings(workers=2, queue_size=2, plan_timeout_s=20, test_hooks=True,
                        max_jobs=4, job_ttl_s=60, max_robots=3, max_joints=12,
                        max_waypoints=500, max_samples=5000, max_obstacles=5,
                        max_mesh_vertices=50, max_body_bytes=1_000_000, max_shapes=8)
    with LoopThread(settings) as h:
        yield h


def post_raw(h: LoopThread, body: bytes, path: str = "/v1/plan",
             headers: dict[str, str] | None = None) -> httpx.Response:
    return h.request("POST", path, content=body, headers=JSON if headers is None else headers)


def wait_job(h: LoopThread, job_id: str, timeout: float = 30.0) -> list[dict[str, Any]]:
    """Poll a job until it ends; every state seen, the last one finished."""
    seen = []
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        job = h.request("GET", f"/v1/plans/{job_id}").json()
        seen.append(job)
        if job["state"] in ("done", "failed", "cancelled"):
            return seen
        time.sleep(0.01)
    raise AssertionError(f"job {job_id} still {seen[-1]['state']} after {timeout} s")


def error_of(response: httpx.Response) -> dict[str, Any]:
    body = response.json()
    assert set(body) == {"error"}, body
    assert {"type", "message", "field"} <= set(body["error"]), body
    return dict(body["error"])


# ------------------------------------------------------------------------- routes


def test_health_info_robots(harness: LoopThread) -> None:
    health = harness.request("GET", "/v1/health").json()
    assert health["status"] == "ok" and health["workers"] == 2 and health["alive"] == 2
    info = harness.request("GET", "/v1/info").json()
    assert info["version"] == kdqp.__version__
    assert "daqp" in info["backends"]
    assert info["limits"]["max_robots"] == 3 and info["limits"]["max_samples"] == 5000
    assert info["limits"]["max_shapes"] == 8 and info["limits"]["max_pairs"] == 20_000
    assert info["limits"]["max_result_mb"] == 64 and info["limits"]["job_store_mb"] == 1024
    assert info["limits"]["worker_memory_mb"] == 2048
    assert info["limits"]["compile_workers"] == 1
    assert info["auth"] is False
    names = harness.request("GET", "/v1/robots").json()["robots"]
    assert "roboturb" in names
    spec = harness.request("GET", "/v1/robots/roboturb").json()
    assert spec["name"] == "roboturb" and len(spec["joints"]) == 7
    # the fragment is usable as robots[i] of a request
    req = small_request()
    req["robots"][0] = {**spec, "name": "left", "base": req["robots"][0]["base"]}
    kdqp.parse_request(req)
    missing = harness.request("GET", "/v1/robots/nope")
    assert missing.status_code == 404 and error_of(missing)["type"] == "NotFound"


def test_openapi_has_paper_example(harness: LoopThread) -> None:
    doc = harness.request("GET", "/openapi.json").json()
    body = doc["paths"]["/v1/plan"]["post"]["requestBody"]["content"]["application/json"]
    assert body["schema"] == {"$ref": "#/components/schemas/PlanRequest"}
    assert body["examples"]["paper"]["value"] == paper_request()
    schemas = doc["components"]["schemas"]
    assert "PlanRequest" in schemas and "JointSpec" in schemas and "PlanResult" in schemas
    responses = doc["paths"]["/v1/plan"]["post"]["responses"]
    assert {"200", "413", "415", "422", "503", "504"} <= set(responses)


def test_plan_matches_in_process(harness: LoopThread) -> None:
    request = small_request(dt=0.05)
    response = harness.request("POST", "/v1/plan", json=request)
    assert response.status_code == 200, response.text
    remote = kdqp.PlanResult.model_validate_json(response.content).arrays()
    local = kdqp.plan(request).arrays()
    assert remote.status == local.status == "ok"
    np.testing.assert_allclose(remote.t, local.t, rtol=0, atol=1e-12)
    for a, b in zip(remote.robots, local.robots, strict=True):
        assert a.name == b.name
        np.testing.assert_allclose(a.q, b.q, rtol=0, atol=1e-9)
        np.testing.assert_allclose(a.qd, b.qd, rtol=0, atol=1e-7)


def _urdf_track_request(text: str) -> dict[str, Any]:
    """A short tool line for a robot given as inline URDF text (chain l0 … l7)."""
    from kdqp.schemas import Pose

    spec = kdqp.models.from_urdf(text, "l0", "l7", name="arm")
    q0 = [0.3, 0.4, -0.3, 0.5, 0.2, -0.4, 0.3]
    start = kdqp.compile.robot_from_spec(spec, "r").tool_in_world(q0)
    end = start.copy()
    end[:3, 3] += [0.02, 0.03, -0.01]
    return {"robots": [{"name": "arm", "urdf": text, "base_link": "l0", "tool_link": "l7",
                        "q0": q0}],
            "task": {"kind": "track", "tools": [{"robot": "arm", "trajectory": {
                "times": [0.0, 0.5], "poses": [Pose.from_matrix(start).model_dump(),
                                               Pose.from_matrix(end).model_dump()]}}]},
            "dt": 0.05}


def test_plan_with_inline_urdf(harness: LoopThread) -> None:
    """The URDF travels as text; the server converts it and plans as in process."""
    request = _urdf_track_request(_chain_urdf(7))
    response = harness.request("POST", "/v1/plan", json=request)
    assert response.status_code == 200, response.text
    remote = kdqp.PlanResult.model_validate_json(response.content).arrays()
    local = kdqp.plan(request).arrays()
    assert remote.status == local.status == "ok"
    np.testing.assert_allclose(remote.robots[0].q, local.robots[0].q, rtol=0, atol=1e-9)
    assert np.ptp(remote.robots[0].q, axis=0).max() > 1e-3
    # A broken URDF or a path instead of text: 422 naming the field, no file is opened.
    for bad, part in (("<robot name='x'><link name='l0'/>", "robots[0].urdf"),
                      ("/etc/passwd", "robots[0].urdf")):
        r = harness.request("POST", "/v1/plan", json=request | {"robots": [
            request["robots"][0] | {"urdf": bad}]})
        assert r.status_code == 422, r.text
        assert error_of(r)["field"].startswith(part)


def test_infeasible_is_200_with_partial_trajectory(harness: LoopThread) -> None:
    request = small_request()
    for robot in request["robots"]:
        for joint in robot["joints"]:
            joint["max_velocity"] = 1e-3
    response = harness.request("POST", "/v1/plan", json=request)
    assert response.status_code == 200
    body = response.json()
    assert body["status"] == "infeasible" and body["failed_step"] == 0
    assert len(body["t"]) >= 1 and len(body["robots"]) == 2


def test_planner_error_is_422(harness: LoopThread) -> None:
    request = small_request()
    request["solver"]["backend"] = "no-such-solver"
    err = error_of(r := harness.request("POST", "/v1/plan", json=request))
    assert r.status_code == 422 and err["type"] == "RequestError"
    assert err["field"] == "solver.backend"
    request = small_request()
    request["robots"][0]["q0"] = [5.0] * 7  # outside the limits
    err = error_of(r := harness.request("POST", "/v1/plan", json=request))
    assert r.status_code == 422 and err["type"] in ("JointLimitError", "RequestError")
    assert err["field"].startswith("robots[0].q0")


# ------------------------------------------------------------------------- bad input


def test_validation_error_names_field(harness: LoopThread) -> None:
    request = small_request()
    request["robots"][0]["joints"][1]["axis"] = [0.0, 0.0]
    r = harness.request("POST", "/v1/plan", json=request)
    err = error_of(r)
    assert r.status_code == 422
    assert err["type"] == "RequestError" and err["field"] == "robots[0].joints[1].axis"
    request = small_request()
    request["surprise"] = 1
    err = error_of(r := harness.request("POST", "/v1/plan", json=request))
    assert r.status_code == 422 and err["field"] == "surprise"


@pytest.mark.parametrize("literal", ["NaN", "Infinity", "-Infinity", "1e400", "-1e400"])
def test_non_finite_literals_rejected_without_echo(harness: LoopThread, literal: str) -> None:
    text = json.dumps(small_request()).replace('"dt": 0.1', f'"dt": {literal}')
    assert literal in text
    r = post_raw(harness, text.encode())
    assert r.status_code == 422
    err = error_of(r)
    assert err["field"] == "dt"
    for echo in (literal, "nan", "inf", "1e400"):
        assert echo.lower() not in r.text.lower()


def test_non_finite_deep_field_is_named(harness: LoopThread) -> None:
    text = json.dumps(small_request()).replace('"position": [0.35', '"position": [NaN', 1)
    r = post_raw(harness, text.encode())
    assert r.status_code == 422
    assert error_of(r)["field"] == "robots[0].base.position[0]"
    assert "nan" not in r.text.lower()


@pytest.mark.parametrize("value", ["nan", "NaN", "inf", "-Infinity", "1e400"])
def test_non_finite_strings_rejected_without_echo(harness: LoopThread, value: str) -> None:
    request = small_request()
    request["robots"][1]["joints"][0]["upper"] = value
    r = harness.request("POST", "/v1/plan", json=request)
    assert r.status_code == 422
    assert error_of(r)["field"] == "robots[1].joints[0].upper"
    assert value.lower() not in r.text.lower()
    assert "nan" not in r.text.lower() and "inf" not in r.text.lower().replace("finite", "")


def test_huge_integer_rejected(harness: LoopThread) -> None:
    r = post_raw(harness, b'{"dt": 1' + b"0" * 5000 + b"}")
    assert r.status_code == 422 and error_of(r)["type"] == "RequestError"
    r = post_raw(harness, json.dumps(small_request()).replace('"dt": 0.1', '"dt": 1' + "0" * 400)
                 .encode())
    assert r.status_code == 422 and error_of(r)["field"] == "dt"


@pytest.mark.parametrize("body", [b"[" * 100_000 + b"]" * 100_000,
                                  b'{"a":' * 50_000 + b"1" + b"}" * 50_000,
                                  b'{"robots": [' + b"[" * 5000 + b"]" * 5000 + b"]}"])
def test_deep_nesting(harness: LoopThread, body: bytes) -> None:
    start = time.monotonic()
    r = post_raw(harness, body)
    assert r.status_code == 422
    assert error_of(r)["type"] == "RequestError"
    assert time.monotonic() - start < 5.0


@pytest.mark.parametrize("body", [b"", b"{", b"not json", b"\xff\xfe", b"[]", b"null", b'"x"'])
def test_malformed_json(harness: LoopThread, body: bytes) -> None:
    r = post_raw(harness, body)
    assert r.status_code == 422
    assert error_of(r)["type"] == "RequestError"


@pytest.mark.parametrize("content_type", ["text/plain", "application/x-www-form-urlencoded",
                                          "multipart/form-data; boundary=x", ""])
def test_wrong_content_type(harness: LoopThread, content_type: str) -> None:
    body = json.dumps(small_request()).encode()
    r = post_raw(harness, body, headers={"Content-Type": content_type} if content_type else {})
    assert r.status_code == 415
    assert error_of(r)["type"] == "UnsupportedMediaType"


def test_json_charset_accepted(harness: LoopThread) -> None:
    body = json.dumps(small_request()).encode()
    r = post_raw(harness, body, headers={"Content-Type": "application/json; charset=utf-8"})
    assert r.status_code == 200 and r.json()["status"] == "ok"


def test_unparsable_declared_body_is_422() -> None:
    """A route with a FastAPI-parsed body answers malformed JSON like the plan routes."""
    from fastapi import Body

    app = create_app(Settings())

    @app.post("/v1/_echo")
    async def echo(doc: dict[str, Any] = Body(...)) -> dict[str, Any]:  # noqa: B008
        return doc

    async def go(body: bytes) -> httpx.Response:
        async with httpx.AsyncClient(transport=httpx.ASGITransport(app=app),
                                     base_url="http://127.0.0.1") as client:
            return await client.post("/v1/_echo", content=body, headers=JSON)

    for body in (b"{not json", b"q\xff\xfeX\x07"):  # FastAPI: a 422, and a 400
        r = asyncio.run(go(body))
        assert r.status_code == 422, (body, r.text)
        assert error_of(r) == {"type": "RequestError", "message": "request: invalid JSON body",
                               "field": "request"}


def test_method_not_allowed_and_unknown_route(harness: LoopThread) -> None:
    r = harness.request("GET", "/v1/plan")
    assert r.status_code == 405 and error_of(r)["type"] == "MethodNotAllowed"
    r = harness.request("GET", "/nowhere")
    assert r.status_code == 404 and error_of(r)["type"] == "NotFound"


# ------------------------------------------------------------------------- limits


def test_body_limit_by_content_length(harness: LoopThread) -> None:
    r = post_raw(harness, b" " * 1_000_001)
    assert r.status_code == 413
    err = error_of(r)
    assert err["limit"] == "max_body_bytes" and "KDQP_MAX_BODY_BYTES" in err["message"]


def test_body_limit_when_streamed(harness: LoopThread) -> None:
    async def chunks() -> Any:
        for _ in range(20):
            yield b" " * 100_000

    r = harness.request("POST", "/v1/plan", content=chunks(), headers=JSON)
    assert r.status_code == 413 and error_of(r)["limit"] == "max_body_bytes"


def _chain_urdf(n: int) -> str:
    """A URDF serial chain of ``n`` revolute joints (links l0 … ln)."""
    links = "".join(f'<link name="l{i}"/>' for i in range(n + 1))
    joints = "".join(
        f'<joint name="j{i}" type="revolute"><parent link="l{i}"/><child link="l{i + 1}"/>'
        f'<origin xyz="0 0 0.1"/><axis xyz="0 {i % 2} {1 - i % 2}"/>'
        f'<limit lower="-1" upper="1" effort="1" velocity="1"/></joint>' for i in range(n))
    return f'<robot name="chain">{links}{joints}</robot>'


def _spheres(n: int) -> list[dict[str, Any]]:
    """``n`` small sphere links, one after each of the first joints."""
    return [{"name": f"s{j}", "after_joint": j, "shape": {"type": "sphere", "radius": 0.02}}
            for j in range(n)]


def _mesh(n: int) -> dict[str, Any]:
    return {"type": "mesh", "vertices": [[0.1 * i, 0.0, 0.01 * i * i] for i in range(n)]}


@pytest.mark.parametrize(("mutate", "limit", "field"), [
    (lambda r: r["robots"].extend(copy.deepcopy(r["robots"][:2])), "max_robots", "robots"),
    (lambda r: r["robots"][1]["joints"].extend(copy.deepcopy(r["robots"][1]["joints"])),
     "max_joints", "robots[1].joints"),
    (lambda r: r["task"]["trajectory"].update(
        times=[float(i) for i in range(501)],
        poses=[r["task"]["trajectory"]["poses"][0]] * 501), "max_waypoints",
     "task.trajectory.times"),
    (lambda r: r.update(obstacles=[{"name": f"o{i}", "shape": {"type": "sphere", "radius": 0.1}}
                                   for i in range(6)]), "max_obstacles", "obstacles"),
    (lambda r: r.update(obstacles=[{"name": "m", "shape": _mesh(51)}]), "max_mesh_vertices",
     "obstacles[0].shape.vertices"),
    (lambda r: r["robots"][0].update(links=[{"name": "l", "after_joint": 0, "shape": _mesh(30)},
                                            {"name": "k", "after_joint": 1, "shape": _mesh(30)}]),
     "max_mesh_vertices", "robots[0].links[1].shape.vertices"),
    (lambda r: r.update(dt=0.001), "max_samples", "dt"),
    (lambda r: [robot.update(links=_spheres(5)) for robot in r["robots"]], "max_shapes",
     "robots"),
    (lambda r: r["robots"][0].update(urdf=_chain_urdf(13), base_link="l0", tool_link="l13",
                                     joints=[], q0=None), "max_joints", "robots[0].urdf"),
])
def test_count_limits(harness: LoopThread, mutate: Any, limit: str, field: str) -> None:
    request = small_request()
    mutate(request)
    r = harness.request("POST", "/v1/plan", json=request)
    assert r.status_code == 413, r.text
    err = error_of(r)
    assert err["type"] == "LimitExceeded" and err["limit"] == limit and err["field"] == field
    assert f"KDQP_{limit.upper()}" in err["message"]


def test_pair_and_result_limits() -> None:
    """KDQP_MAX_PAIRS and KDQP_MAX_RESULT_MB reach the compile: 413 naming the setting."""
    request = small_request()
    for robot in request["robots"]:
        robot["links"] = _spheres(4)
    request["obstacles"] = [{"name": "o", "shape": {"type": "sphere", "radius": 0.05},
                             "pose": {"position": [3.0, 3.0, 3.0]}}]
    body = json.dumps(request).encode()
    assert validate_plan_request(body, Settings()).scene is not None
    cases = [(Settings(max_pairs=4), "max_pairs", "KDQP_MAX_PAIRS"),
             (Settings(max_shapes=8), "max_shapes", "KDQP_MAX_SHAPES")]
    paper = json.dumps(paper_request(dt=0.01)).encode()  # 630 samples × 14 joints × 2
    values = 630 * 14 * 2
    small = values * RESULT_BYTES_PER_VALUE / 2**20
    for settings, limit, variable in cases:
        with pytest.raises(kdqp.KdqpError) as info:
            validate_plan_request(body, settings)
        status, answer = kdqp_error_answer(info.value)
        assert status == 413 and answer["error"]["limit"] == limit
        assert variable in answer["error"]["message"]
    assert validate_plan_request(paper, Settings(max_result_mb=small * 1.01)).sample_count == 630
    with pytest.raises(kdqp.KdqpError) as info:
        validate_plan_request(paper, Settings(max_result_mb=small * 0.99))
    status, answer = kdqp_error_answer(info.value)
    assert status == 413 and answer["error"]["limit"] == "max_result_mb"
    assert answer["error"]["field"] == "dt" and "KDQP_MAX_RESULT_MB" in answer["error"]["message"]
    assert f"({values} trajectory values)" in answer["error"]["message"]


def test_track_task_waypoints_summed(harness: LoopThread) -> None:
    request = small_request()
    trajectory = request["task"]["trajectory"]
    trajectory["times"] = [float(i) for i in range(300)]
    trajectory["poses"] = [trajectory["poses"][0]] * 300
    request["task"] = {"kind": "track", "tools": [{"robot": "left", "trajectory": trajectory},
                                                  {"robot": "right", "trajectory": trajectory}]}
    r = harness.request("POST", "/v1/plan", json=request)
    assert r.status_code == 413
    assert error_of(r)["field"] == "task.tools[1].trajectory.times"


def test_jobs_share_the_limits(harness: LoopThread) -> None:
    r = post_raw(harness, b" " * 1_000_001, path="/v1/plans")
    assert r.status_code == 413 and error_of(r)["limit"] == "max_body_bytes"
    request = small_request(dt=0.001)
    r = harness.request("POST", "/v1/plans", json=request)
    assert r.status_code == 413 and error_of(r)["limit"] == "max_samples"
    text = json.dumps(small_request()).replace('"dt": 0.1', '"dt": Infinity')
    r = post_raw(harness, text.encode(), path="/v1/plans")
    assert r.status_code == 422 and "infinity" not in r.text.lower()


def test_million_waypoints_refused_fast(harness: LoopThread) -> None:
    n = 1_000_000
    body = (b'{"robots": [], "task": {"kind": "carry", "grasps": [], "trajectory": {"times": ['
            + b",".join(b"%d" % i for i in range(n)) + b'], "poses": []}}}')
    start = time.monotonic()
    r = post_raw(harness, body)
    assert r.status_code == 413
    assert error_of(r)["limit"] == "max_body_bytes"
    assert time.monotonic() - start < 5.0


def test_sample_limit_is_the_planners_count() -> None:
    """Admission counts samples as the planner does: exactly K passes, K - 1 is refused."""
    for dt in (0.01, 0.05, 0.07, 0.3):
        request = paper_request(dt=dt)
        body = json.dumps(request).encode()
        samples = len(kdqp.plan(paper_request(dt=dt, method="pinv")).t)
        problem = validate_plan_request(body, Settings(max_samples=samples))
        assert problem.sample_count == samples
        with pytest.raises(kdqp.KdqpError) as info:
            validate_plan_request(body, Settings(max_samples=samples - 1))
        assert getattr(info.value, "limit", None) == "max_samples" and info.value.field == "dt"


# ------------------------------------------------------------------------- errors


def test_catch_all_returns_structured_503(harness: LoopThread,
                                         caplog: pytest.LogCaptureFixture) -> None:
    with caplog.at_level(logging.ERROR, logger="kdqp.service"):
        r = harness.request("GET", "/v1/_test/raise")
    assert r.status_code == 503
    rid = r.headers["X-Request-Id"]
    assert error_of(r) == {"type": "InternalError", "message": INTERNAL_MESSAGE,
                           "field": None, "request_id": rid}
    assert "simulated" not in r.text and "RuntimeError" not in r.text
    logged = [rec for rec in caplog.records if rid in rec.getMessage()]
    assert logged and logged[0].exc_info is not None  # logged with its traceback
    assert "simulated bug in the server" in str(logged[0].exc_info[1])


def test_request_id_given_or_made(harness: LoopThread,
                                  caplog: pytest.LogCaptureFixture) -> None:
    with caplog.at_level(logging.INFO, logger="kdqp.service"):
        mine = harness.request("GET", "/v1/health", headers={"X-Request-Id": "abc-123"})
    assert mine.headers["X-Request-Id"] == "abc-123"
    lines = [r.getMessage() for r in caplog.records if "abc-123" in r.getMessage()]
    assert len(lines) == 1 and "GET /v1/health 200" in lines[0]  # one line per request
    made = [harness.request("GET", "/v1/health", headers={"X-Request-Id": bad})
            .headers["X-Request-Id"] for bad in ("", "a b\n", "x" * 65)]
    assert len(set(made)) == 3 and all(re.fullmatch(r"[0-9a-f]{32}", m) for m in made)
    refused = post_raw(harness, b" " * 1_000_001)  # answered by the middleware itself
    assert refused.status_code == 413 and re.fullmatch(r"[0-9a-f]{32}",
                                                       refused.headers["X-Request-Id"])


def test_client_disconnect_is_one_info_line(harness: LoopThread,
                                            caplog: pytest.LogCaptureFixture) -> None:
    """An upload aborted half-way: one info line, no traceback, nothing answered."""
    scope = {"type": "http", "asgi": {"version": "3.0"}, "http_version": "1.1",
             "method": "POST", "scheme": "http", "path": "/v1/plan", "raw_path": b"/v1/plan",
             "query_string": b"", "root_path": "", "client": ("127.0.0.1", 5),
             "server": ("127.0.0.1", 80), "state": {},
             "headers": [(b"content-type", b"application/json"), (b"content-length", b"900"),
                         (b"x-request-id", b"gone-1")]}
    incoming = [{"type": "http.request", "body": b'{"robots": [', "more_body": True},
                {"type": "http.disconnect"}]
    sent: list[dict[str, Any]] = []

    async def receive() -> dict[str, Any]:
        return incoming.pop(0) if incoming else {"type": "http.disconnect"}

    async def send(message: dict[str, Any]) -> None:
        sent.append(message)

    with caplog.at_level(logging.INFO, logger="kdqp.service"):
        harness.run(harness.app(scope, receive, send))
    mine = [r for r in caplog.records if "gone-1" in r.getMessage()]
    assert len(mine) == 1 and mine[0].levelno == logging.INFO and mine[0].exc_info is None
    assert "disconnected" in mine[0].getMessage()
    assert not [r for r in caplog.records if r.levelno >= logging.WARNING]
    assert sent == []
    assert harness.request("GET", "/v1/health").json()["queued"] == 0


def test_errors_echo_little_input(harness: LoopThread) -> None:
    """A huge unknown key or value comes back cut to ≈100 characters, never whole."""
    key = small_request()
    key["k" * 300_000] = 1
    value = small_request()
    value["solver"]["backend"] = "b" * 300_000
    for request in (key, value):
        r = harness.request("POST", "/v1/plan", json=request)
        assert r.status_code == 422 and len(r.content) < 600, r.text[:300]
        err = error_of(r)
        assert len(err["field"]) <= 100 and len(err["message"]) <= 200
        assert "k" * 101 not in r.text and "b" * 101 not in r.text


def test_unexpected_worker_exception_is_structured(harness: LoopThread) -> None:
    """The same 503 InternalError as the app's: the id only, never the exception text."""
    r = harness.request("POST", "/v1/plan", json=small_request(),
             headers={"X-Kdqp-Test-Hook": "raise", "X-Request-Id": "worker-raise-1"})
    assert r.status_code == 503 and "Retry-After" not in r.headers
    assert error_of(r) == {"type": "InternalError", "message": INTERNAL_MESSAGE,
                           "field": None, "request_id": "worker-raise-1"}
    assert "simulated" not in r.text and "RuntimeError" not in r.text
    job = harness.request("POST", "/v1/plans", json=small_request(),
               headers={"X-Kdqp-Test-Hook": "raise", "X-Request-Id": "job-raise-1"}).json()
    failed = wait_job(harness, job["id"])[-1]
    assert failed["state"] == "failed" and failed["error_status"] == 503
    assert failed["error"] == {"type": "InternalError", "message": INTERNAL_MESSAGE,
                               "field": None, "request_id": "job-raise-1"}


def test_validation_handler_survives_non_finite_input(harness: LoopThread) -> None:
    handler = harness.app.exception_handlers[RequestValidationError]
    exc = RequestValidationError([{"type": "finite_number", "loc": ("body", "dt"),
                                   "msg": "Input should be a finite number",
                                   "input": math.nan}])
    request = Request({"type": "http", "method": "POST", "path": "/v1/plan", "headers": []})
    response = asyncio.run(cast(Coroutine[Any, Any, Response], handler(request, exc)))
    assert response.status_code == 422
    body = json.loads(bytes(response.body))
    assert body["error"]["field"] == "dt" and "nan" not in bytes(response.body).decode().lower()


def test_decode_json_marks_path() -> None:
    with pytest.raises(kdqp.KdqpError) as info:
        decode_json(b'{"a": [1, {"b": [2, Infinity]}]}')
    assert info.value.field == "a[1].b[1]"
    assert decode_json(b'{"a": [1.5, -2e10]}') == {"a": [1.5, -2e10]}


_json_values = st.recursive(
    st.none() | st.booleans() | st.integers(-10**6, 10**6) | st.floats() | st.text(max_size=5),
    lambda inner: st.lists(inner, max_size=4) | st.dictionaries(
        st.text(alphabet="abc", min_size=1, max_size=3), inner, max_size=4),
    max_leaves=20)


def _value_at(doc: Any, path: str) -> Any:
    for part in re.findall(r"[^.\[\]]+|\[\d+\]", path):
        doc = doc[int(part[1:-1])] if part.startswith("[") else doc[part]
    return doc


@given(_json_values)
@hyp_settings(max_examples=200, deadline=None)
def test_decode_json_property(value: Any) -> None:
    """Strict decoding accepts exactly the finite documents and names a non-finite leaf."""
    doc = {"root": value}
    text = json.dumps(doc, allow_nan=True).encode()
    leaves: list[Any] = []
    stack = [value]
    while stack:
        node = stack.pop()
        if isinstance(node, dict):
            stack.extend(node.values())
        elif isinstance(node, list):
            stack.extend(node)
        else:
            leaves.append(node)
    finite = all(not isinstance(x, float) or math.isfinite(x) for x in leaves)
    if finite:
        assert decode_json(text) == json.loads(text)
        return
    with pytest.raises(kdqp.KdqpError) as info:
        decode_json(text)
    field = info.value.field
    assert field is not None and field.startswith("root")
    bad = _value_at(doc, field)
    assert isinstance(bad, float) and not math.isfinite(bad)
    assert "nan" not in info.value.message.lower() and "infinity" not in info.value.message.lower()


def test_test_hooks_off_by_default() -> None:
    app = create_app(Settings())
    assert not any(getattr(r, "path", "").startswith("/v1/_test") for r in app.routes)
    assert app.state.service.hook(Request({"type": "http", "headers": [
        (b"x-kdqp-test-hook", b"crash")]})) is None


# ------------------------------------------------------------------------- workers


def test_crash_is_structured_and_worker_replaced(harness: LoopThread) -> None:
    r = harness.request("POST", "/v1/plan", json=small_request(),
             headers={"X-Kdqp-Test-Hook": "crash"})
    assert r.status_code == 503 and r.headers["Retry-After"] == "1"
    assert error_of(r)["type"] == "WorkerCrashed"
    r = harness.request("POST", "/v1/plan", json=small_request())
    assert r.status_code == 200 and r.json()["status"] == "ok"
    assert harness.request("GET", "/v1/health").json()["crashes"] >= 1


def test_queue_full_is_503_with_retry_after(harness: LoopThread) -> None:
    async def go() -> list[httpx.Response]:
        async with harness.client() as client:
            return list(await asyncio.gather(*(
                client.post("/v1/plan", json=small_request(),
                            headers={"X-Kdqp-Test-Hook": "sleep:0.5"}) for _ in range(7))))

    responses = harness.run(go())
    codes = sorted(r.status_code for r in responses)
    assert codes == [200] * 4 + [503] * 3  # 2 workers + 2 queued, then refused
    for r in responses:
        if r.status_code == 503:
            assert r.headers["Retry-After"] == "1" and error_of(r)["type"] == "Overloaded"


def test_overload_answered_before_parsing(harness: LoopThread) -> None:
    """With every place taken, a request is 503 before it is parsed; cheaper checks first."""
    compilers = harness.app.state.service.compilers
    before = compilers.runs

    async def go() -> tuple[list[httpx.Response], list[httpx.Response]]:
        async with harness.client() as client:
            busy = [asyncio.ensure_future(client.post(
                "/v1/plan", json=small_request(), headers={"X-Kdqp-Test-Hook": "sleep:1.5"}))
                for _ in range(4)]  # 2 workers + 2 queued: the pool is full
            for _ in range(200):
                if compilers.runs - before == 4 and compilers.stats()["busy"] == 0:
                    break
                await asyncio.sleep(0.02)
            refused = [
                await client.post("/v1/plan", content=b"not json", headers=JSON),
                await client.post("/v1/plans", json=small_request()),
                await client.post("/v1/plan", content=b"x", headers={"Content-Type": "text/plain"}),
                await client.post("/v1/plan", content=b" " * 1_000_001, headers=JSON),
            ]
            return list(await asyncio.gather(*busy)), refused

    busy, (garbage, job, media, big) = harness.run(go())
    assert [r.status_code for r in busy] == [200] * 4
    for r in (garbage, job):
        assert r.status_code == 503 and error_of(r)["type"] == "Overloaded"
        assert r.headers["Retry-After"] == "1"
    assert media.status_code == 415 and big.status_code == 413
    assert compilers.runs - before == 4  # the refused requests were never decoded nor compiled
    health = harness.request("GET", "/v1/health").json()
    assert health["busy"] == 0 and health["queued"] == 0  # every place was given back


def test_refused_admissions_give_their_place_back(harness: LoopThread) -> None:
    bad = small_request()
    bad["dt"] = -1
    for body in (bad, small_request(dt=0.0001)):  # 422, then 413 (max_samples)
        for path in ("/v1/plan", "/v1/plans"):
            assert harness.request("POST", path, json=body).status_code in (413, 422)
    assert harness.app.state.service.pool.stats()["queued"] == 0
    assert harness.app.state.service.pool._pending == 0


def test_requests_are_compiled_in_a_worker_process(harness: LoopThread,
                                                   monkeypatch: pytest.MonkeyPatch) -> None:
    """Decoding and validation never run in the server (they hold the GIL for long)."""
    def in_the_server(*_args: Any) -> Any:
        raise AssertionError("validation ran in the server process")

    monkeypatch.setattr(admission, "validate_plan_request", in_the_server)
    compilers = harness.app.state.service.compilers
    before = compilers.runs
    assert harness.request("POST", "/v1/plan", json=small_request(dt=0.5)).status_code == 200
    job = harness.request("POST", "/v1/plans", json=small_request(dt=0.5))
    assert job.status_code == 202
    bad = small_request()
    bad["dt"] = -1
    refused = harness.request("POST", "/v1/plan", json=bad)
    assert refused.status_code == 422 and error_of(refused)["field"] == "dt"
    assert compilers.runs - before == 3
    (pid,) = [w.pid for w in compilers._workers]
    with open(f"/proc/{pid}/cmdline", "rb") as f:
        assert b"'compile')" in f.read()
    assert wait_job(harness, job.json()["id"])[-1]["state"] == "done"


def test_admission_deadline() -> None:
    """A request whose check outlives KDQP_COMPILE_TIMEOUT_S is a 504 naming it."""
    with LoopThread(Settings(workers=1, compile_timeout_s=0.001)) as h:
        r = h.request("POST", "/v1/plan", json=small_request())
        assert r.status_code == 504, r.text
        err = error_of(r)
        assert err["type"] == "PlanTimeout" and "KDQP_COMPILE_TIMEOUT_S" in err["message"]
        assert h.app.state.service.compilers.timeouts == 1
        assert h.app.state.service.pool.stats()["queued"] == 0  # its place was given back


def test_worker_memory_cap() -> None:
    """Beyond KDQP_WORKER_MEMORY_MB a plan is a 413 naming the cap; its worker is replaced."""
    settings = Settings(workers=1, queue_size=2, test_hooks=True, worker_memory_mb=900)
    with LoopThread(settings) as h:
        pool = h.app.state.service.pool
        (worker,) = pool._workers
        with open(f"/proc/{worker.pid}/limits") as f:
            line = next(x for x in f if x.startswith("Max address space"))
        assert line.split()[3] == str(900 * 2**20)
        fits = h.request("POST", "/v1/plan", json=small_request(dt=0.5),
                    headers={"X-Kdqp-Test-Hook": "alloc:100"})
        assert fits.status_code == 200 and pool.replaced == 0
        r = h.request("POST", "/v1/plan", json=small_request(dt=0.5),
                 headers={"X-Kdqp-Test-Hook": "alloc:4000"})
        assert r.status_code == 413, r.text
        err = error_of(r)
        assert err["type"] == "LimitExceeded" and err["limit"] == "worker_memory_mb"
        assert "KDQP_WORKER_MEMORY_MB" in err["message"] and "900" in err["message"]
        assert pool.replaced == 1 and pool.crashes == 0
        job = h.request("POST", "/v1/plans", json=small_request(dt=0.5),
                   headers={"X-Kdqp-Test-Hook": "alloc:4000"}).json()
        failed = wait_job(h, job["id"])[-1]
        assert failed["error_status"] == 413 and failed["error"]["limit"] == "worker_memory_mb"
        ok = h.request("POST", "/v1/plan", json=small_request(dt=0.5))
        assert ok.status_code == 200 and ok.json()["status"] == "ok"
        assert pool.replaced == 2 and worker.pid not in {w.pid for w in pool._workers}


# ------------------------------------------------------------------------- jobs


def test_job_progress_then_result(harness: LoopThread) -> None:
    request = small_request(dt=0.02)
    r = harness.request("POST", "/v1/plans", json=request)
    assert r.status_code == 202
    job = r.json()
    assert r.headers["Location"] == f"/v1/plans/{job['id']}"
    assert job["state"] in ("queued", "running") and job["result"] is None
    states = wait_job(harness, job["id"])
    seen = [(j["done_samples"], j["total_samples"]) for j in states]
    job = states[-1]
    assert job["state"] == "done"
    total = len(kdqp.plan(request).t)
    assert job["total_samples"] == job["done_samples"] == total
    assert [d for d, _ in seen] == sorted(d for d, _ in seen)
    result = kdqp.PlanResult.model_validate(job["result"]).arrays()
    assert result.status == "ok" and np.shape(result.robots[0].q) == (total, 7)
    kept = harness.app.state.service.jobs.get(job["id"])
    assert kept.request is None  # a finished job holds nothing of its request in memory
    stored = kept.problem.request  # its request is read back from the store
    assert stored == kdqp.parse_request(request)


def test_job_errors_unknown_and_cancel(harness: LoopThread) -> None:
    r = harness.request("GET", "/v1/plans/0123")
    assert r.status_code == 404 and error_of(r)["type"] == "NotFound"
    bad = small_request()
    bad["dt"] = -1
    assert harness.request("POST", "/v1/plans", json=bad).status_code == 422
    request = small_request()
    request["solver"]["backend"] = "no-such-solver"  # refused at admission
    r = harness.request("POST", "/v1/plans", json=request)
    assert r.status_code == 422 and error_of(r)["field"] == "solver.backend"
    request = small_request()  # valid, but out of reach: fails in the worker
    for pose in request["task"]["trajectory"]["poses"]:
        pose["position"][0] += 5.0
    job = wait_job(harness, harness.request("POST", "/v1/plans", json=request).json()["id"])[-1]
    assert job["state"] == "failed" and job["error_status"] == 422
    assert job["error"]["type"] == "UnreachableError"
    slow = harness.request("POST", "/v1/plans", json=small_request(),
                headers={"X-Kdqp-Test-Hook": "sleep:30"}).json()
    time.sleep(0.3)
    cancelled = harness.request("DELETE", f"/v1/plans/{slow['id']}").json()
    assert cancelled["state"] == "cancelled"
    r = harness.request("POST", "/v1/plan", json=small_request())
    assert r.status_code == 200


def test_job_cap_evicts_finished_first(harness: LoopThread) -> None:
    ids = []
    for _ in range(4):
        r = harness.request("POST", "/v1/plans", json=small_request(dt=0.5))
        assert r.status_code == 202
        ids.append(r.json()["id"])
        assert wait_job(harness, ids[-1])[-1]["state"] == "done"
    r = harness.request("POST", "/v1/plans", json=small_request(dt=0.5))
    assert r.status_code == 202
    assert harness.request("GET", "/v1/health").json()["jobs"] <= 4
    assert harness.request("GET", f"/v1/plans/{ids[0]}").status_code == 404


def test_job_cap_full_of_unfinished_is_503() -> None:
    settings = Settings(workers=1, queue_size=5, max_jobs=1, test_hooks=True)
    with LoopThread(settings) as h:
        first = h.request("POST", "/v1/plans", json=small_request(),
                     headers={"X-Kdqp-Test-Hook": "sleep:5"})
        assert first.status_code == 202
        r = h.request("POST", "/v1/plans", json=small_request())
        assert r.status_code == 503 and "Retry-After" in r.headers
        assert "KDQP_MAX_JOBS" in error_of(r)["message"]
        h.request("DELETE", f"/v1/plans/{first.json()['id']}")


def test_job_results_bounded_store() -> None:
    """Results live on disk within KDQP_JOB_STORE_MB: oldest evicted, too large a 413."""
    with LoopThread(Settings(workers=1, job_store_mb=1)) as h:
        store = h.app.state.service.jobs.results
        assert store.budget == 2**20
        ids = []
        for _ in range(3):  # room for two results: the third evicts the first
            job = h.request("POST", "/v1/plans", json=paper_request()).json()
            assert wait_job(h, job["id"])[-1]["state"] == "done"
            ids.append(job["id"])
            if len(ids) == 1:
                store.budget = int(2.5 * store.used)
        assert store.used <= store.budget and len(store) == 2
        assert h.request("GET", f"/v1/plans/{ids[0]}").status_code == 404
        r = h.request("GET", f"/v1/plans/{ids[2]}")
        assert r.status_code == 200 and int(r.headers["Content-Length"]) == len(r.content)
        view = r.json()
        assert view["id"] == ids[2] and view["state"] == "done" and view["error"] is None
        local = kdqp.plan(paper_request()).arrays()
        remote = kdqp.PlanResult.model_validate(view["result"]).arrays()
        np.testing.assert_allclose(remote.robots[0].q, local.robots[0].q, rtol=0, atol=1e-9)
        big = h.request("POST", "/v1/plans", json=paper_request(dt=0.002)).json()
        failed = wait_job(h, big["id"])[-1]
        assert failed["state"] == "failed" and failed["error_status"] == 413
        assert failed["error"]["limit"] == "job_store_mb"
        assert "KDQP_JOB_STORE_MB" in failed["error"]["message"]
        assert h.request("GET", f"/v1/plans/{ids[2]}").status_code == 200  # nothing evicted


def test_job_ttl_expires() -> None:
    settings = Settings(workers=1, job_ttl_s=1.0, compile_workers=2)
    with LoopThread(settings) as h:
        assert len(h.app.state.service.compilers._workers) == 2
        job = h.request("POST", "/v1/plans", json=small_request(dt=0.5)).json()
        assert wait_job(h, job["id"])[-1]["state"] == "done"
        time.sleep(1.3)
        assert h.request("GET", f"/v1/plans/{job['id']}").status_code == 404


# ------------------------------------------------------------------------- security / settings


def test_bearer_token() -> None:
    settings = Settings(workers=1, api_token=SecretStr("s3cret"))
    with LoopThread(settings) as h:
        assert h.request("GET", "/v1/health").status_code == 200
        for method, path in [("GET", "/v1/info"), ("GET", "/v1/robots"),
                             ("GET", "/openapi.json"), ("POST", "/v1/plan"),
                             ("GET", "/v1/plans/x"), ("GET", "/docs")]:
            r = h.request(method, path)
            assert r.status_code == 401, path
            assert r.headers["WWW-Authenticate"] == "Bearer"
            assert error_of(r)["type"] == "Unauthorized"
            wrong = h.request(method, path, headers={"Authorization": "Bearer nope"})
            assert wrong.status_code == 401
        for wrong in ("Basic s3cret", "Bearers3cret", "s3cret", "Bearer s3cre",
                      "Bearer s3cret2", "Bearer", ""):
            r = h.request("GET", "/v1/info", headers={"Authorization": wrong})
            assert r.status_code == 401, wrong
        for right in ("bearer s3cret", "BEARER s3cret", "Bearer  s3cret"):  # RFC 7235
            assert h.request("GET", "/v1/info", headers={"Authorization": right}
                        ).status_code == 200, right
        ok = h.request("POST", "/v1/plan", json=small_request(dt=0.5),
                  headers={"Authorization": "Bearer s3cret"})
        assert ok.status_code == 200
        assert h.request("GET", "/v1/info", headers={"Authorization": "Bearer s3cret"}
                    ).json()["auth"] is True


def test_settings_from_environment(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setenv("KDQP_MAX_ROBOTS", "3")
    monkeypatch.setenv("KDQP_API_TOKEN", "tok-xyz")
    monkeypatch.setenv("KDQP_CORS_ORIGINS", '["http://localhost:3000"]')
    s = Settings()
    assert s.max_robots == 3 and s.api_token is not None
    assert s.api_token.get_secret_value() == "tok-xyz"
    assert s.cors_origins == ["http://localhost:3000"]
    assert "tok-xyz" not in repr(s) and "tok-xyz" not in str(s.limits())
    monkeypatch.delenv("KDQP_API_TOKEN")
    monkeypatch.delenv("KDQP_CORS_ORIGINS")
    default = Settings()
    assert default.host == "127.0.0.1" and default.api_token is None
    assert default.cors_origins == [] and default.test_hooks is False


@pytest.mark.parametrize(("level", "expected"), [("info", logging.INFO),
                                                  ("warning", logging.WARNING),
                                                  ("trace", logging.DEBUG)])
def test_service_logs_shown_at_the_log_level(monkeypatch: pytest.MonkeyPatch, level: str,
                                             expected: int) -> None:
    logger = logging.getLogger("kdqp")
    monkeypatch.setattr(logging.getLogger(), "handlers", [])
    monkeypatch.setattr(logger, "handlers", [])
    monkeypatch.setattr(logger, "level", logger.level)
    configure_logging(level)
    assert len(logger.handlers) == 1 and logger.level == expected
    configure_logging(level)  # once only
    assert len(logger.handlers) == 1


def test_cors_off_by_default_and_on_when_configured(harness: LoopThread) -> None:
    r = harness.request("GET", "/v1/health", headers={"Origin": "http://evil.example"})
    assert "access-control-allow-origin" not in r.headers
    app = create_app(Settings(cors_origins=["http://localhost:3000"]))

    async def go() -> httpx.Response:
        async with httpx.AsyncClient(transport=httpx.ASGITransport(app=app),
                                     base_url="http://127.0.0.1") as client:
            return await client.get("/v1/health", headers={"Origin": "http://localhost:3000"})

    assert asyncio.run(go()).headers["access-control-allow-origin"] == "http://localhost:3000"
