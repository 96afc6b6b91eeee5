"""Collision avoidance: link geometry, obstacles, pairs, distances, velocity dampers.

Entry point for the planner: :func:`collision_terms` turns a problem's collision scene
(:class:`~kdqp.collision.pairs.CollisionScene`, built by :mod:`kdqp.compile` from
``robots[i].links``, ``obstacles`` and ``task.object_links``) and collision settings into
a :class:`~kdqp.collision.damper.VelocityDamper` constraint and, when
``repulsion_weight > 0``, a :class:`~kdqp.collision.damper.Repulsion` cost. The clearance
of any planned trajectory (e.g. a pseudo-inverse plan, whose steps never see the
constraints) is :func:`kdqp.diagnostics.clearance_along`.

kdqp computes its distances itself rather than leaving them to python-fcl, because
python-fcl 0.7 gets several cases wrong (box–box off the x axis, GJK accuracy, −1 on
penetration, hangs and segfaults on degenerate input); README's collision section lists
each fault with the test that pins it. Only cylinder pairs call fcl, behind guards.
"""

from __future__ import annotations

from typing import Any

from kdqp.collision.damper import Repulsion, VelocityDamper
from kdqp.collision.distance import Witness, shape_distance
from kdqp.collision.geometry import CollisionError, CollisionShape, make_shape
from kdqp.collision.model import CollisionModel
from kdqp.collision.pairs import CollisionScene
from kdqp.config import CollisionConfig
from kdqp.system import System

__all__ = [
    "CollisionError",
    "CollisionModel",
    "CollisionScene",
    "CollisionShape",
    "Repulsion",
    "VelocityDamper",
    "Witness",
    "build_model",
    "collision_terms",
    "make_shape",
    "shape_distance",
]


def build_model(scene: CollisionScene, system: System, config: CollisionConfig,
                influence_distance: float | None = None) -> CollisionModel:
    """The per-step :class:`CollisionModel` of a scene.

    Args:
        scene: The scene's elements and pairs.
        system: Its system.
        config: Collision settings.
        influence_distance: Override of ``collision.influence_distance`` [m] (``inf``:
            exact distances of every pair).
    """
    carrier = scene.carrier
    grasp = system.grasp_in_object[carrier] if carrier >= 0 else None
    d_i = config.influence_distance if influence_distance is None else influence_distance
    return CollisionModel(system.robots, list(scene.elements), list(scene.pairs), d_i, grasp,
                          carrier, config.safety_distance)


def collision_terms(scene: CollisionScene | None, system: System, config: CollisionConfig
                    ) -> tuple[list[Any], list[Any]]:
    """Constraint and cost terms of a scene.

    Returns:
        ``([VelocityDamper], [Repulsion] or [])``; both empty without a scene or pairs.
    """
    if scene is None or not scene.pairs:
        return [], []
    model = build_model(scene, system, config)
    constraints: list[Any] = [VelocityDamper(model, config.safety_distance, config.gain)]
    objectives: list[Any] = [Repulsion(model, config.repulsion_weight, config.gain,
                                       config.safety_distance)
                             ] if config.repulsion_weight > 0 else []
    return constraints, objectives
