"""``kdqp.batch`` on Ray: a local two-CPU cluster started and stopped by the module."""

from __future__ import annotations

import asyncio
import json
import os
import signal
import time
from collections.abc import Iterator

import pytest
import ray

import kdqp
from kdqp.batch import BatchResult, strip_timing
from kdqp.paper import paper_request
from tests.batch.cases import DEADLINE_S, check_mixed, children_running, mixed_requests

TASK = "ray::plan_chunk"


@pytest.fixture(scope="module", autouse=True)
def cluster() -> Iterator[None]:
    ray.init(num_cpus=2, include_dashboard=False, log_to_driver=False)
    yield
    ray.shutdown()


def test_mixed_set_equals_in_process_plans() -> None:
    requests = mixed_requests()
    results = list(kdqp.batch(requests, executor="ray", deadline_s=DEADLINE_S,
                              progress=False))
    check_mixed(results, requests)


def _kill_a_running_task() -> int:
    """SIGKILL a Ray worker while it runs a chunk (polls up to 20 s for one)."""
    for _ in range(400):
        pids = children_running(TASK)
        if pids:
            os.kill(pids[0], signal.SIGKILL)
            return pids[0]
        time.sleep(0.05)
    raise AssertionError("no Ray worker ran a chunk")


def _run_with_a_kill(retries: int) -> list[BatchResult]:
    requests = [paper_request(dt=0.002) | {"id": i} for i in range(8)]
    run = kdqp.batch(requests, executor="ray", chunk_size=2, max_retries=retries,
                     progress=False)
    results = [next(run)]
    _kill_a_running_task()
    results += list(run)
    assert sorted(r.index for r in results) == list(range(8))  # nothing lost
    assert sorted(r.id for r in results) == list(range(8))  # type: ignore[type-var]
    return results


def test_killed_worker_has_its_chunk_retried() -> None:
    results = _run_with_a_kill(retries=2)
    expected = strip_timing(kdqp.plan(paper_request(dt=0.002)).model_dump_json())
    assert all(r.ok and strip_timing(r.body or b"") == expected for r in results)


def test_killed_worker_without_retries_is_reported() -> None:
    results = _run_with_a_kill(retries=0)
    crashed = [r for r in results if r.status == "error"]
    assert len(crashed) == 2  # the killed chunk's two requests
    assert all(r.error is not None and r.error["type"] == "WorkerCrashed" for r in crashed)
    assert all(r.ok for r in results if r.status != "error")


def test_service_runs_batches_on_ray_when_told() -> None:
    from kdqp.service.settings import Settings
    from kdqp.service.testing import LoopThread
    from tests.batch.cases import in_process, short_request

    good = short_request() | {"id": "r"}
    with LoopThread(Settings(workers=1, ray_address="local")) as h:
        async def go() -> list[dict[str, object]]:
            async with h.client(timeout=60) as client:
                view = (await client.post("/v1/batches", json=[good, {"robots": []}])).json()
                assert view["executor"] == "ray"
                for _ in range(600):
                    state = (await client.get(f"/v1/batches/{view['id']}")).json()["state"]
                    if state != "running":
                        break
                    await asyncio.sleep(0.1)
                text = (await client.get(view["results"])).text
                return [json.loads(line) for line in text.splitlines()]

        records = sorted(h.run(go()), key=lambda r: int(str(r["index"])))
    assert [r["status"] for r in records] == ["ok", "error"]
    assert strip_timing(records[0]["result"]) == in_process(good)[1]  # type: ignore[arg-type]


def test_reduce_on_ray_equals_the_measures_in_process() -> None:
    import functools

    from kdqp.compile import build_system
    from kdqp.schemas import parse_request
    from kdqp.studies.base_placement import measures, plan_measures

    request = paper_request(dt=0.05)
    reduce = functools.partial(plan_measures, studied=("right",))
    (rec,) = list(kdqp.batch([request], executor="ray", progress=False, reduce=reduce))
    robots = build_system(parse_request(request)).robots
    expected = measures(robots, ["right"], kdqp.plan(request))
    assert rec.reduced and rec.value() == expected
