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
    controller = Controller(_description())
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
