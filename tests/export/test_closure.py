"""Between the samples, the two arms' motions interpolated by a controller keep the grasp
(the loop closure) to the order of the planner's 1e-6 m promise at the samples (an
interpolation error of order h²: 9e-7 m at dt = 0.02 s, 1.4e-7 m at dt = 0.01 s)."""

from __future__ import annotations

from typing import Any

import numpy as np
import pytest

from kdqp import export
from kdqp.compile import compile_request
from kdqp.schemas import PlanResult


@pytest.mark.parametrize("kind", ["quintic", "cubic"])
def test_grasp_holds_between_samples(capped: tuple[dict[str, Any], PlanResult],
                                     kind: str) -> None:
    req, result = capped
    robots = compile_request(req).system.robots
    t = np.asarray(result.t)
    s = np.array([0.2, 0.4, 0.5, 0.6, 0.8])
    dense = (t[:-1, None] + np.diff(t)[:, None] * s[None, :]).reshape(-1) - t[0]
    tools = []
    for i, robot in enumerate(robots):
        points = export.to_joint_trajectory(result, i)["points"]
        if kind == "cubic":
            points = [{**p, "accelerations": []} for p in points]
        q, _, _ = export.interpolate(points, dense)
        tools.append(np.stack([robot.tool_in_world(x) for x in q]))
    relative = np.linalg.inv(tools[0]) @ tools[1]  # the right tool seen from the left one
    grasp = np.linalg.inv(robots[0].tool_in_world(np.asarray(result.robots[0].q[0]))) @ \
        robots[1].tool_in_world(np.asarray(result.robots[1].q[0]))
    drift = np.linalg.norm(relative[:, :3, 3] - grasp[:3, 3], axis=1)
    turn = np.linalg.norm(relative[:, :3, :3] - grasp[:3, :3], axis=(1, 2))
    assert drift.max() < 2e-6 and turn.max() < 1e-6
    assert drift.max() > 1e-9  # the interpolation is not the planner's own samples
