"""A kdqp plan's export, interpolated like a ROS controller, keeps the plan's limits (up to
the documented deviation where the acceleration changes)."""

from __future__ import annotations

from typing import Any

import numpy as np
import pytest

import kdqp
from kdqp import export
from kdqp.compile import compile_request
from kdqp.paper import paper_request
from kdqp.schemas import PlanResult

#: Largest deviation of the interpolated speed from the line between two samples' speeds,
#: per unit of h·|a_k − a_{k+1}| (kdqp.export's docstring).
SPEED_C = {"cubic": 3 / 8, "quintic": 7 / 16}
#: Largest excess of the interpolated acceleration over max(|a_k|, |a_{k+1}|), per unit of
#: |a_k − a_{k+1}|.
ACCEL_C = {"cubic": 1.0, "quintic": 1.27}


def _points(doc: dict[str, Any], kind: str) -> list[dict[str, Any]]:
    return doc["points"] if kind == "quintic" else [
        {**p, "accelerations": []} for p in doc["points"]]


@pytest.mark.parametrize("kind", ["quintic", "cubic"])
def test_interpolated_export_keeps_position_and_speed_limits(
        capped: tuple[dict[str, Any], PlanResult], kind: str) -> None:
    req, result = capped
    robots = compile_request(req).system.robots
    for i, robot in enumerate(robots):
        limits = export.JointLimits.of(robot)
        samples = export.robot_samples(result, i)
        held = np.asarray(result.robots[i].qd)
        assert np.all(np.abs(held) <= limits.max_velocity + 1e-12)  # the plan keeps them
        assert np.all(np.abs(samples.velocities) <= limits.max_velocity * (1 + 1e-12))
        excess = export.check_limits(_points(export.to_joint_trajectory(result, i), kind),
                                     limits)
        assert excess.position == 0.0
        h = np.diff(samples.t)[:, None]
        jump = np.abs(np.diff(samples.accelerations, axis=0))
        bound = float(np.max(SPEED_C[kind] * h * jump / limits.max_velocity))
        assert 0.0 < excess.velocity <= bound + 1e-12  # a cap binds: a small excess
        assert excess.velocity < 0.01


@pytest.mark.parametrize("kind", ["quintic", "cubic"])
def test_interpolated_acceleration_stays_within_the_jump_bound(
        capped: tuple[dict[str, Any], PlanResult], kind: str) -> None:
    """With the samples' own peak accelerations as limits, the interpolation passes them by
    at most the documented share of the largest change of acceleration."""
    req, result = capped
    robot = compile_request(req).system.robots[0]
    samples = export.robot_samples(result, 0)
    peak = np.abs(samples.accelerations).max(axis=0)
    base = export.JointLimits.of(robot)
    limits = export.JointLimits(base.lower, base.upper, base.max_velocity, peak)
    excess = export.check_limits(_points(export.to_joint_trajectory(result, 0), kind), limits)
    jump = np.abs(np.diff(samples.accelerations, axis=0)).max(axis=0)
    assert excess.acceleration <= float(np.max(ACCEL_C[kind] * jump / peak)) + 1e-9
    joint, when = excess.worst["acceleration"]
    assert 0 <= joint < len(peak) and samples.t[0] <= when <= samples.t[-1]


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
    assert excess.acceleration == 0.0


@pytest.fixture(scope="module")
def optimal() -> tuple[dict[str, Any], PlanResult]:
    """The paper's carry in time-optimal timing (TOPP-RA) under 2 rad/s² on every joint:
    at rest at both ends, accelerations switching between ± the limit."""
    req = paper_request()
    req["task"]["timing"] = "optimal"
    for robot in req["robots"]:
        for joint in robot["joints"]:
            joint["max_acceleration"] = 2.0
    result = kdqp.plan(req)
    assert result.status == "ok", result.message
    return req, result


def test_velocities_follow_the_results_accelerations(
        capped: tuple[dict[str, Any], PlanResult],
        optimal: tuple[dict[str, Any], PlanResult]) -> None:
    for (_, result), at_rest in ((capped, False), (optimal, True)):
        for i, traj in enumerate(result.robots):
            s = export.robot_samples(result, i)
            qd, qdd = np.asarray(traj.qd), np.asarray(traj.qdd)
            h = np.diff(s.t)[:, None]
            assert np.array_equal(s.accelerations, qdd)
            assert np.allclose(s.velocities[:-1], qd[:-1] - 0.5 * h * qdd[:-1], atol=1e-14)
            assert np.allclose(s.velocities[-1], qd[-1], atol=1e-12)  # the end's exact speed
            centred = (qd[:-2] + qd[1:-1]) / 2  # interior, on the uniform part of the grid
            assert np.allclose(s.velocities[1:-2], centred[:-1], atol=1e-12)
            if at_rest:
                assert np.abs(s.velocities[0]).max() < 1e-12
                assert np.abs(s.velocities[-1]).max() < 1e-6
            else:
                assert np.allclose(s.velocities[0], qd[0], atol=1e-14)


@pytest.mark.parametrize("kind", ["quintic", "cubic"])
def test_time_optimal_accelerations_under_interpolation(
        optimal: tuple[dict[str, Any], PlanResult], kind: str) -> None:
    """Bang-bang accelerations: the samples keep the limit, a controller's interpolation
    passes it by up to the documented share of the jumps (nearly the limit itself)."""
    req, result = optimal
    for i, robot in enumerate(compile_request(req).system.robots):
        limits = export.JointLimits.of(robot)
        samples = export.robot_samples(result, i)
        assert np.all(np.abs(samples.accelerations) <= limits.max_acceleration * (1 + 1e-9))
        excess = export.check_limits(_points(export.to_joint_trajectory(result, i), kind),
                                     limits)
        jump = np.abs(np.diff(samples.accelerations, axis=0)).max(axis=0)
        assert excess.acceleration <= float(np.max(ACCEL_C[kind] * jump
                                                   / limits.max_acceleration)) + 1e-9
        assert excess.position == 0.0 and excess.velocity == 0.0
