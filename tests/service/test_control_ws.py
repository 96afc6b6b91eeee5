"""``/v1/control``: controller sessions over a WebSocket (starlette's TestClient in process,
and one real ``kdqp serve`` driven through ``kdqp.Client.control``)."""

from __future__ import annotations

import asyncio
import copy
import json
import struct
import subprocess
import sys
import time
import warnings
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import numpy as np
import pytest

import kdqp
from kdqp.client import AuthError, RemoteError, RemoteRequestError, ServiceUnavailableError
from kdqp.control_client import ControlSession, _Protocol, control_url
from kdqp.controller import Controller, Tick
from kdqp.paper import paper_request
from kdqp.se3 import matrix_to_quat, pose_from
from kdqp.service.app import create_app
from kdqp.service.routes.control import (
    HEADER,
    binary_answer,
    json_answer,
    pack_tick,
    parse_binary_tick,
    parse_json_tick,
    unpack_answer,
)
from kdqp.service.settings import Settings
from kdqp.service.testing import serve
from tests.conftest import single_roboturb_track

with warnings.catch_warnings():  # starlette prefers httpx2 for its TestClient
    warnings.simplefilter("ignore")
    from starlette.testclient import TestClient

pytestmark = pytest.mark.filterwarnings("ignore::DeprecationWarning")

TOKEN = "s3cret"
AUTH = {"Authorization": f"Bearer {TOKEN}"}
DT = 0.01


def description() -> dict[str, Any]:
    """The paper's two Roboturbs carrying one part, without the trajectory."""
    req = paper_request()
    del req["task"]["trajectory"]
    return req


@pytest.fixture(scope="module")
def start() -> dict[str, Any]:
    """A feasible first state and target: the paper plan's first sample."""
    request = paper_request()
    plan = kdqp.plan(request).arrays()
    problem = kdqp.compile_request(request)
    traj = next(c.trajectory for c in problem.system.chains if c.trajectory is not None)
    pose = traj.poses(0.0)[0]
    return {"q": np.hstack([r.q[0] for r in plan.robots]), "twist": traj.twists(0.0)[0],
            "position": pose[:3, 3].copy(), "quat": matrix_to_quat(pose[:3, :3])}


@pytest.fixture(scope="module")
def client() -> Iterator[TestClient]:
    settings = Settings(workers=1, compile_workers=1, api_token=TOKEN, max_robots=3,
                        control_max_sessions=2, control_max_rate_hz=100.0,
                        control_max_message_bytes=4096, control_idle_timeout_s=1.5)
    with TestClient(create_app(settings)) as c:
        yield c


def tick_json(start: dict[str, Any], q: np.ndarray | None = None, **extra: Any) -> dict[str, Any]:
    q = start["q"] if q is None else q
    return {"q": q.tolist(), "dt": DT, **extra,
            "target": {"pose": {"position": start["position"].tolist(),
                                "quat_xyzw": start["quat"].tolist()},
                       "twist": start["twist"].tolist()}}


def tick_binary(start: dict[str, Any], q: np.ndarray | None = None, seq: int = 0,
                held: np.ndarray | None = None) -> bytes:
    q = start["q"] if q is None else q
    return pack_tick(q, [(start["position"], start["quat"], start["twist"])], DT, held,
                     seq=seq)


def opened(c: TestClient, desc: dict[str, Any] | None = None) -> Any:
    """A session past its ready message (a context manager)."""
    ws = c.websocket_connect("/v1/control", headers=AUTH)
    session = ws.__enter__()
    session.send_text(json.dumps(description() if desc is None else desc))
    ready = session.receive_json()
    assert ready["type"] == "ready", ready
    return ws, session


def refused(c: TestClient, first: str | None, headers: dict[str, str] | None = None
            ) -> tuple[dict[str, Any], int]:
    """The error message and the close code answering ``first``."""
    with c.websocket_connect("/v1/control", headers=AUTH if headers is None else headers) as ws:
        if first is not None:
            ws.send_text(first)
        error = ws.receive_json()
        closing = ws.receive()
    assert closing["type"] == "websocket.close"
    return error["error"], closing["code"]


def works(c: TestClient, start: dict[str, Any]) -> None:
    """A following session answers a tick (the server keeps serving)."""
    ws, session = opened(c)
    try:
        session.send_text(json.dumps(tick_json(start)))
        assert session.receive_json()["status"] == "ok"
    finally:
        ws.__exit__(None, None, None)


def in_process(start: dict[str, Any], qs: list[np.ndarray],
               held: list[np.ndarray | None] | None = None) -> list[np.ndarray]:
    """The speeds of kdqp.Controller in process for the ticks at ``qs`` (``held``: the
    ``qd_previous`` of each)."""
    controller = Controller(description())
    pose = pose_from(start["position"], start["quat"])
    return [np.concatenate(controller.step(q, pose, start["twist"], DT, h).qd)
            for q, h in zip(qs, held or [None] * len(qs), strict=True)]


def test_ready_message_and_speeds_equal_the_controller_in_process(client, start) -> None:
    ws, session = opened(client)
    qs, got, held = [start["q"]], [], []
    try:
        for k in range(4):
            held.append(got[-1] + 1e-4 if k == 2 else None)  # measured speeds, once
            extra = {} if held[-1] is None else {"qd_previous": held[-1].tolist()}
            session.send_text(json.dumps(tick_json(start, qs[-1], seq=10 + k, **extra)))
            answer = session.receive_json()
            assert answer["type"] == "tick" and answer["seq"] == 10 + k
            assert answer["status"] == "ok", answer["message"]
            assert [len(v) for v in answer["qd"]] == [7, 7]
            got.append(np.concatenate(answer["qd"]))
            qs.append(qs[-1] + DT * got[-1])
    finally:
        ws.__exit__(None, None, None)
    want = in_process(start, qs[:-1], held)
    assert max(np.abs(g - w).max() for g, w in zip(got, want, strict=True)) <= 1e-12
    assert np.abs(got[0]).max() > 1e-3  # the part moves: speeds are not trivially zero


def test_binary_and_json_framings_give_identical_speeds(client, start) -> None:
    answers: dict[str, list[Any]] = {"json": [], "binary": []}
    for framing in answers:
        ws, session = opened(client)
        q = start["q"]
        try:
            for k in range(3):
                held = answers[framing][-1] + 1e-4 if k == 2 else None
                if framing == "json":
                    extra = {} if held is None else {"qd_previous": held.tolist()}
                    session.send_text(json.dumps(tick_json(start, q, seq=k, **extra)))
                    doc = session.receive_json()
                    qd, status = [np.asarray(v) for v in doc["qd"]], doc["status"]
                else:
                    session.send_bytes(tick_binary(start, q, seq=k, held=held))
                    data = session.receive_bytes()
                    tick, seq = unpack_answer(data, [7, 7], [f"r {j}" for j in range(14)])
                    assert seq == k and len(data) >= HEADER.size
                    qd, status = tick.qd, tick.status
                assert status == "ok"
                answers[framing].append(np.concatenate(qd))
                q = q + DT * answers[framing][-1]
        finally:
            ws.__exit__(None, None, None)
    for a, b in zip(answers["json"], answers["binary"], strict=True):
        assert np.array_equal(a, b)


def test_bad_first_message_is_refused_and_the_server_goes_on(client, start) -> None:
    error, code = refused(client, "{not json")
    assert code == 4422 and error["type"] == "RequestError" and error["field"] == "request"
    bad = description()
    bad["robots"][0]["joints"][0]["type"] = "spherical"
    bad["dt"] = -1.0
    error, code = refused(client, json.dumps(bad))
    assert code == 4422
    fields = {e["field"] for e in error["errors"]}
    assert "dt" in fields and any(f.startswith("robots[0].joints[0]") for f in fields)
    huge = description()
    huge["robots"] = huge["robots"] * 2  # 4 robots, max_robots = 3
    error, code = refused(client, json.dumps(huge))
    assert code == 4413 and error["limit"] == "max_robots"
    works(client, start)


def test_a_track_session_takes_one_target_per_robot(client) -> None:
    robot = paper_request()["robots"][0]
    desc = {"robots": [robot], "dt": DT, "solver": {"method": "qp"},
            "task": {"kind": "track", "tools": [{"robot": robot["name"],
                                                 "virtual_chain": {"type": "3P3R"}}]}}
    controller = Controller(desc)
    q = np.array([0.1, 0.2, 0.3, 0.4, -0.2, 0.3, 0.1])
    tool = controller.planner.group.kinematics(q)[0][0]
    position, quat = tool[:3, 3], matrix_to_quat(tool[:3, :3])
    twist = np.array([0.0, 0.0, 0.1, 0.02, -0.01, 0.0])
    target = {"pose": {"position": position.tolist(), "quat_xyzw": quat.tolist()},
              "twist": twist.tolist()}
    ws, session = opened(client, desc)
    try:
        session.send_text(json.dumps({"q": q.tolist(), "dt": DT, "target": target}))
        assert session.receive_json()["error"]["field"] == "target"  # a list is expected
        session.send_text(json.dumps({"q": q.tolist(), "dt": DT, "target": [target]}))
        answer = session.receive_json()
        session.send_bytes(pack_tick(q, [(position, quat, twist)], DT, seq=3))
        tick, seq = unpack_answer(session.receive_bytes(), [7], ["x"] * 7)
    finally:
        ws.__exit__(None, None, None)
    want = controller.step(q, [pose_from(position, quat)], [twist], DT)
    assert answer["status"] == want.status == "ok"
    assert np.abs(np.asarray(answer["qd"][0]) - want.qd[0]).max() <= 1e-12
    assert seq == 3 and tick.status == "ok" and np.abs(tick.qd[0]).max() > 0


def test_bad_state_size_is_an_error_naming_the_field_and_the_session_goes_on(
        client, start) -> None:
    ws, session = opened(client)
    try:
        session.send_text(json.dumps(tick_json(start, start["q"][:13], seq=5)))
        error = session.receive_json()
        assert error["error"]["field"] == "q" and error["seq"] == 5
        assert "expected 14" in error["error"]["message"]
        words = tick_json(start)
        words["q"][0] = "0.5"  # a string is not a number, nor is true
        words["target"]["twist"][0] = True
        session.send_text(json.dumps(words))
        assert session.receive_json()["error"]["field"] == "q"
        words["q"][0] = 0.5
        session.send_text(json.dumps(words))
        assert session.receive_json()["error"]["field"] == "target.twist"
        wrong = bytearray(tick_binary(start))
        struct.pack_into("<H", wrong, 8, 13)  # header.n
        session.send_bytes(bytes(wrong))
        assert session.receive_json()["error"]["field"] == "header.n"
        session.send_bytes(tick_binary(start)[:-8])  # one value short
        assert session.receive_json()["error"]["field"] == "message"
        session.send_text(json.dumps(tick_json(start)))
        assert session.receive_json()["status"] == "ok"
    finally:
        ws.__exit__(None, None, None)


def test_nan_in_a_state_is_an_error_naming_the_field(client, start) -> None:
    ws, session = opened(client)
    try:
        q = start["q"].copy()
        q[3] = np.nan
        session.send_text(json.dumps(tick_json(start, q)))  # json writes NaN
        assert session.receive_json()["error"]["field"] == "q[3]"
        doc = tick_json(start)
        doc["target"]["twist"][1] = 123456.5
        text = json.dumps(doc).replace("123456.5", "1e400")  # overflows to inf
        session.send_text(text)
        assert session.receive_json()["error"]["field"] == "target.twist[1]"
        values = bytearray(tick_binary(start, seq=9))
        struct.pack_into("<d", values, HEADER.size + 8 * (1 + 14), float("inf"))
        session.send_bytes(bytes(values))
        error = session.receive_json()
        assert error["error"]["field"] == "target.pose.position[0]" and error["seq"] == 9
        session.send_bytes(tick_binary(start, seq=10))
        tick, seq = unpack_answer(session.receive_bytes(), [7, 7], ["x"] * 14)
        assert tick.status == "ok" and seq == 10
    finally:
        ws.__exit__(None, None, None)


@pytest.mark.parametrize("relax", [None, False])
def test_an_infeasible_tick_is_a_normal_answer(client, start, relax) -> None:
    """A target out of reach: relaxed by default (the closure kept, the target missed,
    speeds within the limits), infeasible with zero speeds when the description sets
    solver.relax to false; the session goes on either way."""
    desc = description()
    if relax is not None:
        desc.setdefault("solver", {})["relax"] = relax
    ws, session = opened(client, desc)
    try:
        far = tick_json(start)
        far["target"]["pose"]["position"][0] += 5.0
        far["target"]["twist"] = [0.0] * 6
        session.send_text(json.dumps(far))
        answer = session.receive_json()
        assert answer["type"] == "tick"
        if relax is None:
            assert answer["status"] == "relaxed" and "slack" in answer["message"]
            assert any(v != 0.0 for qd in answer["qd"] for v in qd)
        else:
            assert answer["status"] == "infeasible"
            assert all(v == 0.0 for qd in answer["qd"] for v in qd)
        session.send_text(json.dumps(tick_json(start)))
        assert session.receive_json()["status"] in ("ok", "relaxed")
    finally:
        ws.__exit__(None, None, None)


def test_an_oversize_message_closes_with_4413(client, start) -> None:
    ws, session = opened(client)
    try:
        session.send_text(json.dumps(tick_json(start, pad="x" * 5000)))
        error = session.receive_json()["error"]
        closing = session.receive()
    finally:
        ws.__exit__(None, None, None)
    assert closing["code"] == 4413 and error["limit"] == "control_max_message_bytes"
    works(client, start)


def test_too_many_sessions_are_refused_with_4503(client, start) -> None:
    held = [opened(client), opened(client)]  # control_max_sessions = 2
    try:
        error, code = refused(client, None)
        assert code == 4503 and error["type"] == "Overloaded"
        assert error["limit"] == "control_max_sessions"
    finally:
        held.pop()[0].__exit__(None, None, None)
    works(client, start)  # a freed place is taken again
    held.pop()[0].__exit__(None, None, None)


def test_a_wrong_or_missing_token_closes_with_4401(client, start) -> None:
    for headers in ({}, {"Authorization": "Bearer wrong"}, {"Authorization": TOKEN}):
        error, code = refused(client, json.dumps(description()), headers=headers)
        assert code == 4401 and error["type"] == "Unauthorized"
    works(client, start)


def test_an_idle_session_closes_with_4408(client, start) -> None:
    ws, session = opened(client)
    try:
        error = session.receive_json()  # nothing sent for control_idle_timeout_s = 1.5 s
        closing = session.receive()
    finally:
        ws.__exit__(None, None, None)
    assert error["error"]["type"] == "RequestTimeout" and closing["code"] == 4408
    works(client, start)


def test_the_idle_timeout_counts_from_the_last_message_and_covers_the_first(
        client, start) -> None:
    """Ticks 0.6 s apart for 2.4 s (longer than control_idle_timeout_s = 1.5 s in all)
    keep the session open; the silence after them, and a description that never comes,
    each end in 4408."""
    ws, session = opened(client)
    began = time.monotonic()
    try:
        for _ in range(5):
            session.send_text(json.dumps(tick_json(start)))
            assert session.receive_json()["status"] == "ok"
            time.sleep(0.6)
        assert time.monotonic() - began > 2.0
        error = session.receive_json()
        closing = session.receive()
    finally:
        ws.__exit__(None, None, None)
    assert error["error"]["type"] == "RequestTimeout" and closing["code"] == 4408
    assert refused(client, None) == (error["error"], 4408)
    works(client, start)


def test_too_fast_ticks_close_with_4429(client, start) -> None:
    ws, session = opened(client)
    try:
        for _ in range(300):  # control_max_rate_hz = 100: a burst of 100 at most
            session.send_text("{}")
        codes = []
        for _ in range(301):
            message = session.receive()
            if message["type"] == "websocket.close":
                codes.append(message["code"])
                break
            doc = json.loads(message["text"])
            if doc["error"]["type"] == "RateLimited":
                assert doc["error"]["limit"] == "control_max_rate_hz"
    finally:
        ws.__exit__(None, None, None)
    assert codes == [4429]
    works(client, start)


# --------------------------------------------------------------------------- real server


#: A client process that opens a session, says so, sends a tick if asked, then waits to be
#: killed (its socket is then closed by the kernel, without a WebSocket close).
VANISHING = """
import json, sys, time
from websockets.sync.client import connect
description = sys.stdin.readline()
for _ in range(200):  # the one session place is free once the last session's end is seen
    ws = connect(sys.argv[1], additional_headers={"Authorization": sys.argv[2]},
                 proxy=None).__enter__()
    ws.send(description)
    if json.loads(ws.recv(timeout=30)).get("type") == "ready":
        break
    ws.close()
    time.sleep(0.1)
if sys.argv[3] == "tick":
    ws.send(sys.stdin.readline())
print("ready", flush=True)
time.sleep(60)
"""


def _vanish(url: str, tick: dict[str, Any] | None) -> None:
    """A client opens a session (and sends a tick) and is killed."""
    proc = subprocess.Popen([sys.executable, "-c", VANISHING, control_url(url),
                             AUTH["Authorization"], "tick" if tick else "none"],
                            stdin=subprocess.PIPE, stdout=subprocess.PIPE, text=True)
    try:
        assert proc.stdin is not None and proc.stdout is not None
        proc.stdin.write(json.dumps(description()) + "\n" + json.dumps(tick or {}) + "\n")
        proc.stdin.flush()
        assert proc.stdout.readline().strip() == "ready"
    finally:
        proc.kill()
        proc.wait(10)


def _session_after_vanishing(client: kdqp.Client) -> ControlSession:
    """The one session place is free again once the server saw the client vanish."""
    deadline = time.monotonic() + 20.0
    while True:
        try:
            return client.control(description())
        except ServiceUnavailableError:
            if time.monotonic() > deadline:
                raise
            time.sleep(0.1)


@pytest.mark.slow
def test_client_control_through_a_real_server(start) -> None:
    env = {"KDQP_API_TOKEN": TOKEN, "KDQP_CONTROL_MAX_SESSIONS": "1",
           "KDQP_HEADER_TIMEOUT_S": "1", "KDQP_BODY_TIMEOUT_S": "1",
           "KDQP_CONTROL_IDLE_TIMEOUT_S": "3",
           "KDQP_LOG_LEVEL": "warning"}
    want = in_process(start, [start["q"]])[0]
    pose = pose_from(start["position"], start["quat"])
    with serve(env, workers=1) as server, kdqp.Client(server.url, token=TOKEN) as client:
        for framing in ("json", "binary"):
            with client.control(description(), framing=framing) as session:
                assert session.robots == ["left", "right"]
                tick = session.step(start["q"], pose, start["twist"], DT)
                assert tick.status == "ok"
                assert np.abs(np.concatenate(tick.qd) - want).max() <= 1e-12
                with pytest.raises(RemoteRequestError) as info:
                    session.step(start["q"][:3], pose, start["twist"], DT)
                assert info.value.field == ("q" if framing == "json" else "header.n")
                time.sleep(1.5)  # past the HTTP header/body timeouts: the session lives on
                assert session.step(start["q"], pose, start["twist"], DT).status == "ok"
        with kdqp.Client(server.url, token="wrong") as bad, pytest.raises(AuthError):
            bad.control(description())
        with client.control(description(), framing="binary") as session:
            time.sleep(3.5)  # past the idle timeout: the service closed the session
            with pytest.raises(RemoteError) as ended:
                session.step(start["q"], pose, start["twist"], DT)
            assert ended.value.type == "RequestTimeout"
        _vanish(server.url, None)  # between ticks
        with _session_after_vanishing(client) as session:
            assert session.step(start["q"], pose, start["twist"], DT).status == "ok"
        _vanish(server.url, tick_json(start))  # with a tick in flight
        with _session_after_vanishing(client) as session:
            assert session.step(start["q"], pose, start["twist"], DT).status == "ok"

        async def one_tick() -> np.ndarray:
            async with kdqp.AsyncClient(server.url, token=TOKEN) as aclient:
                s = await aclient.control(description(), framing="binary")
                async with s:
                    tick = await s.step(start["q"], pose, start["twist"], DT)
                return np.concatenate(tick.qd)

        assert np.abs(asyncio.run(one_tick()) - want).max() <= 1e-12
        assert server.process.poll() is None


def test_a_full_plan_request_opens_the_same_session(client, start) -> None:
    """Trajectories and q0 in a description are ignored (as by kdqp.Controller)."""
    speeds = []
    for desc in (paper_request(), description()):
        ws, session = opened(client, desc)
        try:
            session.send_text(json.dumps(tick_json(start)))
            speeds.append(np.concatenate(session.receive_json()["qd"]))
        finally:
            ws.__exit__(None, None, None)
    assert np.array_equal(speeds[0], speeds[1]) and np.abs(speeds[0]).max() > 0


def test_the_client_and_server_codecs_agree_on_every_field() -> None:
    """What a session sends is what the route reads; what the route answers is what the
    session reads (both framings, a track task of two robots, every Tick field)."""
    ready = {"type": "ready", "kind": "track", "free_joints": 2, "robots": [
        {"name": "a", "joints": 2, "joint_names": ["j1", "j2"]},
        {"name": "b", "joints": 1, "joint_names": ["k"]}]}
    labels = ["a j1", "a j2", "b k"]
    poses = [pose_from([0.1, 0.2, 0.3], [0.0, 0.0, 0.6, 0.8]), np.eye(4)]
    twists = [np.arange(6.0), -np.arange(6.0)]
    q, held = np.array([0.1, -0.2, 0.3]), np.array([1.0, 2.0, 3.0])
    for framing in ("json", "binary"):
        codec = _Protocol(framing)
        codec._read_ready(json.dumps(ready))
        message = codec._encode(q, poses, twists, 0.004, held)
        parse = parse_binary_tick if framing == "binary" else parse_json_tick
        given = parse(message, 3, 2, False)
        assert np.array_equal(given.q, q) and np.array_equal(given.qd_previous, held)
        assert given.dt == 0.004 and given.seq == 1
        for got, want in zip(given.poses, poses, strict=True):
            assert np.abs(got - want).max() <= 1e-15
        assert all(np.array_equal(a, b) for a, b in zip(given.twists, twists, strict=True))
        for clearance in (None, 0.25):
            tick = Tick([np.array([0.5, -0.5]), np.array([2.0])], "relaxed", "a j2 at its limit",
                        1e-9, clearance, ["a j2"], 3e-5, np.array([0.7, -0.1]))
            answer = binary_answer(tick, 1, labels) if framing == "binary" else json_answer(tick, 1)
            back = codec._decode(answer)
            assert (back.status, back.message, back.active) == (tick.status, tick.message,
                                                                tick.active)
            assert (back.task_error, back.clearance, back.time_s) == (1e-9, clearance, 3e-5)
            assert all(np.array_equal(a, b) for a, b in zip(back.qd, tick.qd, strict=True))
            assert back.free is not None and np.array_equal(back.free, [0.7, -0.1])


@pytest.mark.slow
def test_the_benchmark_runs_every_case(tmp_path) -> None:
    out = tmp_path / "bench.json"
    script = Path(__file__).resolve().parents[2] / "examples" / "bench_control_ws.py"
    done = subprocess.run([sys.executable, str(script), "--seconds", "0.2", "--runs", "2",
                           "--json", str(out)], capture_output=True, text=True, timeout=300)
    assert done.returncode == 0, done.stderr
    figures = json.loads(out.read_text())
    kinds = [(False, "json"), (False, "binary"), (True, "json"), (True, "binary")]
    cases, pooled = figures["cases"], figures["pooled"]
    assert [(c["run"], c["collision"], c["framing"]) for c in cases] == [
        (k, *kind) for k in range(2) for kind in kinds]
    assert all(c["statuses"] == {"ok": 100} and c["rtt_p99_us"] > 0 for c in cases)
    assert [(c["collision"], c["framing"]) for c in pooled] == kinds
    for case in pooled:  # every tick of both runs counts
        runs = [c for c in cases if (c["collision"], c["framing"]) == (case["collision"],
                                                                       case["framing"])]
        assert case["ticks"] == 200 and case["statuses"] == {"ok": 200}
        assert case["rtt_max_us"] == max(c["rtt_max_us"] for c in runs)
        assert case["rtt_median_us"] <= case["rtt_p90_us"] <= case["rtt_p99_us"]
    assert len(figures["machine"]["loadavg_before"]) == 3


def test_a_session_with_free_joints_answers_their_values(client) -> None:
    """A tool free to spin about its axis (free Rz): the ready message counts the free
    joint, and every answer, JSON and binary, carries its value after the tick, as the
    controller in process has it."""
    request = single_roboturb_track(["Rz"])
    desc = copy.deepcopy(request)
    del desc["task"]["tools"][0]["trajectory"]
    problem = kdqp.compile_request(request)
    traj = next(c.trajectory for c in problem.system.chains if c.trajectory is not None)
    q = np.hstack([r.q[0] for r in kdqp.plan(request).arrays().robots])
    pose, twist = traj.poses(0.0)[0], traj.twists(0.0)[0]
    position, quat = pose[:3, 3], matrix_to_quat(pose[:3, :3])
    target = {"pose": {"position": position.tolist(), "quat_xyzw": quat.tolist()},
              "twist": twist.tolist()}
    want = Controller(copy.deepcopy(desc))
    ws = client.websocket_connect("/v1/control", headers=AUTH)
    session = ws.__enter__()
    try:
        session.send_text(json.dumps(desc))
        ready = session.receive_json()
        assert ready["type"] == "ready" and ready["free_joints"] == 1
        session.send_text(json.dumps({"q": q.tolist(), "dt": DT, "target": [target]}))
        answer = session.receive_json()
        session.send_bytes(pack_tick(q, [(position, quat, twist)], DT, seq=4))
        tick, seq = unpack_answer(session.receive_bytes(), [7], ["x"] * 7, n_free=1)
    finally:
        ws.__exit__(None, None, None)
    first = want.step(q, [pose_from(position, quat)], [twist], DT)
    second = want.step(q, [pose_from(position, quat)], [twist], DT)
    assert first.free is not None and second.free is not None
    assert answer["status"] == "ok" and np.abs(np.asarray(answer["free"]) - first.free).max() \
        <= 1e-12
    assert seq == 4 and tick.free is not None
    assert np.abs(tick.free - second.free).max() <= 1e-12
    assert np.abs(np.concatenate(tick.qd) - np.concatenate(second.qd)).max() <= 1e-12


def test_kdqp_serve_freezes_the_heap_before_serving(monkeypatch) -> None:
    """``kdqp serve`` (kdqp.service.connection.run) takes what is alive out of the
    collector's generations before it serves (short collector pauses in ticks)."""
    import gc

    from kdqp.service import connection

    seen: dict[str, int] = {}

    class Server:
        def __init__(self, config: Any) -> None:
            self.config = config

        def run(self) -> None:
            seen["frozen"] = gc.get_freeze_count()

    gc.unfreeze()
    monkeypatch.setattr(connection.uvicorn, "Server", Server)
    try:
        connection.run(Settings(workers=1, compile_workers=1))
    finally:
        gc.unfreeze()
    assert seen["frozen"] > 1000
