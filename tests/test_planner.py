"""Planner: QP vs the paper's pseudo-inverse, limits, infeasibility, accuracy, drift."""

from __future__ import annotations

import copy
import math

import numpy as np
import pytest

import kdqp
from kdqp.interpolation import sample_times
from kdqp.paper import paper_request
from kdqp.qp.solve import available_backends
from tests import oracle
from tests.conftest import (
    planar_arm,
    planar_bar_request,
    single_roboturb_track,
    three_robot_request,
    yaw_quat,
)

TOL = 1e-6


def speeds(result: kdqp.PlanResult) -> np.ndarray:
    return np.hstack([np.asarray(r.qd) for r in result.robots])


def positions(result: kdqp.PlanResult) -> np.ndarray:
    return np.hstack([np.asarray(r.q) for r in result.robots])


@pytest.mark.parametrize("backend", sorted(set(available_backends()) & {"daqp", "proxqp", "osqp"}))
def test_qp_equals_pseudo_inverse_without_active_bounds(backend: str,
                                                        paper_pinv: kdqp.PlanResult) -> None:
    """No active bound, W = I: the QP speeds are eq. 26's at every step."""
    qp = kdqp.plan(paper_request(backend=backend))
    assert qp.status == "ok"
    assert np.abs(speeds(qp) - speeds(paper_pinv)).max() <= 1e-8
    assert qp.diagnostics.max_equality_residual <= 1e-9


def test_paper_example_accuracy_and_limits(paper_pinv: kdqp.PlanResult) -> None:
    d = kdqp.plan(paper_request()).diagnostics
    for value in (d.max_task_error_m, d.max_task_error_rad, d.max_closure_error_m,
                  d.max_closure_error_rad):
        assert value <= TOL
    assert d.max_joint_limit_violation == 0.0 and d.max_speed_violation == 0.0
    assert d.steps == 629 and len(d.step_status) == 629 and set(d.step_status) == {"ok"}
    assert len(d.sample_task_error_m) == 630


@pytest.mark.parametrize("setting", [{"corrector_iterations": 2}, {"sample_tolerance": 1e-10}])
def test_high_accuracy_setting_reaches_1e9(setting: dict) -> None:
    d = kdqp.plan(paper_request(**setting)).diagnostics
    assert max(d.max_task_error_m, d.max_task_error_rad, d.max_closure_error_m,
               d.max_closure_error_rad) <= 1e-9
    if "sample_tolerance" in setting:
        assert d.corrections > 0


def test_open_loop_integration_drifts_and_feedback_removes_it() -> None:
    """The paper's eq. 29 (open loop) drifts; closed-loop feedback does not."""
    open_loop = kdqp.plan(paper_request(feedback_gain=0.0, second_order=False)).diagnostics
    closed = kdqp.plan(paper_request()).diagnostics
    assert open_loop.max_task_error_m > 1e-4
    assert closed.max_task_error_m <= TOL


def test_partial_feedback_gain_stays_bounded() -> None:
    d = kdqp.plan(paper_request(feedback_gain=0.5)).diagnostics
    assert d.max_task_error_m <= 1e-5


def test_joint_limit_kept_by_qp_broken_by_pinv(paper_pinv: kdqp.PlanResult) -> None:
    """Tighten a limit the pinv trajectory crosses: the QP keeps it, the task holds."""
    q = np.asarray(paper_pinv.robots[0].q)
    joint = 2  # left robot's third joint swings widely (see the example's plot)
    swing = q[:, joint].max() - q[:, joint].min()
    assert swing > 0.2
    upper = float(q[:, joint].max() - 0.15 * swing)
    req = paper_request()
    req["robots"][0]["joints"][joint]["upper"] = upper
    for i, r in enumerate(paper_pinv.robots):
        req["robots"][i]["q0"] = np.asarray(r.q)[0].tolist()
    pinv_req = copy.deepcopy(req)
    pinv_req["solver"]["method"] = "pinv"
    broken = kdqp.plan(pinv_req)
    kept = kdqp.plan(req)
    assert broken.diagnostics.max_joint_limit_violation > 0.05 * swing
    assert kept.status == "ok"
    assert np.asarray(kept.robots[0].q)[:, joint].max() <= upper + 1e-9
    assert kept.diagnostics.max_joint_limit_violation <= 1e-9
    assert kept.diagnostics.max_task_error_m <= TOL
    assert kept.diagnostics.max_closure_error_m <= TOL
    # the bound was really active: the QP left the pseudo-inverse solution
    assert np.abs(speeds(kept) - speeds(broken)).max() > 1e-3


def planar_line_request(upper: float | None) -> dict:
    """A planar 3R arm with its tool pose fully prescribed: a non-redundant task."""
    arm = planar_arm("arm", 0.0, 0.0, 0.0)
    if upper is not None:
        arm["joints"][0]["upper"] = upper
    times = [0.0, 0.5, 1.0, 1.5, 2.0]
    poses = [{"position": [0.7, -0.2 + 0.25 * t, 0.0], "quat_xyzw": yaw_quat(0.0)} for t in times]
    return {"space": "planar", "robots": [arm],
            "task": {"kind": "track",
                     "tools": [{"robot": "arm", "trajectory": {"times": times, "poses": poses},
                                "virtual_chain": {"type": "PPR"}}]},
            "dt": 0.01, "solver": {"method": "pinv"}}


def test_infeasible_limit_reports_the_right_step() -> None:
    """A non-redundant task crossing a joint limit: infeasible exactly where the position
    bound of the step can no longer admit the unique solution."""
    free = kdqp.plan(planar_line_request(None)).arrays()
    assert free.status == "ok"
    q1 = free.robots[0].q[:, 0]
    assert q1[-1] > q1[0] + 0.2  # joint 1 sweeps upward
    upper = float(0.5 * (q1[0] + q1[-1]))
    h = float(free.t[1] - free.t[0])
    qd1 = free.robots[0].qd[:, 0]
    expected = next(k for k in range(q1.size - 1)
                    if qd1[k] * h > 0.95 * (upper - q1[k]) + 1e-12)
    req = planar_line_request(upper)
    req["solver"]["method"] = "qp"
    res = kdqp.plan(req)
    assert res.status == "infeasible"
    assert res.failed_step == expected
    assert "step" in res.message
    assert len(res.t) == expected + 1 and np.asarray(res.robots[0].q).shape[0] == expected + 1
    assert np.asarray(res.robots[0].q)[:, 0].max() <= upper + 1e-9
    assert res.diagnostics.step_status[-1] == "infeasible"


def test_relaxed_task_keeps_limits_and_reports_the_miss() -> None:
    upper = None
    free = kdqp.plan(planar_line_request(None)).arrays()
    q1 = free.robots[0].q[:, 0]
    upper = float(0.5 * (q1[0] + q1[-1]))
    req = planar_line_request(upper)
    req["solver"].update(method="qp", relax=True)
    res = kdqp.plan(req)
    assert res.status == "relaxed"  # an "ok" would hide a miss of centimetres
    assert "relaxed" in res.diagnostics.step_status
    miss = f"{res.diagnostics.max_task_error_m:.3g} m"
    assert res.message.startswith("relaxed at ") and miss in res.message
    assert np.asarray(res.robots[0].q)[:, 0].max() <= upper + 1e-9
    assert res.diagnostics.max_task_slack > 1e-4
    assert res.diagnostics.max_task_error_m > 1e-3  # the task was missed, and said so


def test_three_robot_carry() -> None:
    req = three_robot_request()
    req["dt"] = 0.02
    res = kdqp.plan(req)
    assert res.status == "ok"
    assert len(res.robots) == 3
    d = res.diagnostics
    assert d.max_task_error_m <= TOL and d.max_closure_error_m <= TOL
    assert d.max_closure_error_rad <= TOL


def test_planar_bar_with_free_orientation_is_redundant() -> None:
    """Two non-redundant planar arms form a redundant system once the bar may turn."""
    free = kdqp.plan(planar_bar_request(True))
    fixed = kdqp.plan(planar_bar_request(False))
    assert free.status == "ok" and fixed.status == "ok"
    for d in (free.diagnostics, fixed.diagnostics):
        assert d.max_task_error_m <= TOL and d.max_closure_error_m <= TOL
        assert d.max_closure_error_rad <= TOL
    norm_free = float((speeds(free) ** 2).sum())
    norm_fixed = float((speeds(fixed) ** 2).sum())
    assert norm_free < 0.9 * norm_fixed  # the freedom is used to lower the speed norm
    # the bar no longer follows the prescribed 0.2 rad/s turn
    arm = kdqp.compile_request(planar_bar_request(True)).system.robots[0]
    tool_end = arm.tool_in_world(np.asarray(free.robots[0].q)[-1])
    yaw_end = math.atan2(tool_end[1, 0], tool_end[0, 0])
    assert abs(yaw_end - 0.4) > 1e-3


def test_free_virtual_joint_on_a_single_redundant_robot() -> None:
    """Rz free in a track task: position tracked exactly, rotation about z left free."""
    res = kdqp.plan(single_roboturb_track(["Rz"]))
    prescribed = kdqp.plan(single_roboturb_track())
    assert res.status == "ok" and prescribed.status == "ok"
    assert res.diagnostics.max_task_error_m <= TOL
    assert res.diagnostics.max_task_error_rad <= TOL
    assert float((speeds(res) ** 2).sum()) < float((speeds(prescribed) ** 2).sum())


@pytest.mark.parametrize("chain", ["PPPS", "RPPS", "RRPS"])
def test_prescribed_chains_give_the_same_motion(chain: str) -> None:
    """With every virtual joint prescribed, the chain type changes nothing."""
    ref = kdqp.plan(single_roboturb_track(chain="3P3R"))
    other = kdqp.plan(single_roboturb_track(chain=chain))
    assert np.abs(positions(ref) - positions(other)).max() <= 1e-9


def test_weights_shift_motion_to_cheap_joints() -> None:
    """Per-joint weights: each run is cheapest in its own metric, the rail moves less."""
    req = paper_request(dt=0.05)
    heavy = copy.deepcopy(req)
    w = np.array([100.0] + [1.0] * 6 + [1.0] * 7)  # an expensive rail on the left robot
    heavy["robots"][0]["weights"] = w[:7].tolist()
    base = speeds(kdqp.plan(req))
    weighted_res = kdqp.plan(heavy)
    weighted = speeds(weighted_res)
    assert np.abs(weighted[:, 0]).sum() < np.abs(base[:, 0]).sum()
    assert (w * weighted**2).sum() < (w * base**2).sum()
    assert (base**2).sum() < (weighted**2).sum()
    assert weighted_res.diagnostics.max_task_error_m <= TOL


def test_secondary_objectives_change_the_null_space_motion_only() -> None:
    for setting in ({"joint_centering_weight": 0.5}, {"manipulability_weight": 0.5}):
        res = kdqp.plan(paper_request(dt=0.05, **setting))
        base = kdqp.plan(paper_request(dt=0.05))
        assert res.status == "ok"
        assert res.diagnostics.max_task_error_m <= TOL
        assert res.diagnostics.max_closure_error_m <= TOL
        assert np.abs(speeds(res) - speeds(base)).max() > 1e-4


def test_centering_moves_joints_toward_mid_range() -> None:
    base = kdqp.plan(paper_request(dt=0.05))
    cent = kdqp.plan(paper_request(dt=0.05, joint_centering_weight=2.0))
    def spread(r: kdqp.PlanResult) -> float:
        q = positions(r)
        return float(np.abs(q[-1]).sum())
    assert spread(cent) < spread(base)


def test_speed_limits_hold_with_qp() -> None:
    """Cap two wrist joints of each robot below the pinv peak: the QP keeps the caps."""
    base = kdqp.plan(paper_request(dt=0.02))
    req = paper_request(dt=0.02)
    caps = []
    for robot, traj in zip(req["robots"], base.robots, strict=True):
        peak = np.abs(np.asarray(traj.qd)).max(axis=0)
        for j in (5, 6):
            robot["joints"][j]["max_velocity"] = float(0.7 * peak[j])
            caps.append((robot["name"], j, 0.7 * peak[j]))
    res = kdqp.plan(req)
    assert res.status == "ok"
    assert res.diagnostics.max_speed_violation <= 1e-9
    assert res.diagnostics.max_task_error_m <= TOL
    for traj in res.robots:
        for name, j, cap in caps:
            if name == traj.name:
                assert np.abs(np.asarray(traj.qd)[:, j]).max() <= cap + 1e-9


def test_speed_limit_that_cannot_hold_stops_with_accurate_samples() -> None:
    """A rail too slow for the task: infeasible, and every returned sample still accurate."""
    base = kdqp.plan(paper_request(dt=0.02))
    req = paper_request(dt=0.02)
    for robot, traj in zip(req["robots"], base.robots, strict=True):
        robot["joints"][0]["max_velocity"] = float(0.7 * np.abs(np.asarray(traj.qd)[:, 0]).max())
    res = kdqp.plan(req)
    assert res.status == "infeasible" and res.failed_step is not None
    assert 0 < res.failed_step < 100
    assert res.diagnostics.max_task_error_m <= TOL
    assert res.diagnostics.max_speed_violation <= 1e-9


def test_last_sample_speed_is_the_trajectory_derivative() -> None:
    """The last row of qd carries the task's exact end velocity: the tool moves with it."""
    res = kdqp.plan(paper_request()).arrays()
    system = kdqp.compile_request(paper_request()).system
    robot = system.robots[0]
    twist = robot.twist_in_world(res.robots[0].q[-1], res.robots[0].qd[-1])
    expected = system.chains[0].trajectory.twists(2 * math.pi)[0]
    assert np.abs(twist - expected).max() <= 1e-6


def test_sample_times_end_exactly() -> None:
    t = sample_times(0.0, 1.0, 0.3)
    assert t[0] == 0.0 and t[-1] == 1.0 and np.allclose(np.diff(t)[:-1], 0.3)
    assert sample_times(0.0, 1.0, 0.25).size == 5


def test_numpy_kernels_plan_the_same() -> None:
    """On the numpy kernels the planner gives the same trajectory as on the C ones."""
    from kdqp import kernels

    with kernels.use("native"):
        native = kdqp.plan(paper_request(dt=0.05))
    with kernels.use("numpy"):
        fallback = kdqp.plan(paper_request(dt=0.05))
    assert np.abs(positions(native) - positions(fallback)).max() <= 1e-12


# -- the independent oracle (tests/oracle.py: kdqp.se3 kinematics, scipy splines) ----------
@pytest.mark.parametrize(("name", "request_of", "tol"), [
    ("paper carry, qp", lambda: paper_request(), TOL),
    ("paper carry, pinv", lambda: paper_request(method="pinv"), TOL),
    ("three-robot carry", three_robot_request, TOL),
    ("planar bar", lambda: planar_bar_request(False), TOL),
    ("tool track, free Rz", lambda: single_roboturb_track(["Rz"]), TOL),
    ("paper carry, 1e-10", lambda: paper_request(sample_tolerance=1e-10), 1e-9),
])
def test_returned_joints_follow_the_task_by_the_oracle(name: str, request_of, tol: float) -> None:
    """Forward kinematics of the returned q (kdqp.se3 only) meets the requested trajectory
    (scipy splines) at every sample, and q integrates the returned speeds exactly."""
    request = request_of()
    result = kdqp.plan(request)
    assert result.status == "ok", name
    dist, ang = oracle.task_errors(request, result, spin_free=name == "tool track, free Rz")
    assert dist <= tol, (name, dist)
    assert ang <= max(tol, 1e-6), (name, ang)
    assert oracle.speeds_integrate(result) <= 1e-12


def test_oracle_sees_a_wrong_trajectory() -> None:
    """The oracle is not blind: a result shifted by one sample misses the task."""
    request = paper_request()
    result = kdqp.plan(request)
    shifted = result.model_copy(deep=True)
    for r in shifted.robots:
        r.q = r.q[1:] + r.q[-1:]
    dist, _ = oracle.task_errors(request, shifted)
    assert dist > 1e-4


def test_damped_pseudo_inverse_reports_its_error_without_failing() -> None:
    """damping trades accuracy on purpose: the plan ends ok, its error in the diagnostics."""
    result = kdqp.plan(paper_request(method="pinv", damping=0.01))
    assert result.status == "ok", result.message
    d = result.diagnostics
    assert d.corrections == 0
    assert 1e-9 < d.max_task_error_m < 1e-3  # it drifts a little, and says so
    exact = kdqp.plan(paper_request(method="pinv"))
    assert exact.diagnostics.max_task_error_m < d.max_task_error_m


def test_joint_limit_errors_count_joints_like_results() -> None:
    """A q0 outside a limit names the joint as results and plots do (1-based / its name)."""
    req = planar_line_request(None)
    req["robots"][0]["joints"][2]["upper"] = 0.1
    req["robots"][0]["q0"] = [0.0, 0.0, 0.5]
    with pytest.raises(kdqp.JointLimitError) as info:
        kdqp.plan(req)
    assert info.value.field == "robots[0].q0[2]" and info.value.joint == 2
    assert "joint_3 value 0.5" in info.value.message


@pytest.mark.parametrize(("lift", "tilt"), [(2e-6, 0.0), (0.0, 1e-4)])
def test_planar_request_off_the_plane_is_refused(lift: float, tilt: float) -> None:
    """One meaning for planar requests: a waypoint off the arms' plane is refused with its
    field and offset (it used to stop at step 0 with a false 'limits' message)."""
    req = planar_line_request(None)
    pose = req["task"]["tools"][0]["trajectory"]["poses"][2]
    pose["position"][2] += lift
    if tilt:
        pose["quat_xyzw"] = [math.sin(tilt / 2), 0.0, 0.0, math.cos(tilt / 2)]
    with pytest.raises(kdqp.RequestError) as info:
        kdqp.plan(req)
    assert info.value.field == "task.tools[0].trajectory.poses[2]"
    assert "off its plane" in info.value.message


def test_planar_requests_in_the_plane_still_plan() -> None:
    assert kdqp.plan(planar_line_request(None)).status == "ok"
    assert kdqp.plan(planar_bar_request(True)).status == "ok"
