"""``/v1/fk``, ``/v1/ik``, a shipped model by name in ``/v1/plan`` and the 422's error list."""

from __future__ import annotations

from collections.abc import Iterator
from typing import Any

import httpx
import numpy as np
import pytest

from kdqp.kinematics_api import fk
from kdqp.models.panda import Q_READY
from kdqp.service.settings import Settings
from kdqp.service.testing import LoopThread
from tests.test_kinematics_api import model_request

PANDA = {"name": "p", "model": "panda", "options": {"hand": False}}


@pytest.fixture(scope="module")
def harness() -> Iterator[LoopThread]:
    with LoopThread(Settings(workers=1, queue_size=2, plan_timeout_s=60)) as h:
        yield h


def post(h: LoopThread, path: str, body: Any) -> httpx.Response:
    async def go() -> httpx.Response:
        async with h.client() as client:
            return await client.post(path, json=body)

    return h.run(go())


def test_fk_then_ik(harness: LoopThread) -> None:
    answer = post(harness, "/v1/fk", {"robot": PANDA, "q": list(Q_READY)})
    assert answer.status_code == 200, answer.text
    tool = answer.json()["tool"]
    assert np.allclose(tool["position"], fk(PANDA, Q_READY).position)
    back = post(harness, "/v1/ik", {"robot": PANDA, "tool": tool, "seed": list(Q_READY)})
    assert back.status_code == 200, back.text
    assert np.allclose(back.json()["q"], Q_READY, atol=1e-6)


def test_fk_ik_refuse_bad_input(harness: LoopThread) -> None:
    short = post(harness, "/v1/fk", {"robot": PANDA, "q": [0.0]})
    assert short.status_code == 422 and short.json()["error"]["field"] == "q"
    unknown = post(harness, "/v1/fk", {"robot": {"name": "p", "model": "nope"}, "q": [0.0]})
    assert unknown.status_code == 422 and unknown.json()["error"]["field"] == "robot.model"
    far = post(harness, "/v1/ik", {"robot": PANDA, "tool": {"position": [3.0, 0.0, 0.0]},
                                   "attempts": 2})
    assert far.status_code == 422
    assert far.json()["error"]["type"] == "UnreachableError"
    assert far.json()["error"]["field"] == "tool_pose"


def test_a_named_model_plans_over_http(harness: LoopThread) -> None:
    answer = post(harness, "/v1/plan", model_request())
    assert answer.status_code == 200, answer.text
    assert answer.json()["status"] == "ok"
    bad = model_request()
    bad["robots"][0]["options"] = {"hand": 3}
    refused = post(harness, "/v1/plan", bad)
    assert refused.status_code == 422
    assert refused.json()["error"]["field"] == "robots[0].options.hand"


def test_the_422_lists_every_invalid_field(harness: LoopThread) -> None:
    answer = post(harness, "/v1/plan", {"robots": [{"model": "panda"}]})
    assert answer.status_code == 422
    error = answer.json()["error"]
    fields = [e["field"] for e in error["errors"]]
    assert "robots[0].name" in fields and "task" in fields and error["field"] == fields[0]
