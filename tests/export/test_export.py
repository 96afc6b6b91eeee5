"""kdqp.export: sample semantics, the JointTrajectory and CSV shapes, errors."""

from __future__ import annotations

import csv
import io
from typing import Any

import numpy as np
import pytest

import kdqp
from kdqp import export
from kdqp.errors import RequestError
from kdqp.paper import paper_request
from kdqp.schemas import PlanResult, RobotTrajectory

H = 0.01
#: Switch times [s] of the trapezoidal speed profile (accelerate, cruise, brake), on samples.
T1, T2, T3 = 0.3, 0.7, 1.0
ACCEL = np.array([2.0, -5.0])  # [rad/s²] per joint


def trapezoid(t: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Position, velocity and acceleration (len(t) × 2) of a rest-to-rest trapezoid."""
    t = np.asarray(t)[:, None]
    v_top = ACCEL * T1
    acc = np.where(t < T1, ACCEL, np.where(t < T2, 0.0, -ACCEL))
    vel = np.where(t < T1, ACCEL * t, np.where(t < T2, v_top, v_top - ACCEL * (t - T2)))
    pos = np.where(t < T1, 0.5 * ACCEL * t**2,
                   np.where(t < T2, 0.5 * v_top * T1 + v_top * (t - T1),
                            0.5 * v_top * T1 + v_top * (T2 - T1)
                            + v_top * (t - T2) - 0.5 * ACCEL * (t - T2) ** 2))
    return pos, vel, acc


def result_of(t: np.ndarray, q: np.ndarray, name: str = "arm") -> PlanResult:
    """A plan result whose held speeds are the exact step means of ``q``."""
    qd = np.vstack([np.diff(q, axis=0) / np.diff(t)[:, None], np.zeros(q.shape[1])])
    return PlanResult(status="ok", t=t.tolist(),
                      robots=[RobotTrajectory(name=name, q=q.tolist(), qd=qd.tolist())])


@pytest.fixture(scope="module")
def trap() -> tuple[np.ndarray, PlanResult]:
    t = np.round(np.arange(0.0, T3 + H / 2, H), 12)
    return t, result_of(t, trapezoid(t)[0])


def test_samples_lie_on_the_motion_away_from_switches(trap: tuple[np.ndarray,
                                                                   PlanResult]) -> None:
    t, result = trap
    s = export.robot_samples(result)
    _, vel, acc = trapezoid(t)
    switch = np.isin(np.round(t / H).astype(int), [round(T1 / H), round(T2 / H)])
    assert np.abs(s.velocities[~switch] - vel[~switch]).max() < 1e-12
    assert np.abs(s.accelerations[~switch] - acc[~switch]).max() < 1e-9
    assert np.abs(s.velocities[0]).max() < 1e-12 and np.abs(s.velocities[-1]).max() < 1e-12
    # at a switch from α to β: the mean acceleration, velocity off by h (β − α) / 4
    k = round(T1 / H)
    assert np.allclose(s.accelerations[k], ACCEL / 2, atol=1e-9)
    assert np.allclose(s.velocities[k], ACCEL * T1 - H * ACCEL / 4, atol=1e-12)


@pytest.mark.parametrize("accelerations", [True, False], ids=["quintic", "cubic"])
def test_interpolation_reproduces_constant_acceleration_stretches(
        trap: tuple[np.ndarray, PlanResult], accelerations: bool) -> None:
    _, result = trap
    points = export.to_joint_trajectory(result)["points"]
    if not accelerations:
        points = [{**p, "accelerations": []} for p in points]
    # inside the first and last stretch, away from the switch samples' neighbours
    dense = np.concatenate([np.linspace(0.0, T1 - 2 * H, 200),
                            np.linspace(T2 + 2 * H, T3, 200)])
    q, qd, qdd = export.interpolate(points, dense)
    pos, vel, acc = trapezoid(dense)
    assert np.abs(q - pos).max() < 1e-12
    assert np.abs(qd - vel).max() < 1e-10
    assert np.abs(qdd - acc).max() < 1e-7


def test_entering_a_speed_limit_passes_it_by_the_documented_amount(
        trap: tuple[np.ndarray, PlanResult]) -> None:
    """Held speeds rising by Δ into the cruise speed: the cubic passes it by Δ/6."""
    _, result = trap
    cruise = np.abs(ACCEL) * T1
    limits = export.JointLimits(np.full(2, -10.0), np.full(2, 10.0), cruise, np.abs(ACCEL))
    points = export.to_joint_trajectory(result)["points"]
    cubic = export.check_limits([{**p, "accelerations": []} for p in points], limits,
                                per_step=600)
    last_rise = np.abs(ACCEL) * H / 2  # the step straddling T1 on the continuous motion
    assert cubic.velocity == pytest.approx(float(np.max(last_rise / 6 / cruise)), rel=1e-4)
    quintic = export.check_limits(points, limits, per_step=600)
    assert 0.0 < quintic.velocity <= float(np.max(7 / 16 * last_rise / cruise))
    assert cubic.position == quintic.position == 0.0


def test_ends_limited_between_rest_and_the_held_speed() -> None:
    """A start at speed that slows down: v_0 is the held speed, never above it."""
    t = np.arange(4) * 0.1
    u = np.array([[1.0], [0.5], [0.25]])
    q = np.vstack([[0.0], np.cumsum(0.1 * u, axis=0)])
    v, a = export.sample_derivatives(t, np.vstack([u, [[0.0]]]))
    assert v[0, 0] == 1.0 and a[0, 0] == 0.0
    assert v[1, 0] == pytest.approx(0.75) and a[1, 0] == pytest.approx(-5.0)
    assert v[-1, 0] == pytest.approx(0.125) and a[-1, 0] == pytest.approx(-2.5)
    assert q.shape == (4, 1)


def test_nonuniform_grid_is_exact_on_a_parabola() -> None:
    t = np.array([0.0, 0.02, 0.04, 0.05, 0.0532])  # kdqp's short last step
    q = (0.5 * 3.0 * (t + 0.1) ** 2)[:, None]
    s = export.robot_samples(result_of(t, q))
    assert np.abs(s.velocities[:-1, 0] - 3.0 * (t[:-1] + 0.1)).max() < 1e-12
    assert np.abs(s.accelerations[:-1, 0] - 3.0).max() < 1e-9
    # an end still accelerating keeps the last held speed (never more than the plan held)
    held = (q[-1, 0] - q[-2, 0]) / (t[-1] - t[-2])
    assert s.velocities[-1, 0] == pytest.approx(held, abs=1e-12)
    assert s.accelerations[-1, 0] == pytest.approx(0.0, abs=1e-9)


def test_joint_trajectory_shape(capped: tuple[dict[str, Any], PlanResult]) -> None:
    _, result = capped
    res = result.arrays()
    doc = export.to_joint_trajectory(result, "right")
    assert set(doc) == {"header", "joint_names", "points"}
    assert doc["header"] == {"stamp": {"sec": 0, "nanosec": 0}, "frame_id": ""}
    n = res.robots[1].q.shape[1]
    assert len(doc["joint_names"]) == n and len(set(doc["joint_names"])) == n
    assert len(doc["points"]) == len(res.t)
    p = doc["points"][7]
    assert set(p) == {"positions", "velocities", "accelerations", "effort", "time_from_start"}
    assert p["positions"] == res.robots[1].q[7].tolist()
    ns = [q["time_from_start"]["sec"] * 10**9 + q["time_from_start"]["nanosec"]
          for q in doc["points"]]
    assert ns[0] == 0 and ns[7] == 140_000_000 and all(np.diff(ns) > 0)
    assert ns[-1] == round(float(res.t[-1]) * 1e9)
    both = export.to_joint_trajectories(result)
    assert list(both) == ["left", "right"] and both["right"] == doc


def test_duration_carries_nanoseconds() -> None:
    assert export.duration(0.02) == {"sec": 0, "nanosec": 20_000_000}
    assert export.duration(1.9999999999) == {"sec": 2, "nanosec": 0}
    assert export.duration(6.283185307) == {"sec": 6, "nanosec": 283_185_307}


def test_csv_header_and_rows(capped: tuple[dict[str, Any], PlanResult]) -> None:
    _, result = capped
    res = result.arrays()
    text = export.to_csv(result, "left")
    rows = list(csv.reader(io.StringIO(text)))
    names = export.robot_samples(result, "left").joint_names
    assert rows[0] == ["t", *[f"{n}.q" for n in names], *[f"{n}.qd" for n in names],
                       *[f"{n}.qdd" for n in names]]
    table = np.array(rows[1:], dtype=float)
    s = export.robot_samples(result, "left")
    n = len(names)
    assert table.shape == (len(res.t), 1 + 3 * n)
    assert np.array_equal(table[:, 0], res.t)  # shortest round-trip text: exact
    assert np.array_equal(table[:, 1:1 + n], res.robots[0].q)
    assert np.array_equal(table[:, 1 + n:1 + 2 * n], s.velocities)
    assert np.array_equal(table[:, 1 + 2 * n:], s.accelerations)


def test_robot_choice_errors(capped: tuple[dict[str, Any], PlanResult]) -> None:
    _, result = capped
    with pytest.raises(RequestError, match="2 robots") as info:
        export.to_csv(result)
    assert info.value.field == "robot"
    with pytest.raises(RequestError, match="unknown robot 'nope'") as info:
        export.to_joint_trajectory(result, "nope")
    assert info.value.field == "robot"
    with pytest.raises(RequestError, match="outside"):
        export.to_joint_trajectory(result, 5)
    assert export.to_joint_trajectory(result, 1) == export.to_joint_trajectory(result, "right")


def test_joint_names_from_the_result() -> None:
    t = np.arange(3) * 0.1
    traj = RobotTrajectory.model_construct(name="arm", q=np.zeros((3, 2)), qd=np.zeros((3, 2)),
                                           joint_names=["shoulder", "elbow"])
    result = PlanResult.model_construct(status="ok", t=t, robots=[traj])
    assert export.to_joint_trajectory(result)["joint_names"] == ["shoulder", "elbow"]
    bare = result_of(t, np.zeros((3, 2)))
    assert export.to_joint_trajectory(bare)["joint_names"] == ["joint_1", "joint_2"]


def test_topic_names_are_valid_ros_names() -> None:
    assert export.topic_name("left") == "/left/joint_trajectory"
    assert export.topic_name("arm-1 b") == "/arm_1_b/joint_trajectory"
    assert export.topic_name("2nd") == "/_2nd/joint_trajectory"


def test_infeasible_plan_exports_its_partial_trajectory() -> None:
    """tests/test_planner.py's rail too slow for the task: the samples up to the failed step."""
    base = kdqp.plan(paper_request(dt=0.02))
    req = paper_request(dt=0.02)
    for robot, traj in zip(req["robots"], base.robots, strict=True):
        robot["joints"][0]["max_velocity"] = float(0.7 * np.abs(np.asarray(traj.qd)[:, 0]).max())
    result = kdqp.plan(req)
    assert result.status == "infeasible"
    doc = export.to_joint_trajectory(result, "left")
    assert len(doc["points"]) == len(result.t) == result.failed_step + 1
    cap = req["robots"][0]["joints"][0]["max_velocity"]
    assert max(abs(p["velocities"][0]) for p in doc["points"]) <= cap * (1 + 1e-12)
    assert all(np.isfinite(p["accelerations"]).all() for p in doc["points"])


def test_plan_result_method_delegates(capped: tuple[dict[str, Any], PlanResult]) -> None:
    _, result = capped
    assert result.to_joint_trajectory("left") == export.to_joint_trajectory(result, "left")
    assert result.arrays().to_joint_trajectory(1) == export.to_joint_trajectory(result, 1)
