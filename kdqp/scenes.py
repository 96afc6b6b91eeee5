"""Demo scenes for tests, the example and the benchmark: the paper's two Roboturbs with a
collision capsule on every moving link (7 per arm), plus obstacles.
"""

from __future__ import annotations

import math
from typing import Any

from kdqp.paper import paper_request

#: Quaternion turning a shape's z axis onto x (π/2 about y), ``[x, y, z, w]``.
Z_TO_X = [0.0, math.sin(math.pi / 4), 0.0, math.cos(math.pi / 4)]

#: A pillar that the paper's pseudo-inverse plan drives the left forearm through.
PILLAR: dict[str, Any] = {"name": "pillar", "shape": {"type": "box", "size": [0.06, 0.06, 0.6]},
                          "pose": {"position": [0.61, -0.43, 0.0]}}


def roboturb_links(radius: float = 0.04) -> list[dict[str, Any]]:
    """Capsules on the 7 moving bodies of a Roboturb (base frame, reference pose ``q = 0``).

    The arm at ``q = 0`` runs along the base x axis: joint 3 at x = 0.15 m, joint 4 at
    0.45 m, the wrist (joints 5–7) at 0.75 m, 0.089 m below.
    """
    r = radius
    return [
        {"name": "carriage", "after_joint": 0,
         "shape": {"type": "capsule", "radius": 0.05, "length": 0.1}},
        {"name": "l1", "after_joint": 1, "shape": {"type": "capsule", "radius": r, "length": 0.15},
         "pose": {"position": [0.075, 0.0, 0.0], "quat_xyzw": Z_TO_X}},
        {"name": "l2", "after_joint": 2, "shape": {"type": "capsule", "radius": r, "length": 0.3},
         "pose": {"position": [0.3, 0.0, 0.0], "quat_xyzw": Z_TO_X}},
        {"name": "l3", "after_joint": 3,
         "shape": {"type": "capsule", "radius": r, "length": 0.089},
         "pose": {"position": [0.45, 0.0, -0.0445]}},
        {"name": "l4", "after_joint": 4, "shape": {"type": "capsule", "radius": r, "length": 0.3},
         "pose": {"position": [0.6, 0.0, -0.089], "quat_xyzw": Z_TO_X}},
        {"name": "l5", "after_joint": 5,
         "shape": {"type": "capsule", "radius": 0.035, "length": 0.04},
         "pose": {"position": [0.75, 0.0, -0.089], "quat_xyzw": Z_TO_X}},
        {"name": "l6", "after_joint": 6,
         "shape": {"type": "capsule", "radius": 0.03, "length": 0.04},
         "pose": {"position": [0.75, 0.0, -0.109]}},
    ]


def scene_request(method: str = "qp", obstacles: list[dict[str, Any]] | None = None,
                  **solver: Any) -> dict[str, Any]:
    """The paper's request with capsules on every link and the given obstacles."""
    req = paper_request(method=method, **solver)
    for robot in req["robots"]:
        robot["links"] = roboturb_links()
    req["obstacles"] = [PILLAR] if obstacles is None else obstacles
    return req


def bench_obstacles() -> list[dict[str, Any]]:
    """Five obstacles around the arms: the pillar, a table under the part, a wall behind
    the carriages, a sphere and a post."""
    return [
        PILLAR,
        {"name": "table", "shape": {"type": "box", "size": [0.5, 0.3, 0.04]},
         "pose": {"position": [1.0, -0.25, -0.27]}},
        {"name": "wall", "shape": {"type": "box", "size": [2.0, 0.05, 0.6]},
         "pose": {"position": [1.0, -1.0, 0.0]}},
        {"name": "ball", "shape": {"type": "sphere", "radius": 0.05},
         "pose": {"position": [1.38, -0.45, 0.12]}},
        {"name": "post", "shape": {"type": "capsule", "radius": 0.03, "length": 0.5},
         "pose": {"position": [1.0, -0.62, 0.0]}},
    ]
