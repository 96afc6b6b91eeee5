"""The online controller: one tick is the planner's own step, from the measured state."""

from __future__ import annotations

import copy

import numpy as np
import pytest

import kdqp
from kdqp import kernels
from kdqp.controller import Controller
from kdqp.paper import paper_request
from kdqp.se3 import exp6
from tests.conftest import planar_bar_request, single_roboturb_track


def _description() -> dict:
    req = paper_request()
    del req["task"]["trajectory"]  # a controller takes no trajectory
    return req


@pytest.fixture(scope="module")
def paper_plan() -> tuple[kdqp.PlanResult, kdqp.PlanProblem]:
    request = paper_request()
    return kdqp.plan(request).arrays(), kdqp.compile_request(request)


def _object_trajectory(problem: kdqp.PlanProblem):
    return next(c.trajectory for c in problem.system.chains if c.trajectory is not None)


def test_ticks_along_a_plan_reproduce_its_speeds(paper_plan) -> None:
    plan, problem = paper_plan
    controller = Controller(_description())
    controller.reset(at_rest=False)
    q0 = np.hstack([r.q[0] for r in plan.robots])
    run = controller.follow(_object_trajectory(problem), q0)
    planned = np.hstack([r.qd for r in plan.robots])
    assert run.t.size == plan.t.size
    assert all(t.status == "ok" for t in run.ticks)
    scale = np.abs(planned).max()
    assert np.abs(run.qd[:-1] - planned[:-1]).max() <= 1e-9 * scale


def test_a_perturbed_start_converges(paper_plan) -> None:
    """With feedback gain g the closure error shrinks by (1 − g) per tick: it halves
    within 1/g ticks."""
    plan, problem = paper_plan
    desc = _description()
    desc["solver"] = {"feedback_gain": 0.2}
    controller = Controller(desc)
    q = np.hstack([r.q[0] for r in plan.robots]) + 0.01
    traj = _object_trajectory(problem)
    pose, twist = traj.poses(0.0)[0], traj.twists(0.0)[0]
    errors = []
    for _ in range(10):
        tick = controller.step(q, pose, twist, 0.01)
        assert tick.status == "ok", tick.message
        errors.append(tick.task_error)
        q = q + 0.01 * np.concatenate(tick.qd)
        pose = exp6(0.01 * twist) @ pose
    assert errors[5] <= 0.5 * errors[0]
    assert errors[-1] < errors[0]


def test_an_unreachable_target_is_a_status_and_the_controller_goes_on(paper_plan) -> None:
    plan, problem = paper_plan
    controller = Controller(_description(), relax=False)
    q = np.hstack([r.q[0] for r in plan.robots])
    traj = _object_trajectory(problem)
    pose, twist = traj.poses(0.0)[0], traj.twists(0.0)[0]
    far = pose.copy()
    far[:3, 3] += [5.0, 0.0, 0.0]  # far out of reach within one tick's speed limits
    tick = controller.step(q, far, np.zeros(6), 0.01)
    assert tick.status == "infeasible" and "binding" in tick.message
    assert all(np.all(v == 0.0) for v in tick.qd)
    again = controller.step(q, pose, twist, 0.01)
    assert again.status == "ok"


def test_numpy_and_compiled_ticks_agree(paper_plan) -> None:
    plan, problem = paper_plan
    q = np.hstack([r.q[3] for r in plan.robots])
    traj = _object_trajectory(problem)
    pose, twist = traj.poses(0.03)[0], traj.twists(0.03)[0]
    out = {}
    for choice in ("numpy", "native"):
        with kernels.use(choice):
            controller = Controller(_description())
        out[choice] = np.concatenate(controller.step(q, pose, twist, 0.01).qd)
    assert np.abs(out["numpy"] - out["native"]).max() <= 1e-12


@pytest.mark.parametrize("request_of", [lambda: planar_bar_request(True),
                                        lambda: single_roboturb_track(["Rz"])])
def test_free_virtual_joints_move_with_the_ticks_as_in_a_plan(request_of) -> None:
    """With free virtual joints (a bar free to turn, a tool free to spin) the ticks along
    a plan reproduce its robot speeds, and the free joints end where the plan's do."""
    request = request_of()
    plan = kdqp.plan(request).arrays()
    assert plan.status == "ok"
    problem = kdqp.compile_request(request)
    description = copy.deepcopy(request)
    task = description["task"]
    for part in ([task] if task["kind"] == "carry" else task["tools"]):
        del part["trajectory"]
    controller = Controller(description)
    assert controller.planner.system.n_free == 1
    controller.reset(at_rest=False)
    trajectories = [c.trajectory for c in problem.system.chains if c.trajectory is not None]
    q0 = np.hstack([r.q[0] for r in plan.robots])
    run = controller.follow(trajectories[0] if task["kind"] == "carry" else trajectories, q0)
    planned = np.hstack([r.qd for r in plan.robots])
    assert all(t.status == "ok" for t in run.ticks)
    scale = np.abs(planned).max()
    assert np.abs(run.qd[:-1] - planned[:-1]).max() <= 1e-9 * scale
    assert controller.free_joints is not None and controller.free_joints.size == 1


def test_free_joints_start_from_the_first_target_after_a_reset() -> None:
    request = planar_bar_request(True)
    description = copy.deepcopy(request)
    del description["task"]["trajectory"]
    controller = Controller(description)
    assert controller.free_joints is None
    problem = kdqp.compile_request(request)
    traj = _object_trajectory(problem)
    q0 = np.hstack([r.q[0] for r in kdqp.plan(request).arrays().robots])
    tick = controller.step(q0, traj.poses(0.0)[0], traj.twists(0.0)[0], 0.01)
    assert tick.status == "ok" and controller.free_joints is not None
    controller.reset()
    assert controller.free_joints is None


def _object_poses(controller: Controller, q: np.ndarray) -> list[np.ndarray]:
    """The object's pose as each robot's grasp puts it (4×4 each)."""
    system = controller.planner.system
    tools = controller.planner.group.kinematics(q)[0]
    return [t @ np.linalg.inv(g) for t, g in zip(tools, system.grasp_in_object, strict=True)]


def test_an_unreachable_target_is_relaxed_keeping_the_closure(paper_plan) -> None:
    """By default a tick the limits cannot follow misses the target by the least slack,
    the two grasps still holding one object, and says so."""
    plan, problem = paper_plan
    controller = Controller(_description())
    q = np.hstack([r.q[0] for r in plan.robots])
    traj = _object_trajectory(problem)
    pose, twist = traj.poses(0.0)[0], traj.twists(0.0)[0]
    far = pose.copy()
    far[:3, 3] += [5.0, 0.0, 0.0]
    tick = controller.step(q, far, np.zeros(6), 0.01)
    assert tick.status == "relaxed" and "slack" in tick.message
    speeds = np.concatenate(tick.qd)
    assert np.abs(speeds).max() > 0.0
    vmax = controller.planner.group.limits[2]
    assert np.all(np.abs(speeds) <= vmax * (1 + 1e-9))
    left, right = _object_poses(controller, q + 0.01 * speeds)
    # the grasps still hold one object, to the second order of a step at the speed limits
    assert np.abs(left - right).max() <= 1e-5
    assert np.abs(left[:3, 3] - far[:3, 3]).max() > 1.0  # while the target is missed
    assert controller.step(q + 0.01 * speeds, pose, twist, 0.01).status in ("ok", "relaxed")


def test_after_a_failed_tick_the_next_starts_from_the_zero_speeds() -> None:
    """A failed tick answers zero speeds: the next tick's acceleration limit is counted
    from them, not from the speeds before the failure."""
    import sys
    from pathlib import Path

    sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "examples"))
    from dual_panda_tray import build_request

    request = build_request(duration=2.0, collision=False)[0]
    problem = kdqp.compile_request(request)
    description = copy.deepcopy(request)
    del description["task"]["trajectory"]
    traj = _object_trajectory(problem)
    amax = np.concatenate([r.max_acceleration for r in problem.system.robots])
    plan = kdqp.plan(request).arrays()
    k = int(np.searchsorted(plan.t, 0.5))
    for compiled in (True, False):
        controller = Controller(copy.deepcopy(description), relax=False)
        if not compiled:
            controller.compiled = None
        controller.reset(at_rest=False)  # moving: no acceleration bound on the first tick
        q = np.hstack([r.q[k] for r in plan.robots])
        dt, t = 0.002, float(plan.t[k])
        first = controller.step(q, traj.poses(t)[0], traj.twists(t)[0], dt)
        assert first.status == "ok"
        moving = np.concatenate(first.qd)
        assert np.any(np.abs(moving) > amax * dt)  # a stale memory would allow these
        q = q + dt * moving
        far = traj.poses(t + dt)[0].copy()
        far[:3, 3] += [3.0, 0.0, 0.0]
        assert controller.step(q, far, np.zeros(6), dt).status == "infeasible"
        nxt = controller.step(q, traj.poses(t + dt)[0], traj.twists(t + dt)[0], dt)
        assert nxt.status == "infeasible" or np.all(
            np.abs(np.concatenate(nxt.qd)) <= amax * dt * (1 + 1e-9))


def test_one_unreachable_target_is_relaxed_and_the_ticks_recover() -> None:
    """At 1 kHz with Franka's acceleration and jerk limits, one target 20 cm off the tray's
    path: a few relaxed ticks, then the controller is back on the moving tray."""
    import sys
    from pathlib import Path

    sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "examples"))
    from dual_panda_tray import build_request

    request = build_request(duration=2.0, collision=False)[0]
    plan = kdqp.plan(request).arrays()
    description = copy.deepcopy(request)
    del description["task"]["trajectory"]
    description["solver"]["feedback_gain"] = 0.2
    traj = _object_trajectory(kdqp.compile_request(request))
    controller = Controller(description)
    q, dt = np.hstack([r.q[0] for r in plan.robots]), 1e-3
    statuses, errors = [], []
    for k in range(1000):
        pose, twist = traj.poses(k * dt)[0], traj.twists(k * dt)[0]
        if k == 300:
            pose = pose.copy()
            pose[:3, 3] += [0.2, 0.0, 0.0]
        tick = controller.step(q, pose, twist, dt)
        statuses.append(tick.status)
        errors.append(tick.task_error)
        q = q + dt * np.concatenate(tick.qd)
    assert statuses[300] == "relaxed"
    assert set(statuses[:300]) == {"ok"} and set(statuses[320:]) == {"ok"}
    assert max(errors[400:]) <= 1e-4


def _relative_closure(problem: kdqp.PlanProblem, q: np.ndarray) -> float:
    """The closure error by relative poses: ``tool_0⁻¹ tool_r`` against
    ``grasp_0⁻¹ grasp_r`` (position gap [m] and ‖ΔR‖_F/√2 [rad], the larger)."""
    from kdqp.robot import RobotGroup
    from kdqp.se3 import inverse

    tools = RobotGroup(problem.system.robots).kinematics(q)[0]
    grasps = problem.system.grasp_in_object
    worst = 0.0
    for r in range(1, len(tools)):
        actual = inverse(tools[0]) @ tools[r]
        wanted = inverse(grasps[0]) @ grasps[r]
        worst = max(worst, float(np.linalg.norm(actual[:3, 3] - wanted[:3, 3])),
                    float(np.linalg.norm(actual[:3, :3] - wanted[:3, :3]) / np.sqrt(2.0)))
    return worst


def test_ticks_report_the_closure_error_of_the_measured_state(paper_plan) -> None:
    """On the plan the grasp closure holds (≤ 1e-8); one robot's joints moved by 1 mrad
    open it, and the tick reports the gap an independent relative-pose computation finds,
    compiled and in Python alike."""
    plan, problem = paper_plan
    q = np.hstack([r.q[5] for r in plan.robots])
    traj = _object_trajectory(problem)
    pose, twist = traj.poses(plan.t[5])[0], traj.twists(plan.t[5])[0]
    compiled = Controller(_description())
    with kernels.use("numpy"):
        python = Controller(_description())
    assert compiled.compiled is not None and python.compiled is None
    on_plan = compiled.step(q, pose, twist, 0.01)
    assert on_plan.closure_error is not None and on_plan.closure_error <= 1e-8
    moved = q.copy()
    moved[-3:] += 1e-3
    expected = _relative_closure(problem, moved)
    assert expected > 1e-4
    for controller in (compiled, python):
        controller.reset()
        tick = controller.step(moved, pose, twist, 0.01)
        assert tick.closure_error == pytest.approx(expected, rel=1e-9)
