"""OpenAPI response examples of the plan routes: an ``ok`` and an ``infeasible`` result, and a
422 listing every invalid field (the shapes :mod:`kdqp.schemas` and
:mod:`kdqp.service.errors` define)."""

from __future__ import annotations

import copy
from typing import Any

_ROBOT: dict[str, Any] = {"name": "left", "joint_names": ["q1", "q2"],
          "q": [[0.0, 0.5], [0.05, 0.52], [0.1, 0.55]],
          "qd": [[0.1, 0.04], [0.1, 0.06], [0.0, 0.0]],
          "qdd": [[0.2, 0.08], [0.0, 0.04], [-0.2, -0.12]]}

_DIAGNOSTICS: dict[str, Any] = {
    "max_task_error_m": 2.1e-10, "max_task_error_rad": 3.4e-10, "steps": 2,
    "min_clearance_m": 0.043, "closest_pair": ["left/l4", "pillar"], "plan_time_s": 0.004,
    "solve_time_s": 0.0006, "duration_s": 1.0}

OK: dict[str, Any] = {
    "status": "ok", "message": "", "t": [0.0, 0.5, 1.0], "task_time": [0.0, 0.5, 1.0],
    "robots": [_ROBOT], "failed_step": None, "diagnostics": _DIAGNOSTICS}

INFEASIBLE: dict[str, Any] = {**copy.deepcopy(OK), "status": "infeasible", "failed_step": 1,
              "t": [0.0, 0.5], "task_time": [0.0, 0.5],
              "robots": [{**_ROBOT, "q": _ROBOT["q"][:2], "qd": [[0.1, 0.04], [0.0, 0.0]],
                          "qdd": [[0.2, 0.08], [-0.2, -0.08]]}],
              "message": "step 1: the limits cannot hold together with the task; collision "
                         "pair left/l4 – pillar at 0.0100 m (safety distance 0.01 m)"}
INFEASIBLE["diagnostics"] = {**_DIAGNOSTICS, "steps": 1, "min_clearance_m": 0.01,
                             "duration_s": 0.5}

INVALID = {"error": {
    "type": "RequestError", "message": "robots[0].name: Field required",
    "field": "robots[0].name",
    "errors": [{"field": "robots[0].name", "reason": "Field required"},
               {"field": "task", "reason": "Field required"}]}}


def with_examples(responses: dict[int | str, dict[str, Any]]) -> dict[int | str, dict[str, Any]]:
    """``responses`` of a plan route with the ok / infeasible (200) and 422 examples added."""
    out = copy.deepcopy(responses)
    ok = out.setdefault(200, {}).setdefault("content", {}).setdefault("application/json", {})
    ok["examples"] = {
        "ok": {"summary": "Every sample meets the task and the limits", "value": OK},
        "infeasible": {"summary": "Stopped at a step; the partial trajectory",
                       "value": INFEASIBLE}}
    bad = out.setdefault(422, {}).setdefault("content", {}).setdefault("application/json", {})
    bad["examples"] = {"invalid": {"summary": "Every invalid field, the first as field",
                                   "value": INVALID}}
    return out
