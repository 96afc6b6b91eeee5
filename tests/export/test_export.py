"""kdqp.export: sample semantics, the JointTrajectory and CSV shapes, errors."""

from __future__ import annotations

import csv
import io
from typing import Any

import numpy as np
import pytest
from scipy.interpolate import CubicSpline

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


def result_of(t: np.ndarray, q: np.ndarray, name: str = "arm", *,
              moving: bool = False) -> PlanResult:
    """A plan result whose held speeds are the exact step means of ``q``, with the
    diagnostics' ``qdd``: from rest and to rest, or (``moving``) a moving start and end."""
    qd = np.vstack([np.diff(q, axis=0) / np.diff(t)[:, None], np.zeros(q.shape[1])])
    if moving:
        qd[-1] = qd[-2]
    qdd = np.zeros_like(q)
    spacing = np.concatenate([[0.5 * (t[1] - t[0])], 0.5 * (t[2:] - t[:-2]),
                              [0.5 * (t[-1] - t[-2])]])
    qdd[1:] = (qd[1:] - qd[:-1]) / spacing[1:, None]
    if not moving:
        qdd[0] = qd[0] / spacing[0]
    return PlanResult(status="ok", t=t.tolist(), robots=[RobotTrajectory(
        name=name, q=q.tolist(), qd=qd.tolist(), qdd=qdd.tolist())])


@pytest.fixture(scope="module")
def trap() -> tuple[np.ndarray, PlanResult]:
    t = np.round(np.arange(0.0, T3 + H / 2, H), 12)
    return t, result_of(t, trapezoid(t)[0])


def cubic_motion(t: np.ndarray) -> np.ndarray:
    """A cubic in time per joint (len(t) × 2)."""
    t = np.asarray(t)[:, None]
    return 0.3 + 0.5 * t - 1.2 * t**2 + np.array([0.8, -2.0]) * t**3


def test_samples_are_the_c2_spline_through_the_positions() -> None:
    """Velocities and accelerations are scipy's not-a-knot spline's: exact on a cubic, also
    over kdqp's short last step."""
    t = np.array([0.0, 0.02, 0.04, 0.06, 0.08, 0.0832])
    q = cubic_motion(t)
    s = export.robot_samples(result_of(t, q, moving=True))
    exact_v = 0.5 - 2.4 * t[:, None] + 3 * np.array([0.8, -2.0]) * t[:, None] ** 2
    exact_a = -2.4 + 6 * np.array([0.8, -2.0]) * t[:, None]
    assert np.abs(s.velocities - exact_v).max() < 1e-9
    assert np.abs(s.accelerations - exact_a).max() < 1e-6


@pytest.mark.parametrize("moving", [True, False], ids=["moving", "at_rest"])
def test_cubic_and_quintic_interpolants_run_the_same_spline(moving: bool) -> None:
    t = np.round(np.arange(0.0, 0.5 + H / 2, H), 12)
    q = np.column_stack([np.sin(3 * t) ** 2, 1 - np.cos(2 * t)])
    result = result_of(t, q, moving=moving)
    points = export.to_joint_trajectory(result)["points"]
    dense = np.linspace(0.0, float(t[-1]), 997)
    quintic = export.interpolate(points, dense)
    cubic = export.interpolate([{**p, "accelerations": []} for p in points], dense)
    ends = ("not-a-knot", "not-a-knot") if moving else ((1, np.zeros(2)), (1, np.zeros(2)))
    spline = CubicSpline(t, q, axis=0, bc_type=ends)
    for nu in range(3):
        assert np.abs(quintic[nu] - spline(dense, nu)).max() < 1e-7 * 10**nu
        assert np.abs(cubic[nu] - spline(dense, nu)).max() < 1e-7 * 10**nu


def test_rest_ends_export_zero_velocity() -> None:
    """A plan from rest (its qdd[0] = qd[0] / (h_0/2)) to rest (end speed 0) exports
    v = 0 at both ends; a moving start keeps its spline speed."""
    t = np.round(np.arange(0.0, 0.3 + H / 2, H), 12)
    q = (0.5 * 4.0 * t**2 * (0.3 - t) ** 2)[:, None]
    rest = export.robot_samples(result_of(t, q))
    assert rest.velocities[0, 0] == 0.0 and rest.velocities[-1, 0] == 0.0
    moving = export.robot_samples(result_of(t, q + 0.1 * t[:, None], moving=True))
    assert moving.velocities[0, 0] == pytest.approx(0.1, abs=1e-4)


def test_a_bang_bang_switch_between_samples_cannot_be_interpolated_within(
        trap: tuple[np.ndarray, PlanResult]) -> None:
    """Positions of a trapezoid switching from +α to −α between two samples: no motion
    through them keeps |q̈| ≤ α, and the exported spline rings past it (why the timing modes
    plan along a smooth timing)."""
    _, result = trap
    limits = export.JointLimits(np.full(2, -10.0), np.full(2, 10.0), np.full(2, 10.0),
                                np.abs(ACCEL))
    excess = export.check_limits(export.to_joint_trajectory(result)["points"], limits)
    assert excess.acceleration > 0.1
    assert excess.position == 0.0 and excess.velocity == 0.0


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
    assert np.array_equal(table[:, 0], s.t)  # shortest round-trip text: exact
    assert np.abs(s.t - res.t).max() <= 5e-10  # the times rounded to the nanosecond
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


def _passed_by(samples: export.RobotSamples) -> export.JointLimits:
    """Limits below the samples' own peaks (0.8 of them on the first joint, lower on each
    next one; position ranges about their middles), so that the samples' interpolation
    runs past every kind of them, by most on the last joint."""
    q, v, a = samples.positions, samples.velocities, samples.accelerations
    share = 0.8 - 0.05 * np.arange(q.shape[1])
    middle, half = 0.5 * (q.max(axis=0) + q.min(axis=0)), 0.5 * np.ptp(q, axis=0)
    jerk = np.abs(np.diff(a, axis=0) / np.diff(samples.t)[:, None]).max(axis=0)
    return export.JointLimits(middle - share * half, middle + share * half,
                              share * np.abs(v).max(axis=0), share * np.abs(a).max(axis=0),
                              share * jerk)


@pytest.mark.parametrize("mode", ["given", "optimal"])
def test_the_closed_form_excess_is_the_measured_one(mode: str) -> None:
    """``spline_excess`` (the timing loop's check) gives ``check_limits``' figures (dense
    evaluation plus the interpolants' roots) on real exports, with limits narrowed so that
    every figure is positive."""
    req = paper_request()
    req["task"]["timing"] = mode
    for robot in req["robots"]:
        for joint in robot["joints"]:
            joint["max_acceleration"] = 2.0
    result = kdqp.plan(req)
    for i in range(len(result.robots)):
        samples = export.robot_samples(result, i)
        limits = _passed_by(samples)
        closed = export.spline_excess(samples.t, samples.positions, samples.velocities, limits)
        measured = export.check_limits(export.to_joint_trajectory(result, i)["points"], limits)
        for kind in ("position", "velocity", "acceleration", "jerk"):
            ours, theirs = getattr(closed, kind), getattr(measured, kind)
            assert theirs > 0.0, kind
            assert ours == pytest.approx(theirs, rel=1e-9, abs=1e-12), kind
            assert closed.worst[kind][0] == measured.worst[kind][0]
