"""No shipped model starts at its safety distance: every self pair at the ready pose is clear."""

from __future__ import annotations

import importlib

import numpy as np
import pytest

from kdqp import models
from kdqp.collision import build_model
from kdqp.compile import compile_request
from kdqp.config import CollisionConfig
from kdqp.kinematics_api import fk

#: How far above the safety distance each self pair must be at the ready pose [m].
MARGIN = 0.01


def ready_pose(name: str) -> np.ndarray:
    """The model module's ``Q_READY`` (zeros without one)."""
    module = importlib.import_module(models.MODELS[name].__module__)
    dof = len(models.load(name).joints)
    return np.asarray(getattr(module, "Q_READY", np.zeros(dof)), dtype=float)


@pytest.mark.parametrize("name", models.names())
def test_self_pairs_are_clear_at_the_ready_pose(name: str) -> None:
    q = ready_pose(name)
    entry = {"name": "r", "model": name}
    start = fk(entry, q).model_dump()
    end = {**start, "position": [*start["position"][:2], start["position"][2] + 0.01]}
    problem = compile_request({"dt": 0.1, "robots": [{**entry, "q0": [float(x) for x in q]}],
                               "task": {"kind": "track", "tools": [{"robot": "r", "trajectory": {
                                   "times": [0.0, 1.0], "poses": [start, end]}}]}})
    if not models.load(name).links:
        assert problem.scene is None
        return
    assert problem.scene is not None and problem.scene.pairs
    model = build_model(problem.scene, problem.system, problem.collision,
                        influence_distance=np.inf)
    tool, _, bodies = problem.system.robots[0].kinematics_with_bodies(q)
    found = model.distances([bodies], [tool])
    closest = int(np.argmin(found.distance))
    safety = CollisionConfig().safety_distance
    assert found.distance[closest] > safety + MARGIN, model.names[int(found.pairs[closest])]
