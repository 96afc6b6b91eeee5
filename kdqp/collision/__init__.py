"""Collision avoidance: link geometry, obstacles, pairs, distances, velocity dampers.

Entry point for the planner: :func:`collision_terms` turns a request's geometry
(``robots[i].links``, ``obstacles``, ``task.object_links``) and ``collision`` settings
into a :class:`~kdqp.collision.damper.VelocityDamper` constraint and, when
``repulsion_weight > 0``, a :class:`~kdqp.collision.damper.Repulsion` cost.
:func:`clearance_along` evaluates the clearance of any planned trajectory (e.g. a
pseudo-inverse plan, whose steps never see the constraints).
"""

from __future__ import annotations

from typing import Any

import numpy as np

from kdqp.collision.damper import Repulsion, VelocityDamper
from kdqp.collision.distance import Witness, shape_distance
from kdqp.collision.geometry import CollisionError, CollisionShape, make_shape
from kdqp.collision.model import CollisionModel
from kdqp.collision.pairs import build_elements, build_pairs
from kdqp.schemas import PlanRequest, PlanResult, parse_request
from kdqp.se3 import Array
from kdqp.system import System, build_system

__all__ = [
    "CollisionError",
    "CollisionModel",
    "CollisionShape",
    "Repulsion",
    "VelocityDamper",
    "Witness",
    "build_model",
    "clearance_along",
    "collision_terms",
    "make_shape",
    "shape_distance",
]


def build_model(req: PlanRequest, system: System, influence_distance: float | None = None
                ) -> CollisionModel:
    """The :class:`CollisionModel` of a request.

    Args:
        req: The validated request.
        system: Its system.
        influence_distance: Override of ``collision.influence_distance`` [m] (``inf``:
            exact distances of every pair).

    Raises:
        RequestError: bad geometry or ``ignore`` entries, naming the field.
    """
    elements, carrier = build_elements(req, system)
    pairs = build_pairs(req, system, elements, carrier)
    grasp = system.grasp_in_object[carrier] if carrier >= 0 else None
    d_i = req.collision.influence_distance if influence_distance is None else influence_distance
    return CollisionModel(system.robots, elements, pairs, d_i, grasp, carrier,
                          req.collision.safety_distance)


def collision_terms(req: PlanRequest, system: System) -> tuple[list[Any], list[Any]]:
    """Constraint and cost terms of a request's collision settings.

    Returns:
        ``([VelocityDamper], [Repulsion] or [])``; both empty when no pair is checked.
    """
    model = build_model(req, system)
    if not model.pairs:
        return [], []
    s = req.collision
    constraints: list[Any] = [VelocityDamper(model, s.safety_distance, s.gain)]
    objectives: list[Any] = [Repulsion(model, s.repulsion_weight, s.gain, s.safety_distance)
                             ] if s.repulsion_weight > 0 else []
    return constraints, objectives


def clearance_along(request: PlanRequest | dict[str, Any], result: PlanResult
                    ) -> tuple[Array, list[tuple[str, str] | None]]:
    """Exact clearance of a planned trajectory at every sample.

    Args:
        request: The request that was planned.
        result: Its result (any method).

    Returns:
        ``(clearance, pairs)``: the smallest signed distance over every checked pair at
        each sample (K,) [m], and the pair attaining it (``None`` without pairs).
    """
    req = parse_request(request)
    system = build_system(req)
    model = build_model(req, system, influence_distance=np.inf)
    qs = [np.asarray(r.q, dtype=float) for r in result.robots]
    k_total = qs[0].shape[0] if qs else 0
    out = np.full(k_total, np.inf)
    names: list[tuple[str, str] | None] = [None] * k_total
    for k in range(k_total):
        kin = [r.kinematics_with_bodies(q[k]) for r, q in zip(system.robots, qs, strict=True)]
        dist = model.distances([x[2] for x in kin], [x[0] for x in kin])
        if dist.pairs.size:
            i = int(np.argmin(dist.distance))
            out[k] = dist.distance[i]
            names[k] = model.names[int(dist.pairs[i])]
    return out, names
