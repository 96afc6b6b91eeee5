"""The compiled step (kdqp.tick, kdqp/_tick.c) against the Python step it compiles."""

from __future__ import annotations

import copy
import sys
import tracemalloc
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any

import daqp
import numpy as np
import pytest

import kdqp
from kdqp import kernels, tick
from kdqp.api import REFERENCE_WEIGHT, planner_of
from kdqp.collision.damper import VelocityDamper, distances
from kdqp.compile import PlanProblem
from kdqp.controller import Controller
from kdqp.objectives import Objective, PathReference
from kdqp.paper import paper_request
from kdqp.planner import Planner, PlanOutput
from kdqp.qp.solve import BOUND_TOLERANCE, DAQP_INFEASIBLE, daqp_settings
from kdqp.scenes import bench_obstacles, scene_request
from kdqp.start import solve_start
from kdqp.timing import LIMIT_SHARES, fitted_timing, path_of, retime
from tests.conftest import planar_bar_request, three_robot_request
from tests.test_planner import planar_line_request

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "examples"))
from dual_panda_tray import build_request


def _unequal_dofs() -> dict[str, Any]:
    """The paper's carry with the left arm's last joint doubled (8 and 7 joints)."""
    req = paper_request(dt=0.05)
    left = req["robots"][0]
    left["joints"] = [*left["joints"], copy.deepcopy(left["joints"][-1])]
    left.pop("q0", None)
    return req


def _narrow_limit() -> dict[str, Any]:
    """A non-redundant planar track whose first joint meets its upper limit: infeasible."""
    free = kdqp.plan(planar_line_request(None)).arrays()
    q1 = free.robots[0].q[:, 0]
    req = planar_line_request(float(0.5 * (q1[0] + q1[-1])))
    req["solver"]["method"] = "qp"
    return req


SCENES: dict[str, Callable[[], dict[str, Any]]] = {
    "paper carry": lambda: paper_request(dt=0.02),
    "paper, centering and a corrector": lambda: paper_request(
        dt=0.02, joint_centering_weight=0.5, corrector_iterations=1),
    "paper, partial feedback": lambda: paper_request(dt=0.02, feedback_gain=0.5),
    "paper, first order, 1e-10": lambda: paper_request(dt=0.02, second_order=False,
                                                       sample_tolerance=1e-10),
    "three robots": lambda: three_robot_request() | {"dt": 0.05},
    "planar bar": lambda: planar_bar_request(False),
    "8 and 7 joints": _unequal_dofs,
    "dual Panda tray (acceleration, jerk, clamped)": lambda: build_request(
        duration=1.0, collision=False)[0],
    "a limit the task crosses (redone in Python)": _narrow_limit,
    "a limit the task crosses, relaxed": lambda: _narrow_limit() | {
        "solver": {"method": "qp", "relax": True}},
    "a limit the task crosses, relaxed, a corrector": lambda: _narrow_limit() | {
        "solver": {"method": "qp", "relax": True, "corrector_iterations": 1}},
    "paper carry, pseudo-inverse": lambda: paper_request(dt=0.02, method="pinv"),
    "paper carry, damped pseudo-inverse": lambda: paper_request(dt=0.02, method="pinv",
                                                                damping=0.01),
    "three robots, pseudo-inverse, 1e-10": lambda: three_robot_request() | {
        "dt": 0.05, "solver": {"method": "pinv", "sample_tolerance": 1e-10}},
    "paper carry past a pillar (collision rows)": lambda: scene_request(dt=0.02),
    "past the pillar, pseudo-inverse (no rows)": lambda: scene_request("pinv", dt=0.02),
    "paper carry, five obstacles": lambda: scene_request(obstacles=bench_obstacles(),
                                                         dt=0.02),
    "dual Panda tray with collision": lambda: build_request(duration=1.0)[0],
}


def _runs(request: dict[str, Any]) -> tuple[Planner, PlanOutput, PlanOutput, int]:
    """The plan with the compiled step and without it, and how many steps it solved."""
    problem = kdqp.compile_request(request)
    return _runs_problem(problem, solve_start(problem))


def _runs_problem(problem: PlanProblem, q0: Any, objectives: Sequence[Objective] = ()
                  ) -> tuple[Planner, PlanOutput, PlanOutput, int]:
    """``problem`` planned from ``q0`` with the compiled step and without it (with the extra
    ``objectives``), and how many steps the compiled step solved."""
    compiled = planner_of(problem, objectives)
    assert compiled.compiled_reason is None, compiled.compiled_reason
    assert compiled._compiled is not None
    solved = 0
    step = compiled._compiled.step

    def counting(*args: Any, **kwargs: Any) -> Any:
        nonlocal solved
        out = step(*args, **kwargs)
        solved += out is not None
        return out

    compiled._compiled.step = counting  # type: ignore[method-assign]
    reference = planner_of(problem, objectives)
    reference._compiled = None
    return compiled, compiled.run(q0), reference.run(q0), solved


@pytest.mark.parametrize("name", list(SCENES))
def test_compiled_and_python_steps_agree(name: str) -> None:
    """Same status, message, corrections and trajectory (≤ 1e-12 of the speed scale)."""
    _, fast, slow, solved = _runs(SCENES[name]())
    assert solved > 0, "the compiled step never ran"
    assert (fast.status, fast.message, fast.failed_step) == \
        (slow.status, slow.message, slow.failed_step)
    scale = max(1.0, float(np.abs(slow.qd).max()))
    assert fast.q.shape == slow.q.shape
    assert np.abs(fast.q - slow.q).max() <= 1e-12 * scale
    assert np.abs(fast.qd - slow.qd).max() <= 1e-12 * scale
    assert [r.corrections for r in fast.records] == [r.corrections for r in slow.records]
    assert [r.status for r in fast.records] == [r.status for r in slow.records]
    assert max(abs(a.residual - b.residual) for a, b in
               zip(fast.records, slow.records, strict=True)) <= 1e-12
    assert max(abs(a.condition - b.condition) / max(b.condition, 1.0) for a, b in
               zip(fast.records, slow.records, strict=True)) <= 1e-9
    for a, b in zip(fast.records, slow.records, strict=True):  # the collision records
        assert (a.clearance is None) == (b.clearance is None)
        if a.clearance is not None and b.clearance is not None:
            # (the closest pair itself may differ where two pairs tie at the safety distance)
            assert a.clearance.rows == b.clearance.rows
            assert a.clearance.held == b.clearance.held
            assert abs(a.clearance.clearance - b.clearance.clearance) <= 1e-12


def _timed_request(build: Callable[[], dict[str, Any]]) -> dict[str, Any]:
    request = build()
    request["task"]["timing"] = "optimal"
    for robot in request["robots"]:
        for joint in robot["joints"]:
            joint["max_acceleration"] = 2.0
    return request


@pytest.mark.parametrize("build", [lambda: paper_request(dt=0.02),
                                   lambda: scene_request(dt=0.02)])
def test_a_path_reference_step_is_compiled_and_agrees(build: Any) -> None:
    """The retimed plan of ``optimal`` timing follows its path (PathReference): compiled,
    and equal to the Python step's plan (≤ 1e-12)."""
    problem = kdqp.compile_request(_timed_request(build))
    q0 = solve_start(problem)
    path = path_of(problem, q0)
    timed = retime(problem, fitted_timing(problem, path, LIMIT_SHARES[0]), None)
    follow = PathReference(path.along(timed.timing), timed.problem.times,
                           np.concatenate(problem.weights), REFERENCE_WEIGHT)
    compiled, fast, slow, solved = _runs_problem(timed.problem, q0, [follow])
    assert compiled._compiled is not None and compiled._compiled.reference is follow
    assert solved == len(fast.records) and fast.status == slow.status == "ok"
    scale = max(1.0, float(np.abs(slow.qd).max()))
    assert np.abs(fast.qd - slow.qd).max() <= 1e-12 * scale
    assert np.abs(fast.q - slow.q).max() <= 1e-12 * scale
    assert [r.corrections for r in fast.records] == [r.corrections for r in slow.records]
    # the reference pulls: without it the redundancy is resolved otherwise
    _, free, _, _ = _runs_problem(timed.problem, q0)
    common = min(free.qd.shape[0], fast.qd.shape[0])
    assert np.abs(free.qd[:common] - fast.qd[:common]).max() > 1e-6


def test_the_infeasible_step_is_redone_and_explained_in_python() -> None:
    _, fast, _, solved = _runs(_narrow_limit())
    assert fast.status == "infeasible" and "binding: the position limit" in fast.message
    assert solved == fast.failed_step  # every step before it was compiled


def test_the_next_state_carries_the_kinematics_of_q_next() -> None:
    problem = kdqp.compile_request(paper_request(dt=0.02))
    planner = planner_of(problem)
    state = planner.initial_state(solve_start(problem))
    record = planner.step(state)
    assert record.next_state is not None
    tools, screws, bodies = record.next_state.kinematics
    ref_tools, ref_screws, ref_bodies = planner.group.kinematics(record.next_state.q)
    assert np.array_equal(tools, ref_tools)
    assert all(np.array_equal(a, b) for a, b in zip(screws, ref_screws, strict=True))
    assert all(np.array_equal(a, b) for a, b in zip(bodies, ref_bodies, strict=True))


@pytest.mark.parametrize(("change", "reason"), [
    ({"solver": {"backend": "osqp"}}, "only the QP"),
    ({"solver": {"manipulability_weight": 0.1}}, "objective terms"),
])
def test_what_is_not_compiled_says_why(change: dict[str, Any], reason: str) -> None:
    request = paper_request(dt=0.05)
    request["solver"].update(change["solver"])
    planner = planner_of(kdqp.compile_request(request))
    assert planner._compiled is None and reason in str(planner.compiled_reason)


def test_the_collision_rows_are_compiled_but_not_repulsion_free_joints_or_numpy() -> None:
    with_collision = planner_of(kdqp.compile_request(build_request(duration=1.0)[0]))
    assert with_collision._compiled is not None and with_collision._compiled.row_terms
    request = scene_request(dt=0.05)
    request["collision"] = {"repulsion_weight": 0.1}
    repulsion = planner_of(kdqp.compile_request(request))
    assert "repulsion" in str(repulsion.compiled_reason)
    free = planner_of(kdqp.compile_request(planar_bar_request(True)))
    assert "free virtual joints" in str(free.compiled_reason)
    with kernels.use("numpy"):
        numpy_planner = planner_of(kdqp.compile_request(paper_request(dt=0.05)))
    assert "numpy" in str(numpy_planner.compiled_reason)


def test_daqp_is_bound_and_solves_as_its_python_binding() -> None:
    """The C entry point gives bit-identical answers to daqp.solve on random QPs."""
    assert tick.available()
    lib = tick._load()
    assert lib is not None
    rng = np.random.default_rng(7)
    for _ in range(20):
        n, m_eq = 8, 3
        root = rng.normal(size=(n, n))
        h = root @ root.T + n * np.eye(n)
        f, a = rng.normal(size=n), rng.normal(size=(m_eq, n))
        b = rng.normal(size=m_eq)
        upper = np.concatenate([np.full(n, 0.5), b])
        lower = np.concatenate([np.full(n, -0.5), b])
        sense = np.array([0] * n + [5] * m_eq, dtype=np.intc)
        x_c = np.zeros(n)
        flag = lib.quadprog(h.copy(), f, a, upper, lower, sense.copy(), x_c)
        x_py, _, flag_py, _ = daqp.solve(h, f, a, upper, lower, sense.copy(),
                                         **daqp_settings())
        assert flag == flag_py
        if flag > 0:
            assert np.array_equal(x_c, x_py)


def test_constants_match_the_python_checks() -> None:
    lib = tick._load()
    assert lib is not None
    assert lib.CONSTANTS["BOUND_TOLERANCE"] == BOUND_TOLERANCE
    assert lib.CONSTANTS["DAQP_EQUALITY"] == 5  # kdqp.qp.solve's equality sense
    assert lib.CONSTANTS["DAQP_INFEASIBLE"] == DAQP_INFEASIBLE


def test_bad_buffers_are_refused_not_read() -> None:
    problem = kdqp.compile_request(paper_request(dt=0.05))
    planner = planner_of(problem)
    assert planner._compiled is not None
    q = solve_start(problem)
    nxt = copy.deepcopy(planner._desired_all[1])
    with pytest.raises(ValueError, match="q has"):
        planner._compiled.step(q[:-1], nxt, nxt, 0.05)
    with pytest.raises(ValueError, match="h must be positive"):
        planner._compiled.step(q, nxt, nxt, 0.0)
    with pytest.raises(ValueError, match="previous has"):
        planner._compiled.step(q, nxt, nxt, 0.05, previous=np.zeros(3))


# -- the controller's compiled tick -------------------------------------------------------
def _controllers(description: dict[str, Any], relax: bool = True
                 ) -> tuple[Controller, Controller]:
    """The same controller with its tick compiled and with the Python tick (the planner's
    Python step, nothing compiled: the reference)."""
    fast = Controller(copy.deepcopy(description), relax=relax)
    slow = Controller(copy.deepcopy(description), relax=relax)
    assert fast.compiled is not None
    slow.compiled = None
    slow.planner._compiled = None  # (the planner's step too: all Python)
    return fast, slow


def _described(request: dict[str, Any]) -> tuple[dict[str, Any], Any]:
    """A plan request as a controller description (no trajectory) and its problem."""
    description = copy.deepcopy(request)
    del description["task"]["trajectory"]
    return description, kdqp.compile_request(request)


def _tray(collision: bool = False) -> tuple[dict[str, Any], Any]:
    return _described(build_request(duration=2.0, collision=collision)[0])


def _paper() -> tuple[dict[str, Any], Any]:
    return _described(paper_request())


def _tray_collision() -> tuple[dict[str, Any], Any]:
    return _tray(collision=True)


def _paper_pillar() -> tuple[dict[str, Any], Any]:
    return _described(scene_request())


def _bench_scene() -> tuple[dict[str, Any], Any]:
    """The 14 capsules and five obstacles of examples/bench_tick.py."""
    return _described(scene_request(obstacles=bench_obstacles()))


def _paper_pillar_as(shape: dict[str, Any]) -> tuple[dict[str, Any], Any]:
    return _described(scene_request(obstacles=[{
        "name": "pillar", "pose": {"position": [0.61, -0.43, 0.0]}, "shape": shape}]))


def _paper_mesh() -> tuple[dict[str, Any], Any]:
    """The pillar as a convex mesh: capsule–mesh pairs (generic pairs, polytope cores)."""
    return _paper_pillar_as({"type": "mesh", "vertices": [
        [x, y, z] for x in (-0.03, 0.03) for y in (-0.03, 0.03) for z in (-0.3, 0.3)]})


def _paper_cylinder() -> tuple[dict[str, Any], Any]:
    """The pillar as a cylinder: its pair distances go through Python (the tick is given
    its rows)."""
    return _paper_pillar_as({"type": "cylinder", "radius": 0.03, "length": 0.6})


@pytest.mark.parametrize("scene", [_tray, _paper, _tray_collision, _paper_pillar, _paper_mesh,
                                   _paper_cylinder])
def test_compiled_and_python_ticks_agree_from_a_perturbed_start(scene: Any) -> None:
    """Ticks along the trajectory from a perturbed start, with measured previous speeds
    every third tick: the same speeds (≤ 1e-12), statuses and task errors."""
    description, problem = scene()
    description["solver"]["feedback_gain"] = 0.05  # within the acceleration limits
    traj = next(c.trajectory for c in problem.system.chains if c.trajectory is not None)
    fast, slow = _controllers(description)
    q = solve_start(problem) + 1e-4
    dt = 0.004
    held = np.zeros(q.size)
    for k in range(150):
        t = k * dt
        pose, twist = traj.poses(t)[0], traj.twists(t)[0]
        a = fast.step(q, pose, twist, dt, qd_previous=None if k % 3 else held + 1e-4)
        b = slow.step(q, pose, twist, dt, qd_previous=None if k % 3 else held + 1e-4)
        assert (a.status, a.active) == (b.status, b.active)
        assert a.status == "ok", a.message
        assert abs(a.task_error - b.task_error) <= 1e-12
        assert (a.clearance is None) == (b.clearance is None)
        if a.clearance is not None and b.clearance is not None:
            assert abs(a.clearance - b.clearance) <= 1e-12
        qd_a, qd_b = np.concatenate(a.qd), np.concatenate(b.qd)
        assert np.abs(qd_a - qd_b).max() <= 1e-12 * max(1.0, np.abs(qd_b).max())
        q, held = q + dt * qd_b, qd_b


def test_a_track_task_ticks_the_same_compiled() -> None:
    request = paper_request()
    robot = request["robots"][0]
    description = {"robots": [robot], "dt": 0.01, "solver": {"method": "qp"},
                   "task": {"kind": "track", "tools": [{"robot": robot["name"],
                                                        "virtual_chain": {"type": "3P3R"}}]}}
    fast, slow = _controllers(description)
    q = np.array([0.1, 0.2, 0.3, 0.4, -0.2, 0.3, 0.1])
    pose = fast.planner.group.kinematics(q)[0]
    twist = np.array([[0.0, 0.0, 0.1, 0.02, -0.01, 0.0]])
    for _ in range(20):
        a, b = fast.step(q, pose, twist, 0.01), slow.step(q, pose, twist, 0.01)
        assert a.status == b.status == "ok"
        assert a.closure_error is None and b.closure_error is None  # no grasp closure
        qd = np.concatenate(b.qd)
        assert np.abs(np.concatenate(a.qd) - qd).max() <= 1e-12 * max(1.0, np.abs(qd).max())
        q = q + 0.01 * qd


@pytest.mark.parametrize(("relax", "failed"), [(True, "relaxed"), (False, "infeasible")])
def test_an_infeasible_tick_is_redone_in_python_and_the_memory_carries_on(
        relax: bool, failed: str) -> None:
    description, problem = _tray()
    traj = next(c.trajectory for c in problem.system.chains if c.trajectory is not None)
    fast, slow = _controllers(description, relax)
    q = solve_start(problem)
    pose, twist = traj.poses(0.0)[0], traj.twists(0.0)[0]
    far = pose.copy()
    far[:3, 3] += [3.0, 0.0, 0.0]
    for k in range(12):
        target = far if k == 5 else pose
        a, b = fast.step(q, target, twist, 0.01), slow.step(q, target, twist, 0.01)
        assert (a.status, a.message) == (b.status, b.message)
        if k <= 5:  # (the ticks after it may still be relaxed: both paths alike)
            assert a.status == (failed if k == 5 else "ok")
        assert np.abs(np.concatenate(a.qd) - np.concatenate(b.qd)).max() <= 1e-12
        q = q + 0.01 * np.concatenate(b.qd)


def test_non_finite_measurements_take_the_python_tick() -> None:
    description, problem = _tray()
    traj = next(c.trajectory for c in problem.system.chains if c.trajectory is not None)
    fast, slow = _controllers(description)
    q = solve_start(problem)
    q[3] = np.nan
    a = fast.step(q, traj.poses(0.0)[0], traj.twists(0.0)[0], 0.01)
    b = slow.step(q, traj.poses(0.0)[0], traj.twists(0.0)[0], 0.01)
    assert a.status == b.status != "ok"
    assert all(np.all(np.isfinite(v)) for v in a.qd)


def test_a_tick_takes_lists_too() -> None:
    description, problem = _tray()
    traj = next(c.trajectory for c in problem.system.chains if c.trajectory is not None)
    first, second = _controllers(description)
    second.compiled = first.compiled.__class__(  # a second compiled controller
        first.planner.group, first.planner.equality.layout, first.problem.solver,
        first.planner.constraints, first.planner.objectives, 3, first._grasps)
    second.reset()
    q = solve_start(problem)
    pose, twist = traj.poses(0.0)[0], traj.twists(0.0)[0]
    a = first.step(q, pose, twist, 0.01)
    b = second.step(q.tolist(), pose.tolist(), list(twist), 0.01)  # lists, converted
    assert a.status == b.status == "ok"
    assert np.array_equal(np.concatenate(a.qd), np.concatenate(b.qd))


# -- the tick's own collision rows (CompiledStep.set_collision) ---------------------------
_HANDED_BACK = (1, float("nan"), 0, 0, 0.0, float("nan"), float("nan"))  # C hands it back


def _same_memory(a: Any, b: Any) -> None:
    """Two damper memories ``(keys, d, J, q, h, dt, local)`` agree (≤ 1e-12)."""
    assert (a is None) == (b is None)
    if a is None or b is None:
        return
    assert np.array_equal(a[0], b[0])  # the same rows
    for x, y in zip(a[1:5] + a[6:], b[1:5] + b[6:], strict=True):
        x, y = np.asarray(x), np.asarray(y)
        assert x.shape == y.shape
        assert x.size == 0 or np.abs(x - y).max() <= 1e-12 * max(1.0, np.abs(y).max())
    assert a[5] == b[5]


@pytest.mark.parametrize("scene", [_tray_collision, _paper_pillar, _bench_scene, _paper_mesh])
def test_the_tick_computes_the_rows_of_every_scene_but_cylinders(scene: Any) -> None:
    description, _ = scene()
    fast = Controller(copy.deepcopy(description))
    assert fast.compiled is not None and fast.compiled.fused
    other = Controller(_paper_cylinder()[0])
    assert other.compiled is not None and other.compiled.row_terms and not other.compiled.fused
    assert other._damper is not None and other._damper.kernel_tables() is None
    with kernels.use("numpy"):  # (the compiled tick needs the native kernels anyway)
        numpy_damper = Controller(copy.deepcopy(description)).planner.clearance_source
    assert isinstance(numpy_damper, VelocityDamper) and numpy_damper.kernel_tables() is None


@pytest.mark.parametrize(("scene", "relax"), [(_tray_collision, False), (_paper_pillar, True),
                                              (_bench_scene, False), (_bench_scene, True),
                                              (_paper_mesh, False)])
def test_ticks_with_their_own_rows_agree_with_python_through_reset_failure_and_fallback(
        scene: Any, relax: bool) -> None:
    """Ticks whose damper rows C computes against the Python controller: the same speeds,
    statuses, clearances and damper memory (≤ 1e-12) at every tick, across a target out of
    reach (infeasible, or relaxed), ticks handed back to Python, measured previous speeds
    and a reset."""
    description, problem = scene()
    description["solver"]["feedback_gain"] = 0.05
    traj = next(c.trajectory for c in problem.system.chains if c.trajectory is not None)
    fast, slow = _controllers(description, relax)
    assert fast.compiled is not None and fast.compiled.fused and fast._damper is not None
    assert slow._damper is not None
    compiled_tick, ran = fast.compiled.tick, []

    def tick(*args: Any) -> Any:  # ticks 6, 7 and 40 handed back to Python
        if fast._k in (6, 7, 40):
            return _HANDED_BACK
        out = compiled_tick(*args)
        ran.append(out[0] == 0)
        return out

    fast.compiled.tick = tick  # type: ignore[method-assign]
    q0 = solve_start(problem) + 1e-4
    q, dt, held = q0.copy(), 0.004, np.zeros(q0.size)
    statuses = []
    for k in range(50):
        if k == 30:
            fast.reset()
            slow.reset()
            q = q0.copy()
        t = (k % 30) * dt
        pose, twist = traj.poses(t)[0], traj.twists(t)[0]
        if k == 20:  # out of reach (without relaxing, the ticks after it fail too)
            pose = pose.copy()
            pose[:3, 3] += [3.0, 0.0, 0.0]
        measured = held + 1e-4 if k % 4 == 3 else None
        a = fast.step(q, pose, twist, dt, qd_previous=measured)
        b = slow.step(q, pose, twist, dt, qd_previous=measured)
        statuses.append(b.status)
        assert (a.status, a.message, a.active) == (b.status, b.message, b.active)
        assert abs(a.task_error - b.task_error) <= 1e-12
        assert a.clearance is not None and b.clearance is not None
        assert abs(a.clearance - b.clearance) <= 1e-12
        qd_a, qd_b = np.concatenate(a.qd), np.concatenate(b.qd)
        assert np.abs(qd_a - qd_b).max() <= 1e-12 * max(1.0, np.abs(qd_b).max())
        _same_memory(fast.compiled.collision_memory(), slow._damper.memory(slow._k - 1))
        q, held = q + dt * qd_b, qd_b
    assert statuses[20] == ("relaxed" if relax else "infeasible")
    assert statuses[8] == statuses[30] == statuses[41] == "ok"
    assert sum(ran) >= 35  # the other ticks ran in C, rows and all
    assert all(ran[:6]) and all(ran[-9:])  # (ticks 41–49: after the last handed back)
    assert slow._damper.memory(slow._k - 1) is not None
    assert max(m.shape[0] for m in [fast.compiled.collision_rows(q, dt)[0]]) > 0


@pytest.mark.parametrize("scene", [_tray_collision, _bench_scene, _paper_mesh])
def test_the_rows_the_tick_computes_are_the_dampers(scene: Any) -> None:
    """CompiledStep.collision_rows against VelocityDamper.rows_and_clearance at the same
    state and memory, and it leaves the memory as it was."""
    description, problem = scene()
    fast = Controller(copy.deepcopy(description))
    compiled, damper = fast.compiled, fast._damper
    assert compiled is not None and damper is not None
    traj = next(c.trajectory for c in problem.system.chains if c.trajectory is not None)
    q, dt = solve_start(problem), 0.01
    assert compiled.collision_memory() is None
    for k in range(6):
        tick = fast.step(q, traj.poses(k * dt)[0], traj.twists(k * dt)[0], dt)
        q = q + dt * np.concatenate(tick.qd)
    memory = compiled.collision_memory()
    assert memory is not None and memory[0].size > 0
    got = compiled.collision_rows(q, dt)
    assert got is not None
    _same_memory(compiled.collision_memory(), memory)  # not changed
    g, h, keys, d, clearance = got
    damper.remember(memory, fast._k - 1)
    context, _ = fast._collision_context(q, dt)
    g_ref, h_ref, clearance_ref = damper.rows_and_clearance(context)
    dist = distances(damper.model, context)
    assert g.shape == g_ref.shape and g.shape[0] > 0
    assert np.abs(g - g_ref).max() <= 1e-12 and np.abs(h - h_ref).max() <= 1e-12
    assert np.array_equal(keys, dist.pairs * 16 + dist.sub)
    assert np.abs(d - dist.distance).max() <= 1e-14
    assert abs(clearance - clearance_ref) <= 1e-14
    damper.reset()  # without the memory the second-order terms differ: so does h
    compiled.set_collision_memory(None)
    g0, h0, *_ = damper.rows_and_clearance(fast._collision_context(q, dt)[0])
    got0 = compiled.collision_rows(q, dt)
    assert got0 is not None and np.abs(got0[1] - h0).max() <= 1e-12
    assert np.array_equal(got0[0], g0)


def test_the_collision_entry_points_check_what_they_are_given() -> None:
    description, problem = _bench_scene()
    fast = Controller(copy.deepcopy(description))
    compiled, damper = fast.compiled, fast._damper
    assert compiled is not None and damper is not None
    tables = damper.kernel_tables()
    assert tables is not None
    starts = np.array([sl.start or 0 for sl in fast.planner.slices], dtype=np.int64)
    with pytest.raises(ValueError, match="already set"):
        compiled._step.set_collision(starts=starts, **tables)
    assert not compiled.set_collision(damper, fast.planner.slices)  # once only
    fresh = tick.CompiledStep(fast.planner.group, fast.planner.equality.layout,
                              fast.problem.solver, fast.planner.constraints,
                              fast.planner.objectives, 3)
    with pytest.raises(RuntimeError, match="no collision model"):
        fresh.collision_memory()
    bad: list[dict[str, Any]] = [
        {"kind": np.full_like(tables["kind"], 2)},  # generic pairs
        {"ia": tables["ia"] + 1000},
        {"radius": tables["radius"][:-1]},
        {"place_body": tables["place_body"] + 100},
        {"mover": tables["mover"] + 5},
        {"carrier": 7},
        {"core_kind": tables["core_kind"] + 2},
        {"core_float_at": tables["core_float_at"] + 10**6},
        {"core_ints": tables["core_ints"][:-1]},
    ]
    for change in bad:
        with pytest.raises(ValueError):
            fresh._step.set_collision(starts=starts, **(tables | change))
    with pytest.raises(ValueError, match="robot columns"):
        fresh._step.set_collision(starts=starts + 100, **tables)
    mesh = Controller(_paper_mesh()[0])
    assert mesh.compiled is not None and mesh._damper is not None
    mesh_tables = mesh._damper.kernel_tables()
    assert mesh_tables is not None
    no_core = mesh_tables["core_kind"].copy()
    no_core[no_core == 0] = -1  # the mesh without its polytope (as a cylinder has none)
    with pytest.raises(ValueError, match="without polytope cores"):
        tick.CompiledStep(mesh.planner.group, mesh.planner.equality.layout,
                          mesh.problem.solver, mesh.planner.constraints,
                          mesh.planner.objectives, 3)._step.set_collision(
            starts=starts, **(mesh_tables | {"core_kind": no_core}))
    assert fresh.set_collision(damper, fast.planner.slices) and fresh.fused
    q = solve_start(problem)
    traj = next(c.trajectory for c in problem.system.chains if c.trajectory is not None)
    fast.step(q, traj.poses(0.0)[0], traj.twists(0.0)[0], 0.01)
    memory = compiled.collision_memory()
    assert memory is not None and memory[0].size > 0
    fresh.set_collision_memory(memory)
    _same_memory(fresh.collision_memory(), memory)
    keys = memory[0].copy()
    keys[0] = 16 * len(damper.model.pairs)
    with pytest.raises(ValueError, match="row key"):
        fresh.set_collision_memory((keys, *memory[1:]))
    with pytest.raises(ValueError, match="J has"):
        fresh.set_collision_memory((memory[0], memory[1], memory[2][:-1], *memory[3:]))
    _same_memory(fresh.collision_memory(), memory)  # a refused memory changes nothing
    qd = np.empty(q.size)
    pose, twist = traj.poses(0.0)[0], traj.twists(0.0)[0]
    with pytest.raises(ValueError, match="must be empty"):
        fresh.tick(q, pose, twist, 0.01, np.zeros(0), qd, np.zeros((1, q.size)), np.zeros(1))
    fresh.reset(True)
    assert fresh.collision_memory() is None
    assert fresh.collision_rows(q * np.nan, 0.01) is None  # not finite: Python's to raise


def test_a_tick_with_its_own_rows_allocates_nothing_in_steady_state() -> None:
    """The rows, the damper's memory and the stacked QP live in buffers sized once: a
    steady run of C ticks allocates no more than the answers' Python objects (each tick's
    rows alone would take ≈ 100 kB here)."""
    description, problem = _bench_scene()
    compiled = Controller(copy.deepcopy(description)).compiled
    assert compiled is not None and compiled.fused
    traj = next(c.trajectory for c in problem.system.chains if c.trajectory is not None)
    dt, n = problem.dt, 80
    poses = [np.ascontiguousarray(p) for p in traj.poses(np.arange(n) * dt)]
    twists = [np.ascontiguousarray(v) for v in traj.twists(np.arange(n) * dt)]
    q = np.ascontiguousarray(solve_start(problem), dtype=float)
    qd, step, empty, codes, rows = np.empty(q.size), np.empty(q.size), np.zeros(0), [], []

    def run(ticks: range) -> None:
        for k in ticks:
            codes.append(compiled.tick(q, poses[k], twists[k], dt, empty, qd, empty, empty)[0])
            np.multiply(qd, dt, out=step)
            np.add(q, step, out=q)

    run(range(20))  # warm up
    for v in (*poses, *twists):  # (numpy keeps an array's buffer format once asked)
        memoryview(v)
    tracemalloc.start()
    try:
        run(range(20, 40))  # (the interpreter's free lists fill)
        before = tracemalloc.get_traced_memory()[0]
        tracemalloc.reset_peak()
        run(range(40, n))
        current, peak = tracemalloc.get_traced_memory()
    finally:
        tracemalloc.stop()
    memory = compiled.collision_memory()
    assert memory is not None
    rows.append(memory[0].size)
    assert codes == [0] * n and rows[0] > 0
    assert peak - before < 2048 and current - before < 512


@pytest.mark.parametrize("scene", [_paper_pillar, _paper_cylinder])
def test_non_finite_measurements_with_collision_fail_the_tick_not_the_caller(scene: Any
                                                                             ) -> None:
    """The collision terms cannot place shapes at non-finite joint values: the tick says
    so (solver_failed, zero speeds), compiled or not, and the controller carries on."""
    description, problem = scene()
    traj = next(c.trajectory for c in problem.system.chains if c.trajectory is not None)
    fast, slow = _controllers(description)
    q = solve_start(problem)
    bad = q.copy()
    bad[3] = np.nan
    for controller in (fast, slow):
        tick = controller.step(bad, traj.poses(0.0)[0], traj.twists(0.0)[0], 0.01)
        assert tick.status == "solver_failed" and "collision terms failed" in tick.message
        assert all(np.array_equal(v, np.zeros_like(v)) for v in tick.qd)
    a = fast.step(q, traj.poses(0.01)[0], traj.twists(0.01)[0], 0.01)
    b = slow.step(q, traj.poses(0.01)[0], traj.twists(0.01)[0], 0.01)
    assert a.status == b.status == "ok"
    np.testing.assert_allclose(np.concatenate(a.qd), np.concatenate(b.qd), rtol=0, atol=1e-12)


# -- the planner step's own collision rows (Planner._compiled_step, index=k) -------------
def _pillar_request(shape: dict[str, Any]) -> dict[str, Any]:
    return scene_request(dt=0.02, obstacles=[{
        "name": "pillar", "pose": {"position": [0.61, -0.43, 0.0]}, "shape": shape}])


_FUSED_PLANS: dict[str, Callable[[], dict[str, Any]]] = {
    "paper carry past a pillar": lambda: scene_request(dt=0.02),
    "paper carry, five obstacles": lambda: scene_request(obstacles=bench_obstacles(),
                                                         dt=0.02),
    "dual Panda tray with collision": lambda: build_request(duration=1.0)[0],
    "the pillar as a box": lambda: _pillar_request({"type": "box", "size": [0.06, 0.06, 0.6]}),
    "the pillar as a convex mesh": lambda: _pillar_request({"type": "mesh", "vertices": [
        [x, y, z] for x in (-0.03, 0.03) for y in (-0.03, 0.03) for z in (-0.3, 0.3)]}),
}


def _assert_same_plans(fast: PlanOutput, slow: PlanOutput) -> None:
    """Same status, trajectory (≤ 1e-12 of the speed scale), corrections and clearance
    records (rows and held rows exactly, clearance ≤ 1e-12), final record included."""
    assert (fast.status, fast.message, fast.failed_step) == \
        (slow.status, slow.message, slow.failed_step)
    scale = max(1.0, float(np.abs(slow.qd).max()))
    assert fast.q.shape == slow.q.shape
    assert np.abs(fast.q - slow.q).max() <= 1e-12 * scale
    assert np.abs(fast.qd - slow.qd).max() <= 1e-12 * scale
    assert [(r.status, r.corrections) for r in fast.records] == \
        [(r.status, r.corrections) for r in slow.records]
    pairs = [(a.clearance, b.clearance) for a, b in zip(fast.records, slow.records,
                                                       strict=True)]
    if slow.status == "ok":
        pairs.append((fast.final_clearance, slow.final_clearance))
    assert (fast.final_clearance is None) == (slow.final_clearance is None)
    for a, b in pairs:
        assert a is not None and b is not None
        assert (a.rows, a.held) == (b.rows, b.held)
        assert (a.pair is None) == (b.pair is None)
        assert abs(a.clearance - b.clearance) <= 1e-12


def _count_damper_rows(monkeypatch: pytest.MonkeyPatch) -> list[int]:
    """Counts the Python damper's evaluations (VelocityDamper._rows) in ``[0]``."""
    count = [0]
    rows = VelocityDamper._rows

    def counted(self: VelocityDamper, context: Any) -> Any:
        count[0] += 1
        return rows(self, context)

    monkeypatch.setattr(VelocityDamper, "_rows", counted)
    return count


@pytest.mark.parametrize("name", list(_FUSED_PLANS))
def test_a_planner_step_with_collision_is_one_c_call(name: str,
                                                     monkeypatch: pytest.MonkeyPatch) -> None:
    """The compiled step computes the damper's rows and the step's clearance record
    itself: the Python damper evaluates only the steps redone in Python (and the last
    sample's record), and the plan is the Python step's."""
    count = _count_damper_rows(monkeypatch)
    problem = kdqp.compile_request(_FUSED_PLANS[name]())
    planner, reference = planner_of(problem), planner_of(problem)
    assert planner._compiled is not None and planner._compiled.fused
    assert planner._damper is planner.clearance_source
    reference._compiled = None
    q0 = solve_start(problem)
    slow = reference.run(q0)
    assert count[0] >= len(slow.records)
    step, solved = planner._compiled.step, []

    def counting(*args: Any, **kwargs: Any) -> Any:
        out = step(*args, **kwargs)
        solved.append(out is not None)
        assert kwargs["rows"] is None and kwargs["index"] == len(solved) - 1
        return out

    planner._compiled.step = counting  # type: ignore[method-assign]
    count[0] = 0
    fast = planner.run(q0)
    redone = len(fast.records) - sum(solved)
    assert count[0] == redone + (fast.status == "ok")  # (the last sample's record)
    assert len(solved) == len(fast.records)
    assert sum(solved) > 0.9 * len(fast.records)
    _assert_same_plans(fast, slow)
    assert max(r.clearance.rows for r in fast.records if r.clearance is not None) > 0


def test_a_cylinder_keeps_the_given_rows_and_agrees() -> None:
    problem = kdqp.compile_request(_pillar_request({"type": "cylinder", "radius": 0.03,
                                                    "length": 0.6}))
    planner = planner_of(problem)
    assert planner._compiled is not None and planner._compiled.row_terms
    assert planner._damper is None and not planner._compiled.fused
    _, fast, slow, solved = _runs_problem(problem, solve_start(problem))
    assert solved == len(fast.records)
    _assert_same_plans(fast, slow)


@pytest.mark.parametrize(("name", "forced"), [
    ("paper carry, five obstacles", {25, 30, 31, 40}),  # rows held tight at 22–79
    ("the pillar as a convex mesh", {24, 27, 28, 50}),
])
def test_steps_redone_in_python_mid_plan_hand_the_damper_memory_over(name: str,
                                                                     forced: set[int]) -> None:
    """Steps handed back to Python in the middle of a plan (forced here, one and two in a
    row): the Python damper takes the compiled step's memory, the compiled step the
    Python damper's after; the plan is the Python step's (held rows and all)."""
    problem = kdqp.compile_request(_FUSED_PLANS[name]())
    planner, reference = planner_of(problem), planner_of(problem)
    reference._compiled = None
    assert planner._compiled is not None and planner._compiled.fused
    step, ran = planner._compiled.step, []

    def handed_back(*args: Any, **kwargs: Any) -> Any:
        if kwargs["index"] in forced:
            return None
        out = step(*args, **kwargs)
        ran.append(out is not None)
        return out

    planner._compiled.step = handed_back  # type: ignore[method-assign]
    q0 = solve_start(problem)
    fast, slow = planner.run(q0), reference.run(q0)
    _assert_same_plans(fast, slow)
    assert sum(ran) == len(fast.records) - len(forced) - (fast.status != "ok")
    held = [r.clearance.held for r in slow.records if r.clearance is not None]
    assert all(held[k] and held[k + 1] for k in forced)  # the memory mattered there


def test_steps_out_of_order_link_to_no_memory_in_both() -> None:
    """Steps planned again out of order (step k after step k + 1, step k + 2 after step k)
    link to no memory (it is not of the step before), the step after them to theirs,
    compiled as in Python."""
    problem = kdqp.compile_request(_FUSED_PLANS["paper carry, five obstacles"]())
    planner, reference = planner_of(problem), planner_of(problem)
    reference._compiled = None
    q0 = solve_start(problem)
    again = [_out_of_order(p, q0, 35) for p in (planner, reference)]
    for a, b in zip(*again, strict=True):
        assert a.clearance is not None and b.clearance is not None
        assert (a.clearance.rows, a.clearance.held) == (b.clearance.rows, b.clearance.held)
        assert abs(a.clearance.clearance - b.clearance.clearance) <= 1e-12
        assert np.abs(a.x - b.x).max() <= 1e-12 * max(1.0, float(np.abs(b.x).max()))
    held = [r.clearance.held for r in again[1]]
    assert held[0] == held[1] == 0 and held[2]


def _out_of_order(planner: Planner, q0: Any, k: int) -> list[Any]:
    """Steps 0 … k + 1, then step k again, step k + 2, and the step after it: the records
    of the last three."""
    states = [planner.initial_state(q0)]
    for _ in range(k + 2):
        record = planner.step(states[-1])
        assert record.next_state is not None
        states.append(record.next_state)
    back, ahead = planner.step(states[k]), planner.step(states[k + 2])
    assert ahead.next_state is not None
    return [back, ahead, planner.step(ahead.next_state)]
