"""Shared request builders for the planner tests."""

from __future__ import annotations

import copy
import math
from typing import Any

import pytest

import kdqp
from kdqp.paper import paper_request


def planar_arm(name: str, x: float, y: float, yaw: float,
               links: tuple[float, ...] = (0.4, 0.4, 0.2)) -> dict[str, Any]:
    """A planar nR arm at (x, y) turned by ``yaw``; revolute joints about z."""
    joints, reach = [], 0.0
    for length in links:
        joints.append({"type": "revolute", "axis": [0, 0, 1], "point": [reach, 0, 0],
                       "lower": -3.0, "upper": 3.0, "max_velocity": 3.0})
        reach += length
    return {"name": name,
            "base": {"position": [x, y, 0.0],
                     "quat_xyzw": [0, 0, math.sin(yaw / 2), math.cos(yaw / 2)]},
            "joints": joints, "tool": {"position": [reach, 0, 0]}}


def yaw_quat(yaw: float) -> list[float]:
    """Quaternion [x, y, z, w] of a rotation about z."""
    return [0.0, 0.0, math.sin(yaw / 2), math.cos(yaw / 2)]


def planar_bar_request(free: bool, *, method: str = "qp", dt: float = 0.01) -> dict[str, Any]:
    """Two planar 3R arms carrying a 0.6 m bar; the bar's orientation free or prescribed."""
    times = [0.1 * i for i in range(21)]
    poses = [{"position": [1.0 + 0.05 * math.sin(t), 0.4 + 0.05 * t, 0.0],
              "quat_xyzw": yaw_quat(0.2 * t)} for t in times]
    return {
        "space": "planar",
        "robots": [planar_arm("a", 0.0, 0.0, 0.0), planar_arm("b", 1.85, 0.0, math.pi)],
        "task": {"kind": "carry",
                 "trajectory": {"times": times, "poses": poses},
                 "grasps": [{"robot": "a", "tool_in_object": {"position": [-0.3, 0, 0]}},
                            {"robot": "b", "tool_in_object": {"position": [0.3, 0, 0],
                                                              "quat_xyzw": yaw_quat(math.pi)}}],
                 "virtual_chain": {"type": "PPR", "free": ["Rz"] if free else []}},
        "dt": dt,
        "solver": {"method": method},
    }


def single_roboturb_track(free: list[str] | None = None, chain: str = "3P3R",
                          duration: float = 2.0) -> dict[str, Any]:
    """One Roboturb's tool following a short line with a slow turn about its z axis."""
    req = paper_request()
    robot = req["robots"][0]
    times = [duration * i / 10 for i in range(11)]
    poses = [{"position": [0.8 + 0.05 * t, -0.3 + 0.03 * t, -0.05],
              "quat_xyzw": yaw_quat(0.1 * t)} for t in times]
    return {"robots": [robot],
            "task": {"kind": "track",
                     "tools": [{"robot": robot["name"],
                                "trajectory": {"times": times, "poses": poses},
                                "virtual_chain": {"type": chain, "free": free or []}}]},
            "dt": 0.01, "solver": {"method": "qp"}}


def three_robot_request() -> dict[str, Any]:
    """The paper's carry with a third Roboturb on the far side, gripping along +y."""
    req = paper_request()
    third = copy.deepcopy(req["robots"][0])
    third["name"] = "third"
    third["base"] = {"position": [1.0, 0.35, 0.0], "quat_xyzw": yaw_quat(-math.pi / 2)}
    req["robots"].append(third)
    req["task"]["grasps"].append({"robot": "third", "tool_in_object": {
        "position": [0.0, 0.2, 0.0], "quat_xyzw": yaw_quat(-math.pi / 2)}})
    return req


def step_context(robots: list[Any], q: Any, dt: float = 0.01, extra: int = 0) -> Any:
    """A :class:`kdqp.qp.problem.StepContext` for robots at concatenated joint values ``q``."""
    from kdqp.robot import RobotGroup
    from kdqp.terms import StepContext

    group = RobotGroup(robots)
    tools, screws, bodies = group.kinematics(q)
    return StepContext(robots, q, screws, tools, dt, q.size + extra, group.slices, 0, bodies)


@pytest.fixture(scope="session")
def paper_pinv() -> kdqp.PlanResult:
    """The paper's example solved by the pseudo-inverse (eq. 26)."""
    return kdqp.plan(paper_request(method="pinv")).arrays()


@pytest.fixture()
def paper() -> dict[str, Any]:
    """A fresh copy of the paper's request."""
    return copy.deepcopy(paper_request())


def add_cost(term: Any, context: Any, p: Any, c: Any) -> None:
    """Add an objective term's :class:`kdqp.terms.Cost` to ``p`` and ``c`` in place."""
    cost = term.cost(context)
    p += cost.P
    c += cost.c


def scene_of(request: Any) -> tuple[Any, Any, Any]:
    """``(scene, system, collision settings)`` of a request, for
    :func:`kdqp.collision.build_model` and :func:`kdqp.collision.collision_terms`."""
    problem = kdqp.compile_request(request)
    return problem.scene, problem.system, problem.collision
