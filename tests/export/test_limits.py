"""A kdqp plan's export, interpolated like a ROS controller (cubic Hermite on positions and
velocities, quintic with accelerations), keeps every limit of the plan, in every timing mode;
checked by the independent oracle (tests/oracle.py: its own Hermite polynomials, densely and
at their analytic extrema)."""

from __future__ import annotations

import copy
import sys
from pathlib import Path
from typing import Any

import numpy as np
import pytest

import kdqp
from kdqp import export, timing
from kdqp.api import REFERENCE_WEIGHT, planner_of
from kdqp.compile import compile_request
from kdqp.diagnostics import to_result
from kdqp.objectives import PathReference
from kdqp.paper import paper_request
from kdqp.schemas import PlanResult
from kdqp.start import solve_start
from tests import oracle

sys.path.insert(0, str(Path(__file__).resolve().parents[2] / "examples"))
from dual_panda_tray import build_request

#: Relative excess allowed over a limit (both interpolants run the exported C² spline; the
#: figures differ from the spline's by rounding only).
EXCESS = 1e-9
MODES = ("given", "scaled", "optimal")


def scene(name: str, mode: str) -> dict[str, Any]:
    """The paper's Roboturb carry (2 rad/s² or m/s² on every joint) or the two-Panda tray
    (Franka's speed, acceleration and jerk limits; 1.3 s, too fast for ``given``, which
    gets 3 s)."""
    if name == "paper":
        req = paper_request()
        for r in req["robots"]:
            for j in r["joints"]:
                j["max_acceleration"] = 2.0
    else:
        req, _ = build_request(duration=3.0 if mode == "given" else 1.3, dt=0.01,
                               collision=False, waypoints=16)
    req["task"]["timing"] = mode
    return req


@pytest.fixture(scope="module")
def plans() -> dict[tuple[str, str], tuple[dict[str, Any], PlanResult]]:
    out = {}
    for name in ("paper", "tray"):
        for mode in MODES:
            req = scene(name, mode)
            result = kdqp.plan(copy.deepcopy(req))
            assert result.status == "ok", (name, mode, result.message)
            out[name, mode] = (req, result)
    return out


def worst_excess(req: dict[str, Any], result: PlanResult, quintic: bool) -> dict[str, float]:
    joints = {r["name"]: r["joints"] for r in req["robots"]}
    worst: dict[str, float] = {}
    for i, traj in enumerate(result.robots):
        points = export.to_joint_trajectory(result, i)["points"]
        for key, value in oracle.interpolation_excess(points, joints[traj.name],
                                                      quintic=quintic).items():
            worst[key] = max(worst.get(key, -1.0), value)
    return worst


@pytest.mark.parametrize("kind", ["cubic", "quintic"])
@pytest.mark.parametrize("mode", MODES)
@pytest.mark.parametrize("name", ["paper", "tray"])
def test_interpolated_export_keeps_every_limit(plans, name: str, mode: str, kind: str) -> None:
    req, result = plans[name, mode]
    excess = worst_excess(req, result, kind == "quintic")
    assert max(excess.values()) <= EXCESS, excess
    assert max(result.diagnostics.export_excess.values()) == 0.0 and result.message == ""


def test_the_limits_are_used(plans) -> None:
    """The checks above are not vacuous: the retimed plans run close to a limit."""
    for name in ("paper", "tray"):
        req, result = plans[name, "optimal"]
        assert worst_excess(req, result, True)["acceleration"] > -0.1


def bang_bang_plan(req: dict[str, Any]) -> PlanResult:
    """The plan along TOPP-RA's own (bang-bang) timing, without the smoothing: the export
    of kdqp before the smooth timing."""
    problem = compile_request(req)
    q0 = solve_start(problem)
    path = timing.path_of(problem, q0)
    timed = timing.retime(problem, timing.time_path(problem, path), None)
    follow = PathReference(path.along(timed.timing), timed.problem.times,
                           np.concatenate(problem.weights), REFERENCE_WEIGHT)
    out = planner_of(timed.problem, [follow]).run(q0)
    return to_result(timed.problem, out, timed.task_time, timed.delay)


def test_bang_bang_switches_broke_the_export_and_the_smooth_timing_keeps_it(plans) -> None:
    """Along TOPP-RA's bang-bang timing the planned positions switch between ± the
    acceleration limit from one step to the next: no interpolation through them keeps the
    limit, and the controller's passes it by about a quarter. The smooth timing keeps it."""
    req, smooth = plans["paper", "optimal"]
    bang = bang_bang_plan(copy.deepcopy(req))
    assert bang.status == "ok"
    for quintic in (False, True):
        assert worst_excess(req, bang, quintic)["acceleration"] > 0.1
        assert worst_excess(req, smooth, quintic)["acceleration"] <= EXCESS
    # and kdqp's own measure agrees with the oracle
    robot = compile_request(req).system.robots[0]
    mine = export.check_limits(export.to_joint_trajectory(bang, 0)["points"],
                               export.JointLimits.of(robot))
    theirs = oracle.interpolation_excess(export.to_joint_trajectory(bang, 0)["points"],
                                         req["robots"][0]["joints"], quintic=True)
    assert mine.acceleration == pytest.approx(theirs["acceleration"], rel=1e-6)


def test_check_limits_sees_a_breach() -> None:
    """A point set whose speed passes the limit by 50 % is reported so."""
    points = [{"positions": [0.0], "velocities": [1.5], "accelerations": [0.0], "effort": [],
               "time_from_start": export.duration(t)} for t in (0.0, 1.0)]
    points[1]["positions"] = [1.5]
    limits = export.JointLimits(np.array([-1.0]), np.array([1.0]), np.array([1.0]),
                                np.array([np.inf]))
    excess = export.check_limits(points, limits)
    assert excess.velocity == pytest.approx(0.5)
    assert excess.position == pytest.approx(0.25)  # 1.5 over 1.0, range 2
    assert excess.acceleration == 0.0 and excess.jerk == 0.0
    assert excess.ratio == pytest.approx(1.5)


def test_check_limits_finds_a_peak_between_its_evaluations() -> None:
    """A speed peak inside an interval, away from the evenly spread times, is found at
    its analytic place (the acceleration's root)."""
    points = [{"positions": [0.0], "velocities": [0.0], "accelerations": [],
               "effort": [], "time_from_start": export.duration(0.0)},
              {"positions": [1.0], "velocities": [0.0], "accelerations": [],
               "effort": [], "time_from_start": export.duration(1.0)}]
    # cubic Hermite: q = 3x² − 2x³, q̇ = 6x − 6x², peak 1.5 at x = 0.5
    limits = export.JointLimits(np.array([-5.0]), np.array([5.0]), np.array([1.0]),
                                np.array([np.inf]))
    excess = export.check_limits(points, limits, per_step=3)  # evaluations at 0, ⅓, ⅔, 1
    assert excess.velocity == pytest.approx(0.5, rel=1e-12)
    assert excess.worst["velocity"][1] == pytest.approx(0.5, rel=1e-9)
