"""The seed paper's example as a request: two Roboturbs carrying one part.

The part's reference point follows the paper's sine (eq. 16)::

    s(t) = [1 − 0.1 sin t, −0.3 + 0.01 t, −0.05],   t ∈ [0, 2π]

with constant orientation, sampled as waypoints every ≈0.1 s (cubic interpolation
reproduces the sine to ≈3e-8 m). Placement (kdqp's choice; the paper gives none):

* ``left`` (Robot 1 of the paper) stands at ``(0.35, −0.3, 0)`` facing +x and grips the
  part's left corner, 0.2 m from the reference point along −x;
* ``right`` (Robot 2) stands at ``(1.65, −0.3, 0)`` turned by π about z, facing −x, and
  grips the right corner, 0.2 m along +x, its tool turned by π about z.

Both tools start ≈0.45 m in front of their bases with the arms bent, away from
singularities and limits; the rails take up the slow drift along y.
"""

from __future__ import annotations

import math
from typing import Any

from kdqp.models.roboturb import roboturb
from kdqp.schemas import Pose

TURN_Z = [0.0, 0.0, 1.0, 0.0]  # π about z, [x, y, z, w]


def paper_trajectory(t: float) -> list[float]:
    """The paper's eq. 16 [m] at time ``t`` [s]."""
    return [1.0 - 0.1 * math.sin(t), -0.3 + 0.01 * t, -0.05]


def paper_request(*, method: str = "qp", backend: str = "daqp", dt: float = 0.01,
                  waypoints: int = 64, **solver: Any) -> dict[str, Any]:
    """The paper's dual-Roboturb carrying request as a JSON-compatible dict.

    Args:
        method: ``"qp"`` or ``"pinv"``.
        backend: QP backend.
        dt: Step [s].
        waypoints: Number of trajectory waypoints over ``[0, 2π]``.
        **solver: Further solver settings.
    """
    times = [2.0 * math.pi * i / (waypoints - 1) for i in range(waypoints)]
    left = roboturb("left", Pose(position=[0.35, -0.3, 0.0]))
    right = roboturb("right", Pose(position=[1.65, -0.3, 0.0], quat_xyzw=TURN_Z))
    return {
        "robots": [left.model_dump(exclude_defaults=True) | {"name": "left"},
                   right.model_dump(exclude_defaults=True) | {"name": "right"}],
        "task": {
            "kind": "carry",
            "trajectory": {"times": times,
                           "poses": [{"position": paper_trajectory(t),
                                      "quat_xyzw": [0.0, 0.0, 0.0, 1.0]} for t in times]},
            "grasps": [
                {"robot": "left", "tool_in_object": {"position": [-0.2, 0.0, 0.0],
                                                     "quat_xyzw": [0.0, 0.0, 0.0, 1.0]}},
                {"robot": "right", "tool_in_object": {"position": [0.2, 0.0, 0.0],
                                                      "quat_xyzw": TURN_Z}},
            ],
            "virtual_chain": {"type": "3P3R", "free": []},
        },
        "dt": dt,
        "solver": {"method": method, "backend": backend, **solver},
    }
