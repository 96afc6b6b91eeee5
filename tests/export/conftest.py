"""Shared plans of the export tests."""

from __future__ import annotations

from typing import Any

import numpy as np
import pytest

import kdqp
from kdqp.paper import paper_request
from kdqp.schemas import PlanResult


def capped_request() -> dict[str, Any]:
    """The paper's carry (dt = 0.02 s) with the two wrist joints of each robot capped at
    0.7 × their uncapped peak speed (tests/test_planner.py's speed-limit setting)."""
    base = kdqp.plan(paper_request(dt=0.02))
    req = paper_request(dt=0.02)
    for robot, traj in zip(req["robots"], base.robots, strict=True):
        peak = np.abs(np.asarray(traj.qd)).max(axis=0)
        for j in (5, 6):
            robot["joints"][j]["max_velocity"] = float(0.7 * peak[j])
    return req


@pytest.fixture(scope="session")
def capped() -> tuple[dict[str, Any], PlanResult]:
    """The capped request and its plan (status ok, speed limits active)."""
    req = capped_request()
    result = kdqp.plan(req)
    assert result.status == "ok"
    return req, result
