"""Collision-free starts and the IK settings ``robots[i].ik`` (kdqp.start, kdqp.ik)."""

from __future__ import annotations

from typing import Any

import numpy as np
import pytest

from kdqp.collision import build_model
from kdqp.compile import PlanProblem, compile_request
from kdqp.diagnostics import exact_clearance
from kdqp.errors import JointLimitError, RequestError, UnreachableError
from kdqp.scenes import scene_request
from kdqp.se3 import pose_gaps
from kdqp.start import score, solve_start, start_configuration

FAR = {"name": "probe", "shape": {"type": "sphere", "radius": 0.01},
       "pose": {"position": [5.0, 5.0, 5.0]}}


def _request(obstacle: dict[str, Any], **ik: Any) -> dict[str, Any]:
    req = scene_request(obstacles=[obstacle])
    for robot in req["robots"]:
        robot["ik"] = dict(ik)
    return req


def _link_centre(problem: PlanProblem, q: np.ndarray, name: str) -> list[float]:
    assert problem.scene is not None
    model = build_model(problem.scene, problem.system, problem.collision,
                        influence_distance=np.inf)
    kin, start = [], 0
    for r in problem.system.robots:
        kin.append(r.kinematics_with_bodies(q[start:start + r.dof]))
        start += r.dof
    poses = model.place([k[2] for k in kin], [k[0] for k in kin])
    index = [e.name for e in problem.scene.elements].index(name)
    return [float(x) for x in poses[index][:3, 3]]


@pytest.fixture(scope="module")
def blocked() -> dict[str, Any]:
    """The paper's scene with a ball where the old start put the left upper arm."""
    far = compile_request(_request(FAR))
    q_old = start_configuration(far.system, far.q0)
    ball = {"name": "ball", "shape": {"type": "sphere", "radius": 0.03},
            "pose": {"position": _link_centre(far, q_old, "left/l2")}}
    return {"ball": ball, "q_old": q_old}


def _closes(problem: PlanProblem, q: np.ndarray) -> None:
    desired = problem.system.desired_tools(problem.system.start,
                                           problem.system.initial_free())
    start = 0
    for r, want in zip(problem.system.robots, desired, strict=True):
        dist, ang = pose_gaps(False, want, r.tool_in_world(q[start:start + r.dof]))
        assert float(dist) < 1e-8 and float(ang) < 1e-8
        assert np.all(q[start:start + r.dof] >= r.lower) and np.all(
            q[start:start + r.dof] <= r.upper)
        start += r.dof


@pytest.mark.parametrize("prefer", ["seed", "center", "clearance"])
def test_start_avoids_an_obstacle_on_the_old_start(blocked: dict[str, Any], prefer: str
                                                   ) -> None:
    problem = compile_request(_request(blocked["ball"], prefer=prefer))
    old = exact_clearance(problem, blocked["q_old"][None])
    assert old.clearance[0] < 0.0 and "ball" in (old.pairs[0] or ())  # the old start collides
    q = solve_start(problem)
    found = exact_clearance(problem, q[None])
    assert found.clearance[0] >= problem.collision.safety_distance
    _closes(problem, q)


def test_prefer_orders_the_collision_free_solutions(blocked: dict[str, Any]) -> None:
    starts, problems = {}, {}
    for prefer in ("seed", "center", "clearance"):
        problems[prefer] = compile_request(_request(blocked["ball"], prefer=prefer))
        starts[prefer] = solve_start(problems[prefer])
    left = problems["center"].system.robots[0]

    def margin(q: np.ndarray) -> float:
        lo, hi = left.lower, left.upper
        return float(np.min(np.minimum(q[:7] - lo, hi - q[:7]) / (0.5 * (hi - lo))))

    assert margin(starts["center"]) >= margin(starts["seed"]) - 1e-9
    clear = {k: exact_clearance(problems[k], q[None]).clearance[0] for k, q in starts.items()}
    assert clear["clearance"] >= min(clear["seed"], problems["seed"].collision.influence_distance)


def test_no_collision_free_start_names_the_closest_pair() -> None:
    far = compile_request(_request(FAR))
    q = start_configuration(far.system, far.q0)
    wall = {"name": "blob", "shape": {"type": "sphere", "radius": 0.35},
            "pose": {"position": _link_centre(far, q, "left/l2")}}
    problem = compile_request(_request(wall, attempts=3))
    with pytest.raises(UnreachableError) as info:
        solve_start(problem)
    assert info.value.field == "robots[0].q0"
    assert "blob" in info.value.message and "left/" in info.value.message
    assert " m" in info.value.message and "safety distance" in info.value.message


def test_seed_steers_the_branch(blocked: dict[str, Any]) -> None:
    centre = solve_start(compile_request(_request(blocked["ball"], prefer="center")))
    req = _request(FAR)
    req["robots"][0]["ik"] = {"seed": [float(x) for x in centre[:7]], "attempts": 1}
    q = solve_start(compile_request(req))
    assert np.max(np.abs(q[:7] - centre[:7])) < 1e-3
    default = solve_start(compile_request(_request(FAR)))
    assert np.max(np.abs(default[:7] - centre[:7])) > 0.1  # the seed changed the branch


def test_without_geometry_and_settings_the_start_is_unchanged() -> None:
    problem = compile_request(_request(FAR))
    assert np.allclose(solve_start(problem), start_configuration(problem.system, problem.q0))


def test_ik_settings_are_checked() -> None:
    req = _request(FAR)
    req["robots"][0]["ik"] = {"seed": [0.0, 0.0]}
    with pytest.raises(RequestError) as info:
        compile_request(req)
    assert info.value.field == "robots[0].ik.seed"
    req["robots"][0]["ik"] = {"seed": [0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 9.0]}
    with pytest.raises(JointLimitError) as limit:
        compile_request(req)
    assert limit.value.field == "robots[0].ik.seed[6]"
    for bad, field in (({"attempts": 0}, "robots[0].ik.attempts"),
                       ({"prefer": "nearest"}, "robots[0].ik.prefer"),
                       ({"tries": 3}, "robots[0].ik.tries")):
        req["robots"][0]["ik"] = bad
        with pytest.raises(RequestError) as info:
            compile_request(req)
        assert info.value.field == field


def test_score_counts_the_preferred_criterion_first() -> None:
    problem = compile_request(_request(FAR))
    robot = problem.system.robots[0]
    mid = 0.5 * (robot.lower + robot.upper)
    near = np.where(np.isfinite(robot.upper), robot.upper - 1e-3, 3.0)
    rows = problem.system.rows
    for prefer in ("seed", "center"):
        assert score(robot, mid, rows, prefer, seed=None, clearance=0.05, cap=0.1) > score(
            robot, near, rows, prefer, seed=None, clearance=0.05, cap=0.1)
    assert score(robot, near, rows, "clearance", seed=None, clearance=0.1, cap=0.1) > score(
        robot, mid, rows, "clearance", seed=None, clearance=0.0, cap=0.1)


def test_pairs_of_robots_not_yet_chosen_are_left_out() -> None:
    """Choosing robot by robot: a pair counts once both its robots are placed."""
    from kdqp.start import _Clearance

    problem = compile_request(_request(FAR))
    q = start_configuration(problem.system, problem.q0)
    robots = problem.system.robots
    qs = [q[:robots[0].dof], q[robots[0].dof:]]
    clearance = _Clearance.of(problem.system, problem.scene, problem.collision)
    assert clearance is not None
    _, alone = clearance.closest(qs, {0}, robots)
    assert alone is not None and not any(name.startswith("right/") for name in alone)
    both, pair = clearance.closest(qs, {0, 1}, robots)
    everything = exact_clearance(problem, q[None])
    assert both == pytest.approx(float(everything.clearance[0]))
    assert pair == everything.pairs[0]


def test_the_plan_runs_from_the_collision_free_start(blocked: dict[str, Any]) -> None:
    """The issue's failure: from the old start the plan stops at step 0; not from the new."""
    from kdqp.api import planner_of
    from kdqp.diagnostics import to_result

    problem = compile_request(_request(blocked["ball"]))
    stuck = to_result(problem, planner_of(problem).run(blocked["q_old"]))
    assert stuck.status == "infeasible" and stuck.failed_step == 0
    result = to_result(problem, planner_of(problem).run(solve_start(problem)))
    assert result.status == "ok"
    assert result.diagnostics.min_clearance_m is not None
    assert result.diagnostics.min_clearance_m >= problem.collision.safety_distance - 1e-9


def test_plan_starts_clear_of_the_obstacles(blocked: dict[str, Any]) -> None:
    """Through kdqp.plan: the old start sat inside the ball and stopped at step 0; the
    collision-free start plans the whole task, clear at every sample."""
    import kdqp

    result = kdqp.plan(_request(blocked["ball"]))
    assert result.status == "ok", result.message
    assert result.diagnostics.min_clearance_m is not None
    assert result.diagnostics.min_clearance_m >= 0.01 - 1e-6
