"""Shared cases of the batch tests: a mixed set of requests and their in-process answers."""

from __future__ import annotations

import copy
import os
from pathlib import Path
from typing import Any

import kdqp
from kdqp.batch import BatchResult, strip_timing
from kdqp.errors import KdqpError
from kdqp.paper import paper_request

#: Deadline of the mixed set [s]: the short plans take ≈ 20 ms, the long one ≈ 7 s.
DEADLINE_S = 2.0


def short_request() -> dict[str, Any]:
    """The paper's carry with a 0.05 s step (127 samples)."""
    return paper_request(dt=0.05)


def infeasible_request() -> dict[str, Any]:
    """The paper's carry with the left arm's limits 0.02 rad around its start: the plan
    stops at step 2 with status ``infeasible``."""
    req = short_request()
    start = kdqp.plan(req).arrays().robots[0].q[0]
    for j, spec in enumerate(req["robots"][0]["joints"]):
        spec["lower"], spec["upper"] = float(start[j] - 0.02), float(start[j] + 0.02)
    return req


def mixed_requests() -> list[dict[str, Any]]:
    """ok, infeasible, two invalid (schema, bad id), ok, one past its deadline, ok."""
    fast = short_request()
    other = copy.deepcopy(fast)
    other["solver"]["manipulability_weight"] = 0.1
    invalid = copy.deepcopy(fast)
    invalid["robots"][0]["joints"][0]["axis"] = [0.0, 0.0, 0.0]
    return [fast | {"id": "fast"}, infeasible_request() | {"id": 7},
            invalid | {"id": "invalid"}, fast | {"id": ["not", "an", "id"]},
            other, paper_request(dt=5e-5) | {"id": "slow"}, fast | {"id": "again"}]


def in_process(request: dict[str, Any]) -> tuple[str, Any]:
    """What ``kdqp.plan`` answers: ``(status, result document or error record)``."""
    payload = {k: v for k, v in request.items() if k != "id"}
    try:
        result = kdqp.plan(payload)
    except KdqpError as exc:
        return "error", exc.to_dict()
    return result.status, strip_timing(result.model_dump_json())


def check_mixed(results: list[BatchResult], requests: list[dict[str, Any]]) -> None:
    """Every request answered once, with its id, equal to the in-process answer."""
    assert sorted(r.index for r in results) == list(range(len(requests)))
    by_index = {r.index: r for r in results}
    statuses = [by_index[i].status for i in range(len(requests))]
    assert statuses == ["ok", "infeasible", "error", "error", "ok", "error", "ok"]
    assert [by_index[i].id for i in range(len(requests))] == [
        "fast", 7, "invalid", None, None, "slow", "again"]
    assert by_index[3].error is not None and by_index[3].error["field"] == "id"
    assert by_index[5].error is not None and by_index[5].error["type"] == "PlanTimeout"
    for i in (0, 1, 2, 4, 6):
        status, expected = in_process(requests[i])
        rec = by_index[i]
        assert rec.status == status
        if status == "error":
            assert rec.error == expected and rec.body is None
        else:
            assert rec.body is not None and strip_timing(rec.body) == expected
            assert rec.result().status == status


def children_running(marker: str, parent: int | None = None) -> list[int]:
    """Pids of live processes whose command line contains ``marker`` (Linux /proc), only
    children of ``parent`` if given."""
    found = []
    for entry in Path("/proc").iterdir():
        if not entry.name.isdigit() or int(entry.name) == os.getpid():
            continue
        try:
            cmdline = (entry / "cmdline").read_bytes().replace(b"\0", b" ").decode()
            stat = (entry / "stat").read_text().rsplit(")", 1)[1].split()
        except (OSError, IndexError):
            continue
        if parent is not None and int(stat[1]) != parent:
            continue
        if marker in cmdline and stat[0] != "Z":
            found.append(int(entry.name))
    return found


def summary(request: Any, result: Any) -> dict[str, Any]:
    """A ``reduce`` for the tests: a few numbers of a plan."""
    return {"status": result.status, "samples": len(result.t),
            "last_q": list(result.robots[0].q[-1]), "dt": request["dt"]}
