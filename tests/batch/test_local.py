"""``kdqp.batch`` on local worker processes."""

from __future__ import annotations

import os
import signal
import threading
import time

import pytest

import kdqp
from kdqp.batch import strip_timing
from kdqp.errors import KdqpError
from tests.batch.cases import (
    DEADLINE_S,
    check_mixed,
    children_running,
    infeasible_request,
    mixed_requests,
    short_request,
    summary,
)

MARKER = "kdqp.batch_local import worker_main"


def test_mixed_set_equals_in_process_plans() -> None:
    requests = mixed_requests()
    results = list(kdqp.batch(requests, max_workers=2, deadline_s=DEADLINE_S, progress=False))
    check_mixed(results, requests)
    assert not children_running(MARKER, os.getpid())  # workers are gone after the run


def test_ordered_run_delivers_in_input_order() -> None:
    requests = [short_request() | {"id": i} for i in range(5)]
    with kdqp.batch(requests, max_workers=2, ordered=True, progress=False) as run:
        results = list(run)
    assert [r.index for r in results] == [0, 1, 2, 3, 4]
    assert [r.id for r in results] == [0, 1, 2, 3, 4]
    assert run.counts == {"ok": 5} and run.done == 5 and run.total == 5


def _kill_the_workers() -> None:
    """SIGKILL every batch worker: the one that delivered the first result was given its
    next request before the result was handed over, so at least one dies planning."""
    pids = children_running(MARKER, os.getpid())
    assert pids
    for pid in pids:
        os.kill(pid, signal.SIGKILL)


def test_killed_worker_has_its_request_retried() -> None:
    requests = [short_request() | {"id": i} for i in range(6)]
    run = kdqp.batch(requests, max_workers=2, progress=False)
    results = [next(run)]
    _kill_the_workers()
    results += list(run)
    assert sorted(r.index for r in results) == list(range(6))
    assert all(r.ok for r in results)
    assert max(r.attempts for r in results) == 2  # a killed plan ran again
    expected = strip_timing(kdqp.plan(short_request()).model_dump_json())
    assert all(strip_timing(r.body or b"") == expected for r in results)


def test_killed_worker_without_retries_is_reported() -> None:
    requests = [short_request() for _ in range(6)]
    run = kdqp.batch(requests, max_workers=2, progress=False, max_retries=0)
    results = [next(run)]
    _kill_the_workers()
    results += list(run)
    assert sorted(r.index for r in results) == list(range(6))  # nothing lost
    crashed = [r for r in results if r.status == "error"]
    assert 1 <= len(crashed) <= 2  # the plans running when the workers died
    for rec in crashed:
        assert rec.error is not None and rec.error["type"] == "WorkerCrashed"
        assert "signal 9" in rec.error["message"]
    assert all(r.ok for r in results if r.status != "error")


def test_closing_the_iterator_stops_the_workers() -> None:
    requests = [short_request() for _ in range(2)] + [short_request() | {"dt": 5e-5}] * 4
    run = kdqp.batch(requests, max_workers=2, progress=False)
    next(run)
    assert children_running(MARKER, os.getpid())
    tic = time.monotonic()
    run.close()
    assert not children_running(MARKER, os.getpid())
    assert time.monotonic() - tic < 30  # not waiting for the 7 s plans to finish
    with pytest.raises(StopIteration):
        next(run)


def test_generator_input_and_empty_batch() -> None:
    results = list(kdqp.batch((short_request() for _ in range(2)), max_workers=1,
                              progress=False))
    assert sorted(r.index for r in results) == [0, 1] and all(r.ok for r in results)
    assert list(kdqp.batch([], progress=False)) == []


def test_bad_arguments_are_refused() -> None:
    with pytest.raises(KdqpError, match="executor"):
        kdqp.batch([], executor="dask")  # type: ignore[arg-type]
    with pytest.raises(KdqpError, match="deadline_s"):
        kdqp.batch([], deadline_s=0)
    with pytest.raises(KdqpError, match="max_workers"):
        kdqp.batch([], max_workers=0)


def test_ray_missing_says_how_to_install(monkeypatch: pytest.MonkeyPatch) -> None:
    import sys

    monkeypatch.setitem(sys.modules, "ray", None)  # import ray -> ImportError
    with pytest.raises(KdqpError, match=r'pip install "kdqp\[ray\]"'):
        kdqp.batch([short_request()], executor="ray")


def test_keyboard_interrupt_stops_the_workers() -> None:
    requests = [short_request() | {"dt": 5e-5}] * 4  # ≈ 7 s each
    run = kdqp.batch(requests, max_workers=2, progress=False)
    timer = threading.Timer(3.0, os.kill, (os.getpid(), signal.SIGINT))
    timer.start()
    try:
        with pytest.raises(KeyboardInterrupt):
            for _ in run:
                pass
    finally:
        timer.cancel()
    assert not children_running(MARKER, os.getpid())


def test_unreachable_ray_cluster_is_a_clear_error() -> None:
    with pytest.raises(KdqpError, match="cannot start or join the Ray cluster") as err:
        list(kdqp.batch([short_request()], executor="ray", address="ray://127.0.0.1:1",
                        progress=False))
    assert err.value.field == "address"


def test_reduce_runs_in_the_worker_and_returns_its_value() -> None:
    requests = [short_request() | {"id": "a"}, infeasible_request(), {"robots": []}]
    results = sorted(kdqp.batch(requests, max_workers=2, progress=False, reduce=summary),
                     key=lambda r: r.index)
    for req, rec in zip(requests[:2], results[:2], strict=True):
        plan = kdqp.plan({k: v for k, v in req.items() if k != "id"})
        assert rec.reduced and rec.status == plan.status
        assert rec.value() == {"status": plan.status, "samples": len(plan.t),
                               "last_q": plan.robots[0].q[-1], "dt": req["dt"]}
        with pytest.raises(KdqpError, match="reduce"):
            rec.result()
    assert results[2].status == "error" and results[2].value() is None
    with pytest.raises(KdqpError, match="picklable") as err:
        kdqp.batch(requests, reduce=lambda req, res: 0)
    assert err.value.field == "reduce"
