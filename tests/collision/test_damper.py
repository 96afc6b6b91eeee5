"""Velocity-damper rows and repulsion: predicted rates against finite differences, the
discrete form, and whole plans (pinv hits the pillar, the QP keeps clearance; arm–arm;
an unreachable clearance is infeasible with the pair named)."""

from __future__ import annotations

import copy
import math
from typing import Any

import numpy as np
import pytest

import kdqp
from kdqp.collision import build_model, collision_terms
from kdqp.collision.damper import Repulsion, VelocityDamper
from kdqp.collision.geometry import CollisionError
from kdqp.collision.model import SWEPT_BOX, CollisionModel, StepDistances
from kdqp.compile import compile_request
from kdqp.diagnostics import clearance_along
from kdqp.scenes import PILLAR, Z_TO_X, scene_request
from kdqp.schemas import parse_request
from kdqp.se3 import Array
from kdqp.system import System
from kdqp.terms import StepContext
from tests.collision.test_native import busy_request, kernel_path  # noqa: F401
from tests.conftest import add_cost, scene_of

D_S = 0.01


def _context(system: System, q: Array, step: int = 0, dt: float = 0.01,
             bodies: bool = True) -> StepContext:
    slices, start = [], 0
    for r in system.robots:
        slices.append(slice(start, start + r.dof))
        start += r.dof
    kin = [r.kinematics_with_bodies(q[sl]) for r, sl in zip(system.robots, slices, strict=True)]
    return StepContext(system.robots, q, [k[1] for k in kin], [k[0] for k in kin], dt,
                       start + system.n_free, slices, step,
                       [k[2] for k in kin] if bodies else [])


@pytest.fixture(scope="module")
def busy_scene() -> tuple[dict[str, Any], kdqp.PlanResult]:
    """The paper scene with every shape kind near the arms and a shape on the object."""
    req = busy_request(influence=0.3)
    # The drum tilted 3° about x: upright, it lies parallel to an edge of the carried box,
    # a line contact where the distance has a kink.
    drum = next(o for o in req["obstacles"] if o["name"] == "drum")
    drum["pose"]["quat_xyzw"] = [0.0262, 0.0, 0.0, 0.99966]
    out = kdqp.plan(scene_request("qp", corrector_iterations=1))  # states to look at
    assert out.status == "ok"
    return req, out


def _rows_at(model: CollisionModel, system: System, q: Array) -> tuple[StepDistances, Array]:
    ctx = _context(system, q)
    dist = model.evaluate(ctx)
    return dist, dist.rows


def _lookup(dist: StepDistances) -> dict[tuple[int, int], float]:
    return {(int(p), int(s)): float(d) for p, s, d in zip(dist.pairs, dist.sub, dist.distance,
                                                          strict=True)}


@pytest.mark.usefixtures("kernel_path")
def test_row_rate_matches_finite_differences(busy_scene: tuple[dict[str, Any], Any]) -> None:
    """ḋ = J x from the current screws and witness points equals the central difference
    of the exact distance along q + h x, for every kind of pair and every material row."""
    req_dict, out = busy_scene
    req = parse_request(req_dict)
    system = compile_request(req).system
    model = build_model(*scene_of(req))
    rng = np.random.default_rng(0)
    qs = np.hstack([np.asarray(r.q) for r in out.robots])
    kinds_seen: set[str] = set()
    checked = kinks = 0
    for k in (0, 150, 320, 480):
        q = qs[k]
        dist, rows = _rows_at(model, system, q)
        x = rng.normal(size=rows.shape[1])
        x[q.size:] = 0.0
        h = 1e-6
        plus = _lookup(model.distances(*_kin(system, q + h * x[: q.size])))
        minus = _lookup(model.distances(*_kin(system, q - h * x[: q.size])))
        for i, (p, s) in enumerate(zip(dist.pairs, dist.sub, strict=True)):
            key = (int(p), int(s))
            kind = int(model.kind[p])
            if key not in plus or key not in minus:
                continue
            if kind == SWEPT_BOX and s not in (0, 1, 8):
                continue  # face-plane crossings are not fixed body points
            if dist.distance[i] <= 0.0:
                continue
            forward = (plus[key] - dist.distance[i]) / h
            backward = (dist.distance[i] - minus[key]) / h
            if abs(forward - backward) > 1e-4 * (1 + abs(forward)):
                kinks += 1  # parallel contact: the distance is a min of two smooth ones here
                continue
            fd = (plus[key] - minus[key]) / (2 * h)
            pred = float(rows[i] @ x)
            assert pred == pytest.approx(fd, abs=2e-6 * (1 + abs(fd))), (model.names[p], int(s), k)
            a, b = (model.elements[j].shape.kind for j in (model.ia[p], model.ib[p]))
            kinds_seen.add(f"{a}-{b}" + ("/object" if "object/" in "".join(model.names[p])
                                         else ""))
            checked += 1
    assert checked > 40 and kinks < checked / 4
    assert {"capsule-capsule", "capsule-box", "capsule-sphere", "capsule-cylinder",
            "capsule-mesh", "box-box/object", "cylinder-box/object"} <= kinds_seen


def _pillar_scene() -> tuple[System, CollisionModel]:
    """The system and collision model of the pillar scene (capsules on every link)."""
    req = parse_request(scene_request("qp"))
    system = compile_request(req).system
    return system, build_model(*scene_of(req))


def _bent() -> Array:
    """Joint values that bend both arms towards the pillar and each other (14,)."""
    q = np.zeros(14)
    q[[2, 3, 9, 10]] = [0.9, 0.3, -0.9, -0.3]
    return q


def _kin(system: System, q: Array) -> tuple[list[Array], list[Array]]:
    ctx = _context(system, q)
    return list(ctx.bodies), list(ctx.tools)


@pytest.mark.usefixtures("kernel_path")
def test_rows_are_zero_for_joints_that_do_not_move_the_pair() -> None:
    system, model = _pillar_scene()
    q = _bent()
    dist, rows = _rows_at(model, system, q)
    for i, p in enumerate(dist.pairs):
        for side in (model.ia[p], model.ib[p]):
            e = model.elements[side]
            if e.robot >= 0:
                sl = slice(7 * e.robot + e.body, 7 * e.robot + 7)
                other = [model.elements[j] for j in (model.ia[p], model.ib[p]) if j != side]
                if all(o.robot != e.robot for o in other):
                    assert np.all(rows[i, sl] == 0.0)


@pytest.mark.usefixtures("kernel_path")
def test_discrete_form_and_share() -> None:
    system, model = _pillar_scene()
    damper = VelocityDamper(model, D_S, 0.5)
    share = damper.share(0.01)
    assert share == pytest.approx(1 - math.exp(-0.5 * 0.01 / (0.1 - D_S)))
    q = _bent()
    ctx = _context(system, q)
    g, h = damper.inequalities(ctx)
    dist = model.evaluate(ctx)
    assert g.shape == (dist.pairs.size, ctx.n_vars) and g.shape[0] > 0
    np.testing.assert_allclose(g, -dist.rows)
    np.testing.assert_allclose(h, share * (dist.distance - D_S) / 0.01)  # no history: ê = 0
    assert damper.labels(ctx)[0].startswith("collision:")
    with pytest.raises(ValueError):
        VelocityDamper(model, D_S, 0.0)


@pytest.mark.usefixtures("kernel_path")
def test_non_finite_joint_values_raise_a_kdqp_error() -> None:
    system, model = _pillar_scene()
    q = np.zeros(14)
    q[4] = math.nan
    with pytest.raises(CollisionError):
        model.evaluate(_context(system, q))


@pytest.mark.usefixtures("kernel_path")
def test_context_without_bodies_is_computed() -> None:
    system, model = _pillar_scene()
    q = np.full(14, 0.2)
    a = model.evaluate(_context(system, q, step=3))
    b = model.evaluate(_context(system, q, step=4, bodies=False))
    np.testing.assert_allclose(a.distance, b.distance)
    np.testing.assert_allclose(a.rows, b.rows)


@pytest.mark.usefixtures("kernel_path")
def test_repulsion_pushes_pairs_apart() -> None:
    system, model = _pillar_scene()
    q = _bent()
    ctx = _context(system, q)
    dist = model.evaluate(ctx)
    p = np.eye(ctx.n_vars)  # the speed norm
    c = np.zeros(ctx.n_vars)
    add_cost(Repulsion(model, 1e-3), ctx, p, c)
    x = np.linalg.solve(p, -c)
    rates = dist.rows @ x
    assert np.all(rates >= -1e-12) and rates.max() > 0.0
    p0, c0 = np.eye(ctx.n_vars), np.zeros(ctx.n_vars)
    add_cost(Repulsion(model, 0.0), ctx, p0, c0)
    assert np.array_equal(p0, np.eye(ctx.n_vars)) and not c0.any()


@pytest.mark.usefixtures("kernel_path")
def test_repulsion_is_its_definition() -> None:
    """P and c add exactly ½ w Σ u² (ḋ − ξ u)² (up to a constant), closest-point rows only."""
    request = scene_request("qp")
    qs = np.hstack([np.asarray(r.q) for r in kdqp.plan(request).robots])
    req = parse_request(request)
    system = compile_request(req).system
    for k in range(0, len(qs), 5):  # the first planned state with extra feature rows
        model = build_model(*scene_of(req))
        ctx = _context(system, qs[k], step=k)
        dist = model.evaluate(ctx)
        if (dist.sub != 0).any():
            break
    term = Repulsion(model, 7.0, gain=0.4, safety_distance=0.02)
    p, c = np.zeros((ctx.n_vars, ctx.n_vars)), np.zeros(ctx.n_vars)
    add_cost(term, ctx, p, c)
    main = dist.sub == 0
    assert main.sum() >= 2 and (~main).any()  # extra feature rows exist and are left out
    u = np.clip((model.d_i - dist.distance[main]) / (model.d_i - 0.02), 0.0, 1.0)
    rng = np.random.default_rng(0)
    xs = rng.normal(size=(3, ctx.n_vars))
    def cost(x: np.ndarray) -> float:
        return float(0.5 * 7.0 * np.sum(u**2 * (dist.rows[main] @ x - 0.4 * u) ** 2))
    quad = [0.5 * x @ p @ x + c @ x for x in xs]
    # The quadratic form differs from the cost by the same constant at every x.
    offsets = [cost(x) - qx for x, qx in zip(xs, quad, strict=True)]
    assert np.ptp(offsets) < 1e-9 * max(1.0, abs(offsets[0]))
    assert np.allclose(p, p.T)


def test_repulsion_fades_in_from_the_influence_distance() -> None:
    req = parse_request(scene_request("qp"))
    model = build_model(*scene_of(req))
    term = Repulsion(model, 1.0, gain=0.5, safety_distance=0.01)
    d_i = model.d_i
    u = term.depth(np.array([d_i + 0.1, d_i, d_i - 1e-6, 0.5 * (d_i + 0.01), 0.01, -0.05]))
    np.testing.assert_allclose(u, [0.0, 0.0, 1e-6 / (d_i - 0.01), 0.5, 1.0, 1.0], atol=1e-15)
    with pytest.raises(ValueError, match="influence distance"):
        Repulsion(model, 1.0, safety_distance=d_i)


def test_repulsion_smooths_the_pillar_avoidance() -> None:
    """With the soft term the arm starts turning away before the damper's bound bites."""
    plans = {}
    for weight in (0.0, 10.0):
        req = scene_request("qp")
        req["collision"] = {"repulsion_weight": weight}
        result = kdqp.plan(req)
        clearance, _ = clearance_along(req, result)
        assert result.status == "ok" and clearance.min() >= D_S - 1e-6
        assert result.diagnostics.max_task_error_m <= 1e-6
        plans[weight] = (result.diagnostics.max_joint_acceleration, clearance.min())
    assert plans[10.0][0] < 0.6 * plans[0.0][0]  # measured: 1.7 against 3.7 rad/s²
    assert plans[10.0][1] >= plans[0.0][1]


# -- whole plans -----------------------------------------------------------------------
@pytest.fixture(scope="module")
def pillar_plans() -> dict[str, Any]:
    out: dict[str, Any] = {}
    for method in ("pinv", "qp"):
        req = scene_request(method, corrector_iterations=2)
        result = kdqp.plan(req)
        out[method] = (req, result, *clearance_along(req, result))
    return out


def test_pinv_hits_the_pillar(pillar_plans: dict[str, Any]) -> None:
    _req, result, clearance, names = pillar_plans["pinv"]
    assert result.status == "ok"
    assert clearance.min() < -0.01  # the forearm goes through the pillar
    assert names[int(np.argmin(clearance))] == ("left/l4", "pillar")
    assert clearance[0] > 0.03
    # kdqp.plan reports the pseudo-inverse's clearance too (measured after the plan)
    d = result.diagnostics
    assert d.min_clearance_m == pytest.approx(clearance.min())
    assert d.closest_pair == ["left/l4", "pillar"]


def test_qp_keeps_clearance_and_the_task(pillar_plans: dict[str, Any]) -> None:
    _req, result, clearance, _names = pillar_plans["qp"]
    assert result.status == "ok"
    assert clearance.size == len(result.t)
    assert clearance.min() >= D_S - 1e-6
    d = result.diagnostics
    assert d.max_task_error_m <= 1e-6 and d.max_closure_error_m <= 1e-6
    # Diagnostics: the same clearances, the closest pair, rows that were active.
    assert d.step_min_clearance_m is not None and len(d.step_min_clearance_m) == clearance.size
    np.testing.assert_allclose(np.minimum(d.step_min_clearance_m, 0.1),
                               np.minimum(clearance, 0.1), atol=1e-12)
    assert d.min_clearance_m == pytest.approx(clearance.min())
    assert d.closest_pair == ["left/l4", "pillar"]
    assert d.active_collision_rows > 10
    # Jitter stays bounded as the damper switches on (pinv: 0.43 rad/s²).
    assert d.max_joint_acceleration < 10.0


@pytest.mark.usefixtures("kernel_path")
def test_harder_pillar_keeps_clearance() -> None:
    """A pillar deeper in the pinv path: the forearm slides along its face."""
    pillar = copy.deepcopy(PILLAR)
    pillar["pose"]["position"] = [0.64, -0.40, 0.0]
    req = scene_request("qp", [pillar], corrector_iterations=2)
    result = kdqp.plan(req)
    clearance, _ = clearance_along(req, result)
    assert result.status == "ok"
    assert clearance.min() >= D_S - 1e-6
    assert result.diagnostics.max_task_error_m <= 1e-6
    # No kick when the closest point jumps across the face (it was 92 rad/s² before the
    # jumping witness was told apart from curvature).
    assert result.diagnostics.max_joint_acceleration < 10.0
    pinv, _ = clearance_along(req, kdqp.plan(scene_request("pinv", [pillar])))
    assert pinv.min() < -0.04


def _planar_arm(name: str, base: list[float], quat: list[float]) -> dict[str, Any]:
    joints = [{"type": "revolute", "axis": [0, 0, 1], "point": [0.3 * k, 0, 0], "lower": -3,
               "upper": 3, "max_velocity": 3.0} for k in range(4)]
    links = [{"name": f"l{k}", "after_joint": k,
              "shape": {"type": "capsule", "radius": 0.03, "length": 0.3},
              "pose": {"position": [0.15 + 0.3 * k, 0, 0], "quat_xyzw": Z_TO_X}}
             for k in range(4)]
    return {"name": name, "base": {"position": base, "quat_xyzw": quat}, "joints": joints,
            "tool": {"position": [1.2, 0, 0]}, "links": links}


def _line(p0: list[float], p1: list[float], quat: list[float]) -> dict[str, Any]:
    times = [0.1 * i for i in range(21)]
    poses = []
    for t in times:
        s = 0.5 - 0.5 * math.cos(math.pi * t / 2.0)
        poses.append({"position": [p0[0] + (p1[0] - p0[0]) * s, p0[1] + (p1[1] - p0[1]) * s, 0],
                      "quat_xyzw": quat})
    return {"times": times, "poses": poses}


def arm_arm_request(method: str) -> dict[str, Any]:
    """Two planar 4R arms facing each other; their tools cross, free to turn."""
    return {
        "robots": [_planar_arm("a", [0, 0, 0], [0, 0, 0, 1]),
                   _planar_arm("b", [1.2, 0, 0], [0, 0, 1, 0])],
        "task": {"kind": "track", "tools": [
            {"robot": "a", "trajectory": _line([0.6, 0.3], [0.9, 0.05], [0, 0, 0, 1]),
             "virtual_chain": {"type": "PPR", "free": ["Rz"]}},
            {"robot": "b", "trajectory": _line([0.6, -0.3], [0.3, -0.05], [0, 0, 1, 0]),
             "virtual_chain": {"type": "PPR", "free": ["Rz"]}}]},
        "space": "planar", "dt": 0.01,
        "solver": {"method": method, "corrector_iterations": 2},
    }


@pytest.mark.usefixtures("kernel_path")
def test_arm_arm_clearance() -> None:
    pinv_req = arm_arm_request("pinv")
    pinv, names = clearance_along(pinv_req, kdqp.plan(pinv_req))
    assert pinv.min() < -0.02
    a, b = names[int(np.argmin(pinv))] or ("", "")
    assert a.split("/")[0] != b.split("/")[0]  # links of different arms
    req = arm_arm_request("qp")
    result = kdqp.plan(req)
    assert result.status == "ok"
    clearance, _ = clearance_along(req, result)
    assert clearance.min() >= D_S - 1e-6
    assert result.diagnostics.max_task_error_m <= 1e-6


def _accelerations(result: kdqp.PlanResult) -> np.ndarray:
    """Joint accelerations between samples (K−2)×n, as the diagnostics measure them."""
    arrays = result.arrays()
    qd = np.hstack([r.qd for r in arrays.robots])[:-1]
    return np.diff(qd, axis=0) / np.diff(arrays.t[:-1])[:, None]


def test_arm_arm_braking_is_smooth() -> None:
    """The damper brakes the approaching arms without chattering as its rows switch on.

    The arms close at ≈0.4 m/s; the damper allows ``ξ (d − d_s)/(d_i − d_s)``, so the
    braking is set by ``d_i``: the peak is ≈20 rad/s² with d_i = 0.1 m and halves with
    d_i = 0.2 m. Chattering would flip the accelerations' signs from step to step.
    """
    peaks = {}
    for d_i in (0.1, 0.2):
        req = arm_arm_request("qp")
        req["collision"] = {"influence_distance": d_i}
        result = kdqp.plan(req)
        assert result.status == "ok"
        acc = _accelerations(result)
        peaks[d_i] = float(np.linalg.norm(acc, axis=1).max())
        assert peaks[d_i] == pytest.approx(result.diagnostics.max_joint_acceleration)
        strong = np.where(np.abs(acc) > 0.5, np.sign(acc), 0.0)
        flips = (np.diff(strong, axis=0) != 0).sum(axis=0)
        assert flips.max() <= 8, flips  # over 200 steps: no step-to-step reversals
    pinv = _accelerations(kdqp.plan(arm_arm_request("pinv")))
    assert np.linalg.norm(pinv, axis=1).max() < 3.0
    assert peaks[0.1] < 25.0
    assert peaks[0.2] < 0.6 * peaks[0.1]


@pytest.mark.usefixtures("kernel_path")
def test_unreachable_clearance_is_infeasible_with_the_pair_named() -> None:
    """The carried part drifts into a post: no redundancy can avoid it."""
    req = scene_request("qp", [{"name": "post", "shape": {"type": "sphere", "radius": 0.01},
                                "pose": {"position": [1.0, -0.21, -0.05]}}])
    req["task"]["object_links"] = [{"name": "part", "after_joint": 0,
                                    "shape": {"type": "box", "size": [0.3, 0.08, 0.04]}}]
    result = kdqp.plan(req)
    assert result.status == "infeasible"
    assert result.failed_step is not None and result.failed_step > 100
    d = result.diagnostics
    assert set(d.closest_pair or []) == {"post", "object/part"}
    assert d.min_clearance_m is not None and d.min_clearance_m >= D_S - 1e-6
    # Never moved into collision silently: every returned sample keeps clearance.
    clearance, _ = clearance_along(req, result)
    assert clearance.min() >= D_S - 1e-6
    # The damper explains the failed step (the planner appends it to the message).
    req_m = parse_request(req)
    system = compile_request(req_m).system
    constraints, _ = collision_terms(*scene_of(req_m))
    qs = np.hstack([np.asarray(r.q) for r in result.robots])
    text = constraints[0].explain(_context(system, qs[-1], step=result.failed_step), None)
    assert text is not None and "post" in text and "object/part" in text
    # The planner names the collision family as the binding one, and the pair.
    assert "binding: collision pair" in result.message
    assert "post" in result.message and "object/part" in result.message


@pytest.mark.usefixtures("kernel_path")
def test_collision_disabled_or_no_geometry_adds_nothing() -> None:
    req = scene_request("qp")
    req["collision"] = {"enabled": False}
    result = kdqp.plan(req)
    assert result.diagnostics.min_clearance_m is None
    req2 = parse_request(kdqp.paper.paper_request())
    assert collision_terms(*scene_of(req2)) == ([], [])


@pytest.mark.usefixtures("kernel_path")
def test_relaxed_task_keeps_clearance_and_reports_the_miss() -> None:
    """With ``solver.relax`` the task gives way to the clearance, by a reported slack."""
    req = scene_request("qp", [{"name": "post", "shape": {"type": "sphere", "radius": 0.01},
                                "pose": {"position": [1.0, -0.21, -0.05]}}])
    req["task"]["object_links"] = [{"name": "part", "after_joint": 0,
                                    "shape": {"type": "box", "size": [0.3, 0.08, 0.04]}}]
    req["solver"]["relax"] = True
    result = kdqp.plan(req)
    assert result.status == "relaxed"
    d = result.diagnostics
    assert "relaxed" in d.step_status
    assert d.max_task_slack > 1e-3 and d.max_task_error_m > 1e-3
    clearance, _ = clearance_along(req, result)
    assert clearance.min() >= D_S - 1e-6
