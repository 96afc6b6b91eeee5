"""diagnostics.setup_time_s: the compile step (parsing, URDF conversion, system and
scene build), reported apart from plan_time_s."""

from __future__ import annotations

import time
from typing import Any

import pytest

import kdqp
from kdqp import compile as compile_module
from kdqp.paper import paper_request
from kdqp.scenes import scene_request

SLOW_S = 1.0


def test_setup_time_is_reported() -> None:
    result = kdqp.plan(paper_request(dt=0.5))
    d = result.diagnostics
    assert result.status == "ok" and d.setup_time_s > 0.0 and d.plan_time_s > 0.0
    assert d.max_hull_error_m is None  # no mesh shape


def test_a_slow_scene_build_counts_in_setup_not_in_plan(monkeypatch: pytest.MonkeyPatch
                                                        ) -> None:
    real = compile_module._scene

    def slow(*args: Any, **kwargs: Any) -> Any:
        time.sleep(SLOW_S)
        return real(*args, **kwargs)

    monkeypatch.setattr(compile_module, "_scene", slow)
    problem = compile_module.compile_request(scene_request())
    assert problem.setup_time >= SLOW_S
    request = scene_request()
    request["dt"] = 0.5
    result = kdqp.plan(request)
    assert result.diagnostics.setup_time_s >= SLOW_S
    assert result.diagnostics.plan_time_s < SLOW_S
    assert result.diagnostics.min_clearance_m is not None
