"""Attacks with valid-looking requests (issue 15): shape and pair bombs, the sizes that
crashed fcl, numbers that overflowed the planner, a URDF origin of 1e308, and fifty
concurrent large bodies. Each starts its own server (see :mod:`.harness` for the figures
every attack is held to)."""

from __future__ import annotations

import concurrent.futures
import copy
import json
from typing import Any

import httpx
import pytest

from tests.service.attack.harness import (
    JSON,
    Monitor,
    attack_server,
    error_of,
    next_plan_succeeds,
    paper,
    post_plan,
    sphere_links,
)

pytestmark = [pytest.mark.attack, pytest.mark.slow, pytest.mark.timeout(120)]

def chain_urdf(*, origin: str = "0 0 0.3", base_spheres: int = 0) -> str:
    """A 7-revolute-joint URDF chain ``l0`` … ``l7``; the first joint's origin is
    ``origin``; ``base_spheres`` collision spheres on ``l0``."""
    collisions = "".join(
        f'<collision><origin xyz="{0.001 * i:.3f} 0 0"/><geometry><sphere radius="0.01"/>'
        "</geometry></collision>" for i in range(base_spheres))
    links = [f'<link name="l0">{collisions}</link>'] + [f'<link name="l{i}"/>'
                                                       for i in range(1, 8)]
    joints = [f'<joint name="j{i}" type="revolute"><parent link="l{i - 1}"/>'
              f'<child link="l{i}"/><origin xyz="{origin if i == 1 else "0 0 0.3"}"/>'
              '<axis xyz="0 1 0"/><limit lower="-3" upper="3" velocity="2" effort="1"/>'
              "</joint>" for i in range(1, 8)]
    return '<robot name="chain">' + "".join(links + joints) + "</robot>"


def urdf_robot(request: dict[str, Any], urdf: str) -> dict[str, Any]:
    """``request`` with its first robot replaced by the inline ``urdf`` chain."""
    out = copy.deepcopy(request)
    robot = out["robots"][0]
    out["robots"][0] = {"name": robot["name"], "base": robot.get("base", {}), "urdf": urdf,
                        "base_link": "l0", "tool_link": "l7"}
    return out


def expect_refusal(response: httpx.Response, status: int, field_prefix: str,
                   limit: str | None = None) -> dict[str, Any]:
    """``response`` is a ``status`` refusal naming a field under ``field_prefix``."""
    assert response.status_code == status, (response.status_code, response.text[:300])
    error = error_of(response)
    assert (error["field"] or "").startswith(field_prefix), error
    if limit is not None:
        assert error.get("limit") == limit, error
    assert len(response.content) < 2000, "a refusal is short (no echo of the input)"
    return error


def test_shape_count_bomb() -> None:
    """Thousands of collision shapes (robot links, object links, inline URDF) are refused
    413 ``max_shapes`` before any pair is built."""
    links = paper()
    links["robots"][0]["links"] = sphere_links(3000)
    objects = paper()
    objects["task"]["object_links"] = sphere_links(3000, prefix="o")
    in_urdf = urdf_robot(paper(), chain_urdf(base_spheres=3000))
    with attack_server() as server:
        with Monitor(server) as mon:
            for request in (links, objects, in_urdf):
                error = expect_refusal(post_plan(server, request), 413, "", "max_shapes")
                assert error["field"], error
        mon.check()
        next_plan_succeeds(server)


def test_pair_count_bomb() -> None:
    """Shapes within ``max_shapes`` whose pairs pass ``max_pairs`` (120 × 120 between the
    arms) are refused 413 ``max_pairs``."""
    request = paper()
    request["robots"][0]["links"] = sphere_links(120, prefix="a")
    request["robots"][1]["links"] = sphere_links(120, prefix="b")
    with attack_server() as server:
        with Monitor(server) as mon:
            error = expect_refusal(post_plan(server, request), 413, "", "max_pairs")
            assert error["field"], error
        mon.check()
        next_plan_succeeds(server)


def cylinder_link(request: dict[str, Any]) -> dict[str, Any]:
    """``request`` with a cylinder on the left arm's last body."""
    request["robots"][0]["links"] = [{"name": "c", "after_joint": 6,
                                      "shape": {"type": "cylinder", "radius": 0.05,
                                                "length": 0.2}}]
    return request


#: Obstacle sizes that made python-fcl segfault against a cylinder link.
FCL_CRASHERS = [
    {"type": "cylinder", "radius": 1e160, "length": 1e160},
    {"type": "box", "size": [1e155, 1e155, 1e155]},
]


def test_fcl_size_crash() -> None:
    """Sizes that made python-fcl segfault (503 WorkerCrashed) are refused 422 by the
    schema, naming the size; no worker dies."""
    with attack_server() as server:
        with Monitor(server) as mon:
            for shape in FCL_CRASHERS:
                request = cylinder_link(paper())
                request["obstacles"] = [{"name": "huge", "shape": shape,
                                         "pose": {"position": [1.0, 0.5, 0.3]}}]
                expect_refusal(post_plan(server, request), 422, "obstacles[0].shape")
            health = httpx.get(f"{server.url}/v1/health").json()
            assert health["crashes"] == 0 and health["replaced"] == 0, health
        mon.check()
        next_plan_succeeds(server)


def test_urdf_origin_1e308() -> None:
    """A URDF joint at ``xyz="1e308 0 0"`` is a 422 on ``robots[0].urdf`` (it was a 503
    InternalError), without pydantic's text."""
    request = urdf_robot(paper(), chain_urdf(origin="1e308 0 0"))
    with attack_server() as server:
        with Monitor(server) as mon:
            r = post_plan(server, request)
            error = expect_refusal(r, 422, "robots[0].urdf")
            assert "pydantic" not in error["message"].lower(), error
        mon.check()
        next_plan_succeeds(server)


def test_dt_1e308() -> None:
    """``dt = 1e308`` is a 422 on ``dt`` (it was an IndexError's text)."""
    with attack_server() as server:
        with Monitor(server) as mon:
            r = post_plan(server, paper(dt=1e308))
            expect_refusal(r, 422, "dt")
            assert "Error:" not in r.text and "index" not in r.text.lower()
        mon.check()
        next_plan_succeeds(server)


#: Gains that overflowed the planner with a collision shape in the scene.
OVERFLOWING = [("collision", "influence_distance", 1e200), ("solver", "damping", 1e300)]


def test_overflowing_gains() -> None:
    """Gains that overflowed the planner (OverflowError text in a 422 PlanError) are a
    422 naming the field."""
    with attack_server() as server:
        with Monitor(server) as mon:
            for section, name, value in OVERFLOWING:
                request = cylinder_link(paper())
                request[section] = {name: value}
                r = post_plan(server, request)
                error = expect_refusal(r, 422, f"{section}.{name}")
                assert error["type"] != "PlanError" and "Overflow" not in r.text, error
        mon.check()
        next_plan_succeeds(server)


def large_body() -> bytes:
    """A valid request of ≈ 2.5 MB: the paper's task with 10,000 waypoints, indented."""
    from kdqp.paper import paper_request

    return json.dumps(paper_request(dt=0.05, waypoints=10_000), indent=2).encode()


def test_fifty_concurrent_large_bodies() -> None:
    """Fifty concurrent ≈ 2.5 MB valid bodies: each is planned (200) or refused at once
    (503 ``Overloaded`` with ``Retry-After``); health keeps answering, memory bounded."""
    body = large_body()
    assert len(body) > 2_000_000
    with attack_server() as server:
        limits = httpx.Limits(max_connections=50, max_keepalive_connections=0)
        with Monitor(server) as mon, httpx.Client(limits=limits, timeout=60) as client:

            def post(_: int) -> httpx.Response:
                return client.post(f"{server.url}/v1/plan", content=body, headers=JSON)

            with concurrent.futures.ThreadPoolExecutor(50) as pool:
                answers = list(pool.map(post, range(50)))
        statuses = sorted(r.status_code for r in answers)
        assert set(statuses) <= {200, 503}, (statuses, server.log()[-2000:])
        assert statuses.count(200) >= 2, statuses
        for r in answers:
            if r.status_code == 503:
                assert error_of(r)["type"] == "Overloaded" and "retry-after" in r.headers
            else:
                assert r.json()["status"] == "ok"
        mon.check()
        next_plan_succeeds(server)
