"""A URDF with collision meshes reaches the service with its shapes: the client converts
it locally (hulls within max_hull_vertices), the service plans with collision, and the
same URDF text sent as is is refused naming the link, never planned without its meshes."""

from __future__ import annotations

import json
import time
from collections.abc import Iterator
from importlib.metadata import distribution
from pathlib import Path
from typing import Any

import httpx
import numpy as np
import pytest

import kdqp
from kdqp.client import AsyncClient, Client
from kdqp.compile import robot_from_spec
from kdqp.errors import RequestError
from kdqp.models import convert
from kdqp.models.convert import convert_request
from kdqp.models.hulls import DEFAULT_MAX_HULL_VERTICES
from kdqp.models.urdf import from_urdf
from kdqp.schemas import Pose
from kdqp.service.settings import Settings
from kdqp.service.testing import LoopThread

ROBOTS = Path(str(distribution("example-robot-data").locate_file(
    "cmeel.prefix/share/example-robot-data/robots")))
PANDA = ROBOTS / "panda_description/urdf/panda.urdf"
PACKAGES = {"example-robot-data": ROBOTS.parent}
Q0 = [0.0, -0.785, 0.0, -2.356, 0.0, 1.571, 0.785]
SLOW_S = 1.0


@pytest.fixture(scope="module")
def harness() -> Iterator[LoopThread]:
    with LoopThread(Settings(workers=1, queue_size=2, plan_timeout_s=60)) as h:
        yield h


def panda_request(urdf: str) -> dict[str, Any]:
    """The Panda (``urdf``: text or path) moving its tool 7 cm past a ball."""
    spec = from_urdf(PANDA.read_text(), "panda_link0", "panda_hand_tcp")
    start = robot_from_spec(spec, "arm").tool_in_world(Q0)
    end = start.copy()
    end[:3, 3] += [0.0, 0.05, 0.05]
    return {"robots": [{"name": "arm", "urdf": urdf, "base_link": "panda_link0",
                        "tool_link": "panda_hand_tcp", "q0": Q0}],
            "obstacles": [{"name": "ball", "shape": {"type": "sphere", "radius": 0.05},
                           "pose": {"position": [0.5, 0.3, 0.5]}}],
            "task": {"kind": "track", "tools": [{"robot": "arm", "trajectory": {
                "times": [0.0, 0.5], "poses": [Pose.from_matrix(start).model_dump(),
                                               Pose.from_matrix(end).model_dump()]}}]},
            "dt": 0.05}


def _async_client(h: LoopThread, **kwargs: Any) -> AsyncClient:
    return AsyncClient("http://127.0.0.1", transport=httpx.ASGITransport(app=h.app), **kwargs)


def _plan(h: LoopThread, request: dict[str, Any], **kwargs: Any) -> kdqp.PlanResult:
    async def go() -> kdqp.PlanResult:
        async with _async_client(h, **kwargs) as c:
            return await c.plan(request)

    return h.run(go())


def test_client_converts_meshes_and_the_service_plans_with_collision(harness: LoopThread
                                                                     ) -> None:
    local = convert_request(panda_request(str(PANDA)), package_dirs=PACKAGES)
    result = _plan(harness, panda_request(str(PANDA)), package_dirs=PACKAGES)
    d = result.diagnostics
    assert result.status == "ok", result.message
    assert d.min_clearance_m is not None and np.isfinite(d.min_clearance_m)
    assert d.min_clearance_m > 0.0 and d.closest_pair is not None
    assert any(name.startswith("arm/panda_link") for name in d.closest_pair)
    assert d.max_hull_error_m == pytest.approx(local.hull_error_m, rel=1e-12)
    assert d.max_hull_error_m is not None and d.max_hull_error_m > 0.0
    assert d.setup_time_s > 0.0
    # URDF text with the package map plans the same robot, exact hulls report no error.
    text = _plan(harness, panda_request(PANDA.read_text()), package_dirs=PACKAGES,
                 max_hull_vertices=4096)
    assert text.status == "ok" and text.diagnostics.max_hull_error_m == 0.0
    assert text.diagnostics.min_clearance_m is not None


def test_the_service_refuses_mesh_urdf_text(harness: LoopThread) -> None:
    request = panda_request(PANDA.read_text())

    async def go(body: dict[str, Any]) -> httpx.Response:
        async with httpx.AsyncClient(transport=httpx.ASGITransport(app=harness.app),
                                     base_url="http://127.0.0.1") as raw:
            return await raw.post("/v1/plan", json=body)

    refused = harness.run(go(request))
    assert refused.status_code == 422
    error = refused.json()["error"]
    assert error["field"] == "robots[0].urdf.link[panda_link0]"
    assert "cannot be read on the server" in error["message"]
    assert "kdqp.Client" in error["message"]
    # Without collision the meshes are not needed: planned, no clearance.
    free = harness.run(go(request | {"collision": {"enabled": False}}))
    assert free.status_code == 200 and free.json()["diagnostics"]["min_clearance_m"] is None


def test_setup_time_counts_the_conversion_and_plan_time_does_not(
        harness: LoopThread, monkeypatch: pytest.MonkeyPatch) -> None:
    real = convert.from_urdf

    def slow(*args: Any, **kwargs: Any) -> Any:
        time.sleep(SLOW_S)
        return real(*args, **kwargs)

    monkeypatch.setattr(convert, "from_urdf", slow)
    result = _plan(harness, panda_request(str(PANDA)), package_dirs=PACKAGES)
    assert result.status == "ok"
    assert result.diagnostics.setup_time_s >= SLOW_S
    assert result.diagnostics.plan_time_s < SLOW_S


def test_sync_client_sends_hulls_not_urdf(monkeypatch: pytest.MonkeyPatch) -> None:
    """The body a sync Client sends: joints, tool and ≤ budget mesh hulls, no urdf."""
    sent: list[dict[str, Any]] = []

    def answer(request: httpx.Request) -> httpx.Response:
        body = json.loads(request.content)
        sent.append(body)
        return httpx.Response(200, content=kdqp.plan(body).model_dump_json().encode(),
                              headers={"Content-Type": "application/json"})

    with Client("http://127.0.0.1", transport=httpx.MockTransport(answer),
                package_dirs=PACKAGES, max_hull_vertices=16) as c:
        result = c.plan(panda_request(str(PANDA)))
    (robot,) = sent[0]["robots"]
    assert not {"urdf", "base_link", "tool_link"} & set(robot)
    assert len(robot["joints"]) == 7 and robot["q0"] == Q0
    meshes = [link["shape"] for link in robot["links"] if link["shape"]["type"] == "mesh"]
    assert len(meshes) == 9 and all(len(m["vertices"]) <= 16 for m in meshes)
    assert all(m["hull_error_m"] > 0.0 for m in meshes)
    assert result.status == "ok" and result.diagnostics.min_clearance_m is not None
    assert result.diagnostics.max_hull_error_m == max(m["hull_error_m"] for m in meshes)


def test_conversion_errors_name_the_robot(tmp_path: Path) -> None:
    copy = tmp_path / "panda.urdf"  # outside its package, without a package map
    copy.write_text(PANDA.read_text())
    with pytest.raises(RequestError) as info:
        convert_request(panda_request(str(copy)))
    assert info.value.field == "robots[0].urdf.link[panda_link0]"
    assert "not found" in info.value.reason
    request = panda_request(str(PANDA))
    del request["robots"][0]["tool_link"]
    with pytest.raises(RequestError) as info:
        convert_request(request, package_dirs=PACKAGES)
    assert info.value.field == "robots[0].urdf" and "tool_link" in info.value.reason
    with pytest.raises(ValueError):
        Client("http://127.0.0.1", max_hull_vertices=3)
    # Collision off: no mesh is read (none could be found here), the joints still come.
    off = convert_request(panda_request(str(copy)) | {"collision": {"enabled": False}})
    assert isinstance(off.request, dict)
    (robot,) = off.request["robots"]
    assert robot["links"] == [] and len(robot["joints"]) == 7
    # A robot with its own links keeps them; the URDF's meshes are not read.
    own = panda_request(str(copy))
    ball = {"name": "hand", "after_joint": 6, "shape": {"type": "sphere", "radius": 0.05}}
    own["robots"][0]["links"] = [ball]
    kept = convert_request(own).request
    assert isinstance(kept, dict) and kept["robots"][0]["links"] == [ball]
    # Robots without urdf: the request is sent unchanged.
    plain = kdqp.paper.paper_request()
    assert convert_request(plain).request is plain
    assert DEFAULT_MAX_HULL_VERTICES == 32
