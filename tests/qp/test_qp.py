"""Unit tests of :mod:`kdqp.qp`: assembling the step QP and solving it with every backend."""

from __future__ import annotations

import importlib

import daqp
import numpy as np
import pytest
import qpsolvers
import scipy.optimize

from kdqp.compile import robot_from_spec
from kdqp.errors import InfeasibleError, KdqpError, SolverError
from kdqp.models.roboturb import roboturb
from kdqp.qp.problem import QPBuilder, QuadraticProgram, build_qp
from kdqp.schemas import Pose
from kdqp.terms import Bounds, Constraint, Cost, Inequalities, Objective, StepContext

solve_mod = importlib.import_module("kdqp.qp.solve")
BACKENDS = solve_mod.available_backends()


def test_required_backends_are_installed():
    assert {"daqp", "proxqp", "osqp"} <= set(BACKENDS)
    assert sorted(qpsolvers.available_solvers) == BACKENDS


# -- problems ------------------------------------------------------------------------------
def equality_problem(seed: int = 0, m: int = 12, n: int = 14, box: float = 1e3,
                     weights: np.ndarray | None = None) -> QuadraticProgram:
    rng = np.random.default_rng(seed)
    a = rng.normal(size=(m, n))
    b = rng.normal(size=m)
    w = np.ones(n) if weights is None else weights
    return QuadraticProgram(np.diag(w), np.zeros(n), a, b, np.full(n, -box), np.full(n, box))


def min_weighted_norm(a: np.ndarray, b: np.ndarray, w: np.ndarray) -> np.ndarray:
    """argmin ½ xᵀWx s.t. Ax = b: x = W⁻¹Aᵀ(AW⁻¹Aᵀ)⁻¹b (Lagrange)."""
    wi = np.diag(1.0 / w)
    return wi @ a.T @ np.linalg.solve(a @ wi @ a.T, b)


# -- solve ---------------------------------------------------------------------------------
@pytest.mark.parametrize("backend", BACKENDS)
def test_solve_equals_pinv_when_no_bound_is_active(backend):
    qp = equality_problem()
    sol = solve_mod.solve(qp, backend)
    assert sol.backend == backend
    assert sol.equality_residual <= 1e-9
    assert np.abs(qp.A @ sol.x - qp.b).max() <= 1e-9
    assert sol.equality_residual == pytest.approx(np.abs(qp.A @ sol.x - qp.b).max(), abs=1e-15)
    pinv = qp.A.T @ np.linalg.solve(qp.A @ qp.A.T, qp.b)  # eq. 26
    np.testing.assert_allclose(sol.x, pinv, atol=1e-8)
    np.testing.assert_allclose(sol.x, np.linalg.pinv(qp.A) @ qp.b, atol=1e-8)


@pytest.mark.parametrize("backend", BACKENDS)
def test_solve_without_any_bounds(backend):
    qp = equality_problem(seed=1, m=6, n=7, box=np.inf)
    sol = solve_mod.solve(qp, backend)
    np.testing.assert_allclose(sol.x, np.linalg.pinv(qp.A) @ qp.b, atol=1e-8)
    assert sol.equality_residual <= 1e-9


@pytest.mark.parametrize("backend", BACKENDS)
def test_solve_with_weights(backend):
    w = np.linspace(0.5, 3.0, 14)
    qp = equality_problem(seed=2, weights=w)
    sol = solve_mod.solve(qp, backend)
    np.testing.assert_allclose(sol.x, min_weighted_norm(qp.A, qp.b, w), atol=1e-8)
    assert sol.equality_residual <= 1e-9


@pytest.mark.parametrize("backend", BACKENDS)
def test_solve_with_active_bounds_satisfies_kkt(backend):
    qp = equality_problem(seed=3)
    free = np.linalg.pinv(qp.A) @ qp.b
    # Between the smallest feasible box (a linear program) and the free optimum's size:
    # feasible, and it cuts the largest components off.
    n = free.size
    lp = scipy.optimize.linprog(
        np.r_[np.zeros(n), 1.0],
        A_ub=np.block([[np.eye(n), -np.ones((n, 1))], [-np.eye(n), -np.ones((n, 1))]]),
        b_ub=np.zeros(2 * n), A_eq=np.c_[qp.A, np.zeros(qp.b.size)], b_eq=qp.b,
        bounds=[(None, None)] * n + [(0, None)])
    assert lp.status == 0 and lp.x[-1] < np.abs(free).max()
    cap = 0.5 * (lp.x[-1] + np.abs(free).max())
    qp.lb[:] = -cap
    qp.ub[:] = cap
    sol = solve_mod.solve(qp, backend)
    x = sol.x
    assert sol.equality_residual <= 1e-9
    assert np.all(x <= cap + 1e-9) and np.all(x >= -cap - 1e-9)
    active = np.abs(np.abs(x) - cap) < 1e-7
    assert active.any()
    # KKT: x + Aᵀλ + μ = 0 with μ = 0 off the active set and μ pushing outward on it.
    lam, *_ = np.linalg.lstsq(qp.A[:, ~active].T, -x[~active], rcond=None)
    np.testing.assert_allclose(x[~active] + qp.A[:, ~active].T @ lam, 0.0, atol=1e-6)
    mu = -(x[active] + qp.A[:, active].T @ lam)
    assert np.all(mu * np.sign(x[active]) >= -1e-6)
    # All backends agree with daqp.
    np.testing.assert_allclose(x, solve_mod.solve(qp, "daqp").x, atol=1e-7)


@pytest.mark.parametrize("backend", BACKENDS)
def test_solve_with_inequalities(backend):
    qp = equality_problem(seed=4, m=3, n=6)
    free = np.linalg.pinv(qp.A) @ qp.b
    g = np.ones((1, 6))
    qp.G, qp.h = g, np.array([g[0] @ free - 0.5])  # cuts the unconstrained optimum
    sol = solve_mod.solve(qp, backend)
    assert g[0] @ sol.x <= qp.h[0] + 1e-9
    assert g[0] @ sol.x == pytest.approx(qp.h[0], abs=1e-7)  # active
    assert sol.equality_residual <= 1e-9


@pytest.mark.parametrize("backend", BACKENDS)
def test_infeasible_qp_raises_infeasible_error(backend):
    qp = equality_problem(seed=5)
    qp.b *= 1e3  # far out of the box
    qp.lb[:] = -1e-2
    qp.ub[:] = 1e-2
    with pytest.raises(InfeasibleError) as info:
        solve_mod.solve(qp, backend, step=17)
    assert info.value.step == 17
    assert isinstance(info.value, KdqpError)


def test_unknown_backend():
    with pytest.raises(SolverError) as info:
        solve_mod.solve(equality_problem(), "no-such-solver", step=3)
    assert info.value.status == "unknown_backend"
    assert info.value.backend == "no-such-solver"
    assert info.value.field == "solver.backend"
    assert info.value.step == 3


# -- simulated backend failures --------------------------------------------------------------
def corrupt(monkeypatch, backend, transform=None, fail=False):
    """Make the backend's first answer ``transform(x)`` (or a failure), the rest genuine."""
    calls = {"n": 0}
    if backend == "daqp":
        real = daqp.solve

        def fake(*args, **kwargs):
            x, obj, flag, info = real(*args, **kwargs)
            calls["n"] += 1
            if calls["n"] == 1:
                if fail:
                    return x, obj, -3, info
                return transform(np.array(x)), obj, flag, info
            return x, obj, flag, info

        monkeypatch.setattr(daqp, "solve", fake)
    else:
        real_qp = qpsolvers.solve_problem

        def fake_qp(problem, solver, **kwargs):
            sol = real_qp(problem, solver=solver, **kwargs)
            if solver == backend:
                calls["n"] += 1
                if calls["n"] == 1:
                    if fail:
                        sol.found = False
                        sol.x = None
                    else:
                        sol.x = transform(np.array(sol.x))
            return sol

        monkeypatch.setattr(qpsolvers, "solve_problem", fake_qp)
    return calls


@pytest.mark.parametrize("backend", BACKENDS)
def test_backend_returning_nan_is_a_solver_error(monkeypatch, backend):
    calls = corrupt(monkeypatch, backend, lambda x: np.full_like(x, np.nan))
    with pytest.raises(SolverError) as info:
        solve_mod.solve(equality_problem(), backend, step=4)
    assert calls["n"] >= 1
    assert info.value.status == "non_finite"
    assert info.value.backend == backend
    assert info.value.step == 4


@pytest.mark.parametrize("backend", BACKENDS)
def test_backend_returning_a_bad_residual_is_a_solver_error(monkeypatch, backend):
    corrupt(monkeypatch, backend, lambda x: x + 1e-6)
    with pytest.raises(SolverError) as info:
        solve_mod.solve(equality_problem(), backend)
    assert info.value.status == "equality_residual"


@pytest.mark.parametrize("backend", BACKENDS)
def test_backend_violating_bounds_is_a_solver_error(monkeypatch, backend):
    qp = equality_problem(m=3, n=6)
    qp.lb[0] = -1e3
    qp.ub[0] = 1e3
    x_free = np.linalg.pinv(qp.A) @ qp.b
    # A point on the equality's affine set but outside the box.
    null = np.linalg.svd(qp.A)[2][3:]
    bad = x_free + 1e4 * null[0] / np.abs(null[0]).max()

    corrupt(monkeypatch, backend, lambda x: bad)
    with pytest.raises(SolverError) as info:
        solve_mod.solve(qp, backend)
    assert info.value.status == "bound_violation"


@pytest.mark.parametrize("backend", BACKENDS)
def test_backend_finding_nothing_on_a_feasible_qp_is_a_solver_error(monkeypatch, backend):
    corrupt(monkeypatch, backend, fail=True)
    with pytest.raises(SolverError) as info:
        solve_mod.solve(equality_problem(), backend)
    assert info.value.status == "not_found"


@pytest.mark.parametrize("backend", [b for b in BACKENDS if b != "daqp"])
def test_backend_exception_is_wrapped(monkeypatch, backend):
    def boom(*args, **kwargs):
        raise RuntimeError("segfault avoided")

    monkeypatch.setattr(qpsolvers, "solve_problem", boom)
    with pytest.raises(SolverError) as info:
        solve_mod.solve(equality_problem(), backend)
    assert info.value.status == "exception"
    assert "segfault avoided" in str(info.value)


def test_check_reports_each_failure():
    qp = equality_problem(m=3, n=6)
    x = np.linalg.pinv(qp.A) @ qp.b
    assert solve_mod.check(qp, x, 1e-9)[0] is None
    assert solve_mod.check(qp, x * np.nan, 1e-9)[0] == "non_finite"
    assert solve_mod.check(qp, x + 1e-3, 1e-9)[0] == "equality_residual"
    qp.G, qp.h = np.ones((1, 6)), np.array([x.sum() - 1.0])
    assert solve_mod.check(qp, x, 1e-9)[0] == "inequality_violation"


# -- build_qp ------------------------------------------------------------------------------
def context(n_vars: int | None = None) -> StepContext:
    robots = [robot_from_spec(roboturb("a"), "robots[0]"),
              robot_from_spec(roboturb("b", Pose(position=[1.5, 0, 0])), "robots[1]")]
    q = np.linspace(-0.3, 0.4, 14)
    kin = [r.kinematics(q[7 * i: 7 * i + 7]) for i, r in enumerate(robots)]
    return StepContext(robots, q, [k[1] for k in kin], [k[0] for k in kin], 0.01,
                       14 if n_vars is None else n_vars, [slice(0, 7), slice(7, 14)])


class Box(Constraint):
    def __init__(self, lb, ub):
        self.lb, self.ub = np.asarray(lb, float), np.asarray(ub, float)

    def bounds(self, ctx):
        return Bounds(self.lb, self.ub)


class Rows(Constraint):
    def __init__(self, g, h, labels=None):
        self.g, self.h, self._labels = np.asarray(g, float), np.asarray(h, float), labels

    def inequalities(self, ctx):
        return Inequalities(self.g, self.h)

    def labels(self, ctx):
        return self._labels


class Quadratic(Objective):
    def __init__(self, p, c):
        self.p, self.c = np.asarray(p, float), np.asarray(c, float)

    def cost(self, ctx):
        return Cost(self.p.copy(), self.c.copy())


def test_build_qp_stacks_terms():
    ctx = context(n_vars=3)
    rng = np.random.default_rng(0)
    p1, p2 = np.diag([1.0, 2.0, 3.0]), np.full((3, 3), 0.5)
    c1, c2 = rng.normal(size=3), rng.normal(size=3)
    g1, g2 = rng.normal(size=(2, 3)), rng.normal(size=(1, 3))
    a_eq, b_eq = rng.normal(size=(1, 3)), rng.normal(size=1)
    qp = build_qp(ctx, [Quadratic(p1, c1), Quadratic(p2, c2)],
                  [Box([-1, -np.inf, -2], [1, 5, np.inf]), Box([-3, -4, -1], [0.5, np.inf, 2]),
                   Rows(g1, [1.0, 2.0], ["r1", "r2"]), Rows(np.zeros((0, 3)), np.zeros(0)),
                   Rows(g2, [3.0])],
                  a_eq, b_eq)
    np.testing.assert_array_equal(qp.P, p1 + p2)
    np.testing.assert_array_equal(qp.c, c1 + c2)
    np.testing.assert_array_equal(qp.lb, [-1, -4, -1])  # intersection of the boxes
    np.testing.assert_array_equal(qp.ub, [0.5, 5, 2])
    np.testing.assert_array_equal(qp.G, np.vstack([g1, g2]))
    np.testing.assert_array_equal(qp.h, [1.0, 2.0, 3.0])
    assert qp.labels == ["r1", "r2", "Rows"]  # default label: the class name
    assert qp.A is a_eq and qp.b is b_eq


def test_build_qp_without_terms():
    ctx = context(n_vars=4)
    qp = build_qp(ctx, [], [], np.zeros((0, 4)), np.zeros(0))
    np.testing.assert_array_equal(qp.P, np.zeros((4, 4)))
    np.testing.assert_array_equal(qp.c, np.zeros(4))
    assert np.all(qp.lb == -np.inf) and np.all(qp.ub == np.inf)
    assert qp.G is None and qp.h is None and qp.labels == []


class Counting(Quadratic):
    """A quadratic term that counts its evaluations."""

    def __init__(self, p, c, constant):
        super().__init__(p, c)
        self.constant = constant
        self.calls = 0

    def cost(self, ctx):
        self.calls += 1
        return super().cost(ctx)


class CountingBox(Box):
    def __init__(self, lb, ub, constant):
        super().__init__(lb, ub)
        self.constant = constant
        self.calls = 0

    def bounds(self, ctx):
        self.calls += 1
        return super().bounds(ctx)


def test_builder_evaluates_constant_terms_once_and_matches_build_qp():
    from kdqp.constraints import PositionLimit, VelocityLimit
    from kdqp.objectives import SpeedNorm

    rng = np.random.default_rng(1)
    fixed = Counting(np.diag([1.0, 2.0, 3.0]), rng.normal(size=3), constant=True)
    varying = Counting(np.full((3, 3), 0.5), rng.normal(size=3), constant=False)
    fixed_box = CountingBox([-1, -2, -3], [1, 2, 3], constant=True)
    varying_box = CountingBox([-0.5, -5, -1], [5, 1.5, 0.2], constant=False)
    builder = QPBuilder([fixed, varying], [fixed_box, varying_box, Rows(rng.normal(size=(1, 3)),
                                                                        [1.0])])
    ctx = context(n_vars=3)
    a_eq, b_eq = rng.normal(size=(1, 3)), rng.normal(size=1)
    for _ in range(3):
        qp = builder.build(ctx, a_eq, b_eq)
        ref = build_qp(ctx, [fixed, varying], [fixed_box, varying_box, builder.constraints[2]],
                       a_eq, b_eq)
        for name in ("P", "c", "lb", "ub", "G", "h"):
            np.testing.assert_array_equal(getattr(qp, name), getattr(ref, name))
    # 1 (builder) + 3 (each build_qp builds afresh) evaluations of the constant terms
    assert fixed.calls == 4 and fixed_box.calls == 4
    assert varying.calls == 6 and varying_box.calls == 6
    # The real limit terms: speed limits constant, position limits follow q.
    assert VelocityLimit.constant and SpeedNorm.constant and not PositionLimit.constant
    full = context()
    limits = QPBuilder([SpeedNorm(np.ones(14))], [VelocityLimit(), PositionLimit(0.9)])
    first = limits.build(full, np.zeros((0, 14)), np.zeros(0))
    upper = full.joint_limits()[1]
    near = np.where(np.isfinite(upper), upper - 1e-4, full.q)  # the position limits bind
    moved = StepContext(full.robots, near, full.screws, full.tools, full.dt, 14,
                        full.robot_slices)
    second = limits.build(moved, np.zeros((0, 14)), np.zeros(0))
    for got, c in ((first, full), (second, moved)):
        ref = build_qp(c, [SpeedNorm(np.ones(14))], [VelocityLimit(), PositionLimit(0.9)],
                       np.zeros((0, 14)), np.zeros(0))
        np.testing.assert_array_equal(got.lb, ref.lb)
        np.testing.assert_array_equal(got.ub, ref.ub)
    assert not np.array_equal(first.ub, second.ub)


@pytest.mark.parametrize("backend", BACKENDS)
def test_solving_leaves_the_builders_shared_arrays_unchanged(backend):
    """Built QPs share P, c, lb, ub between steps: no backend may write to them."""
    from kdqp.constraints import VelocityLimit
    from kdqp.objectives import SpeedNorm

    ctx = context()
    builder = QPBuilder([SpeedNorm(np.linspace(1.0, 2.0, 14))], [VelocityLimit()])
    rng = np.random.default_rng(2)
    qp = builder.build(ctx, rng.normal(size=(6, 14)), 0.1 * rng.normal(size=6))
    before = [x.copy() for x in (qp.P, qp.c, qp.lb, qp.ub)]
    solve_mod.solve(qp, backend)
    again = builder.build(ctx, qp.A, qp.b)
    assert again.P is qp.P
    for arr, ref in zip((again.P, again.c, again.lb, again.ub), before, strict=True):
        np.testing.assert_array_equal(arr, ref)


def test_step_context_counts():
    ctx = context(n_vars=20)
    assert ctx.n_joints == 14
    assert ctx.n_vars == 20


# -- the paper's step QP -------------------------------------------------------------------
def paper_step_problem(t: float = 0.7) -> tuple[QuadraticProgram, np.ndarray]:
    """N_s q̇_s = −N_p q̇_p of the paper's network (eq. 22–25) at a bent configuration."""
    from kdqp.network import CouplingGraph, Edge, split
    from kdqp.virtual_chains import VirtualChain

    left = robot_from_spec(roboturb("left", Pose(position=[0.35, -0.3, 0.0])), "robots[0]")
    right = robot_from_spec(roboturb("right", Pose(position=[1.65, -0.3, 0.0],
                                                    quat_xyzw=[0, 0, 1, 0])), "robots[1]")
    q = np.array([0.05, 0.3, 0.6, -1.1, 0.2, 0.4, -0.3])
    t1, s1 = left.kinematics(q)
    t2, s2 = right.kinematics(-q)
    cv = VirtualChain("3P3R")
    d_cv1 = cv.columns(t1)
    rel = np.linalg.inv(t2) @ t1
    d_cv2 = cv.columns_in_world(t2, rel)
    graph = CouplingGraph([Edge("R1", "ground", "t1", 7), Edge("CV1", "ground", "t1", 6, True),
                           Edge("R2", "ground", "t2", 7), Edge("CV2", "t2", "t1", 6, True)])
    n = graph.network_matrix([s1, d_cv1, s2, d_cv2])
    primary = np.zeros(26, dtype=bool)
    primary[7:13] = primary[20:26] = True
    n_s, n_p = split(n, primary)
    qd_p = np.zeros(12)
    qd_p[:2] = [0.1 * np.cos(t), 0.01]  # eq. 28
    b = -n_p @ qd_p
    vmax = np.concatenate([left.max_velocity, right.max_velocity])
    qp = QuadraticProgram(np.eye(14), np.zeros(14), n_s, b, -vmax, vmax)
    return qp, n_s.T @ np.linalg.solve(n_s @ n_s.T, b)


@pytest.mark.parametrize("backend", BACKENDS)
def test_paper_step_equals_eq_26(backend):
    for t in (0.0, 0.7, 2.0):
        qp, pinv = paper_step_problem(t)
        assert np.all(np.abs(pinv) < qp.ub)  # no bound active
        sol = solve_mod.solve(qp, backend)
        assert sol.equality_residual <= 1e-9
        np.testing.assert_allclose(sol.x, pinv, atol=1e-9)
