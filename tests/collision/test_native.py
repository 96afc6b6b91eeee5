"""The C kernels of the collision phase (``kdqp.collision._native``) against the numpy path.

Every comparison runs the same inputs through both paths (models built with
``kernels="numpy"`` and ``"native"``, or the process-wide choice of :mod:`kdqp.kernels`
switched around free functions) and asks for the same rows in the same order and
the same numbers to 1e-12: batched segment–segment and segment–box queries on random and
degenerate inputs (points, parallel and axis-aligned segments, coincident cores,
segments meeting boxes), and whole steps of a scene with every shape kind (capsules,
spheres, boxes, a cylinder, a mesh, a carried box) at random joint values, with the
extra rows of near-parallel contacts; then whole plans. A spy checks that the switch
really selects the path, so that agreement is not the C path compared with itself.
"""

from __future__ import annotations

import subprocess
import sys
from collections.abc import Callable
from typing import Any

import numpy as np
import pytest

import kdqp
import tests.test_kernels as seam
from kdqp import kernels
from kdqp.collision import build_model, native
from kdqp.collision import distance as cdist
from kdqp.collision.damper import VelocityDamper
from kdqp.collision.distance import polish_pair, shape_distance, swept_box, swept_segments
from kdqp.collision.geometry import CollisionError, CollisionShape, make_shape
from kdqp.collision.model import (
    GENERIC,
    SWEPT_BOX,
    SWEPT_SWEPT,
    CollisionModel,
    StepDistances,
)
from kdqp.compile import compile_request
from kdqp.diagnostics import clearance_along
from kdqp.scenes import bench_obstacles, scene_request
from kdqp.schemas import parse_request
from kdqp.se3 import Array, rotation_about
from kdqp.system import System
from kdqp.terms import StepContext
from tests.conftest import scene_of

TOL = 1e-12
#: Generic pairs: from poses that differ by rounding (C and numpy 4×4 products), through
#: fcl and the cylinder polish (C or numpy); a polished witness is only defined to
#: ~1e-12 where the distance varies slowly along the surfaces.
GENERIC_TOL = 1e-9
#: Closest points of long shapes side by side at a small angle θ lie in a valley of the
#: pair distance that is flat to O(θ²) along the axes: rounding moves them by ~1e-16/θ²
#: (~1e-11 m at 0.1°) while the distance agrees to 1e-15.
WITNESS_TOL = 1e-10
FIELDS = ("distance", "point_a", "point_b", "normal", "local_a", "rows")
#: The two paths, for ``kernel_path``.
PATHS = seam.PATHS
#: Run a test on the numpy path and on the C kernels (the process-wide choice; imported by
#: the other collision test modules), and ``run(f)`` → ``(f() on numpy, f() on native)``.
kernel_path = seam.kernel_path
both = seam.both
#: The C module, whatever the process-wide choice.
LIB = kernels.collision_extension("native")


def test_the_collision_extension_is_built() -> None:
    """The package builds kdqp.collision._native (gcc is on every machine it targets);
    the numpy path is chosen explicitly (``kernel_path``, ``kernels="numpy"``)."""
    assert native.available() and LIB is not None


class Twin:
    """The same collision model built for numpy and for the C kernels; calling it gives
    the one of the process-wide choice (the path ``both`` is running)."""

    def __init__(self, build: Callable[[], CollisionModel]) -> None:
        with kernels.use("numpy"):
            self.numpy = build()
        with kernels.use("native"):
            self.native = build()
        assert self.numpy.native is None and self.native.native is LIB

    def __call__(self) -> CollisionModel:
        return self.native if kernels.default() == "native" else self.numpy


def _close(a: tuple[Array, ...], b: tuple[Array, ...], tol: float = TOL) -> None:
    assert len(a) == len(b)
    for x, y in zip(a, b, strict=True):
        assert x.shape == y.shape
        fin = np.isfinite(x)
        np.testing.assert_array_equal(fin, np.isfinite(y))
        np.testing.assert_array_equal(x[~fin], y[~fin])  # inf breakpoints inside the box
        np.testing.assert_allclose(y[fin], x[fin], rtol=0, atol=tol)


# -- batched kernels --------------------------------------------------------------------
def _segment_inputs(rng: np.random.Generator, m: int) -> tuple[Array, ...]:
    a0, b0 = rng.normal(size=(m, 3)), rng.normal(size=(m, 3))
    a1 = a0 + rng.normal(scale=0.6, size=(m, 3))
    b1 = b0 + rng.normal(scale=0.6, size=(m, 3))
    a1[:40] = a0[:40]  # spheres
    b1[20:60] = b0[20:60]
    b1[100:140] = b0[100:140] + (a1 - a0)[100:140] * rng.uniform(-2, 2, size=(40, 1))
    b0[140:160] = a0[140:160] + 0.3 * (a1 - a0)[140:160]  # crossing segments: core 0
    b1[140:160] = b0[140:160] + rng.normal(size=(20, 3))
    b0[160:170], b1[160:170] = a0[160:170], a1[160:170]  # the same segment
    b0[170:180] = b1[170:180] = a0[170:180]  # a point on the segment's end
    b0[180:190], b1[180:190] = a1[180:190], a0[180:190]  # reversed
    a1[190:200] = a0[190:200]  # coincident points
    b0[190:200] = b1[190:200] = a0[190:200]
    ra, rb = rng.uniform(0.0, 0.1, size=m), rng.uniform(0.0, 0.1, size=m)
    return a0, a1, ra, b0, b1, rb


def test_segment_kernel_matches_numpy(both: Any) -> None:
    args = _segment_inputs(np.random.default_rng(0), 600)
    ref, got = both(lambda: swept_segments(*args, params=True))
    _close(ref, got)
    d, pa, pb, n = got[:4]
    assert np.all(np.abs(np.linalg.norm(n, axis=1) - 1.0) < 1e-12)
    np.testing.assert_allclose(pb - pa, d[:, None] * n, atol=1e-12)
    assert np.all(d[140:160] < 0.0) and np.all(d[190:200] == -(args[2] + args[5])[190:200])


def test_segment_kernel_without_params_and_single_pair(both: Any) -> None:
    a = np.array([[0.0, 0, 0]])
    b = np.array([[1.0, 2, 2]])
    ref, got = both(lambda: swept_segments(a, a, np.array([0.5]), b, b, np.array([1.0])))
    assert len(got) == 4
    _close(ref, got)
    assert got[0][0] == pytest.approx(1.5)


def _box_inputs(rng: np.random.Generator, m: int) -> tuple[Array, ...]:
    half = rng.uniform(0.05, 0.5, size=(m, 3))
    a0 = rng.normal(scale=0.8, size=(m, 3))
    a1 = a0 + rng.normal(scale=0.5, size=(m, 3))
    a1[:30] = a0[:30]  # spheres
    a1[30:60, 1:] = a0[30:60, 1:]  # parallel to x
    a1[60:80, :2] = a0[60:80, :2]  # parallel to z
    a0[80:120] *= 0.1  # starting inside the box: the separating-axis depth
    a0[120:130] = 0.3 * half[120:130]  # spheres inside
    a1[120:130] = a0[120:130]
    a0[130:140, 0] = half[130:140, 0]  # starting on a face
    a0[140:150] = half[140:150]  # starting at a corner
    r = rng.uniform(0.0, 0.05, size=m)
    return a0, a1, r, half


def test_box_kernel_matches_numpy(both: Any) -> None:
    a0, a1, r, half = _box_inputs(np.random.default_rng(1), 400)
    ref, got = both(lambda: swept_box(a0, a1, r, half, features=True))
    _close(ref, got)
    d = got[0]
    assert np.sum(d < 0.0) >= 40  # the penetration branch was exercised
    plain_ref, plain = both(lambda: swept_box(a0, a1, r, half))
    assert len(plain) == 4
    _close(plain_ref, plain)
    _close(got[:4], plain, tol=0.0)


def test_kernels_take_views_and_other_dtypes(both: Any) -> None:
    """Non-contiguous and integer inputs are converted, as numpy takes them."""
    rng = np.random.default_rng(2)
    big = rng.normal(size=(50, 6))
    ends = np.round(big * 4)
    ra = np.full(50, 0.1)
    ref, got = both(lambda: swept_segments(big[:, :3], big[:, 3:], ra, ends[:, :3].astype(int),
                                           ends[:, 3:].astype(int), ra))
    _close(ref, got)
    half = np.full((50, 3), 0.4)
    ref, got = both(lambda: swept_box(big[:, :3], big[:, 3:], ra, half))
    _close(ref, got)


def test_kernels_check_buffer_sizes() -> None:
    lib = LIB
    assert lib is not None
    m = np.zeros((3, 3))
    r = np.zeros(3)
    outs = [np.empty(3), np.empty((3, 3)), np.empty((3, 3)), np.empty((3, 3)), np.empty(3),
            np.empty(3)]
    lib.segments(m, m, r, m, m, r, *outs)
    with pytest.raises(ValueError, match="b1"):
        lib.segments(m, m, r, m, np.zeros((2, 3)), r, *outs)
    with pytest.raises(ValueError, match="pa"):
        lib.segments(m, m, r, m, m, r, outs[0], np.empty((2, 3)), *outs[2:])
    with pytest.raises(ValueError, match="fd"):
        lib.segment_box(m, m, r, m, np.empty(3), *(np.empty((3, 3)) for _ in range(3)),
                        np.empty(3), np.empty((3, 7)), *(np.empty((3, 8, 3)) for _ in range(3)),
                        np.empty((3, 8)))
    with pytest.raises(ValueError, match="float64"):
        lib.place([np.zeros((2, 4, 4), dtype=np.float32)], np.zeros(1, dtype=np.int64),
                  np.zeros(1, dtype=np.int64), np.zeros(16), np.zeros(16))
    with pytest.raises(IndexError, match="out of range"):
        lib.place([np.zeros((2, 4, 4))], np.zeros(1, dtype=np.int64),
                  np.full(1, 2, dtype=np.int64), np.zeros(16), np.zeros(16))


def test_broadcast_radii_stay_on_numpy(both: Any) -> None:
    """Shapes the kernels do not take (a radius broadcast over the batch) keep working."""
    args = list(_segment_inputs(np.random.default_rng(3), 200))
    args[2] = np.array([0.05])
    ref, got = both(lambda: swept_segments(*args))
    _close(ref, got, tol=0.0)


# -- whole steps ------------------------------------------------------------------------
def busy_request(safety: float = 0.01, influence: float = 0.3) -> dict[str, Any]:
    """The bench scene plus a cylinder, a mesh, a tilted box and a box on the object."""
    obstacles = [*bench_obstacles(),
                 {"name": "drum", "shape": {"type": "cylinder", "radius": 0.04, "length": 0.4},
                  "pose": {"position": [1.33, -0.47, 0.0]}},
                 {"name": "wedge", "shape": {"type": "mesh", "vertices": [
                     [0, 0, 0], [0.1, 0, 0], [0, 0.1, 0], [0, 0, 0.1]]},
                  "pose": {"position": [1.0, -0.2, -0.15]}},
                 {"name": "crate", "shape": {"type": "box", "size": [0.1, 0.1, 0.1]},
                  "pose": {"position": [1.0, -0.42, -0.05],
                           "quat_xyzw": [0.1749, 0.1749, 0.0, 0.9689]}}]
    req = scene_request("qp", obstacles)
    req["task"]["object_links"] = [{"name": "part", "after_joint": 0,
                                    "shape": {"type": "box", "size": [0.3, 0.08, 0.04]}}]
    req["collision"] = {"influence_distance": influence, "safety_distance": safety}
    return req


def _context(system: System, q: Array, step: int = 0) -> StepContext:
    slices, start = [], 0
    for r in system.robots:
        slices.append(slice(start, start + r.dof))
        start += r.dof
    kin = [r.kinematics_with_bodies(q[sl]) for r, sl in zip(system.robots, slices, strict=True)]
    return StepContext(system.robots, q, [k[1] for k in kin], [k[0] for k in kin], 0.01,
                       start + system.n_free + 2, slices, step, [k[2] for k in kin])


def _model(req: dict[str, Any], **kw: Any) -> tuple[CollisionModel, System]:
    r = parse_request(req)
    system = compile_request(r).system
    return build_model(*scene_of(r), **kw), system


def _twin(req: dict[str, Any], **kw: Any) -> tuple[Twin, System]:
    """A :class:`Twin` of :func:`_model`'s model."""
    system = _model(req, **kw)[1]
    return Twin(lambda: _model(req, **kw)[0]), system


def _step(model: CollisionModel, ctx: StepContext) -> StepDistances:
    model._cache_key = None
    return model.evaluate(ctx)


def _same_step(ref: StepDistances, got: StepDistances, model: CollisionModel) -> None:
    """The same rows in the same order; capsule and capsule–box rows (the kernels) to
    :data:`TOL`, the other pairs (the shared generic code: fcl + polish, polytopes) to
    :data:`GENERIC_TOL`."""
    np.testing.assert_array_equal(got.pairs, ref.pairs)
    np.testing.assert_array_equal(got.sub, ref.sub)
    generic = model.kind[got.pairs] == GENERIC
    for rows, tol in ((~generic, TOL), (generic, GENERIC_TOL)):
        _close(tuple(getattr(ref, f)[rows] for f in FIELDS),
               tuple(getattr(got, f)[rows] for f in FIELDS), tol)
    tol = GENERIC_TOL if np.any(model.kind == GENERIC) else TOL
    assert got.lower_bound == pytest.approx(ref.lower_bound, abs=tol, rel=0)


@pytest.mark.parametrize(("safety", "influence"), [(0.01, 0.3), (0.1, 0.3), (0.01, 0.06)])
def test_steps_match_numpy_at_random_configurations(both: Any, safety: float,
                                                     influence: float) -> None:
    """Every shape kind, penetrations, (with a large d_s) many extra rows, (with a small
    d_i) generic candidates beyond d_i dropped."""
    twin, system = _twin(busy_request(safety=safety, influence=influence))
    model = twin.native
    rng = np.random.default_rng(5)
    subs: dict[int, set[int]] = {SWEPT_SWEPT: set(), SWEPT_BOX: set(), GENERIC: set()}
    rows = negative = dropped = 0
    for k in range(60):
        q = rng.uniform(-1.2, 1.2, size=14) * (k % 3) / 2
        ctx = _context(system, q, step=k)
        ref, got = both(lambda ctx=ctx: _step(twin(), ctx))
        _same_step(ref, got, model)
        for p, s in zip(got.pairs, got.sub, strict=True):
            subs[int(model.kind[p])].add(int(s))
        rows += got.pairs.size
        negative += int(np.sum(got.distance < 0.0))
        cand, _ = model.broad_phase(model.poses)
        dropped += len(set(cand[model.kind[cand] == GENERIC].tolist())
                       - set(got.pairs.tolist()))
    assert rows > (300 if influence > 0.1 else 100) and negative > 10
    assert subs[GENERIC] == {0} and dropped > 0
    if safety > 0.05:
        assert subs[SWEPT_SWEPT] == {0, 1, 2, 3, 4}
        assert {0, 1} <= subs[SWEPT_BOX] and len(subs[SWEPT_BOX]) >= 5


def test_steps_match_numpy_along_a_plan(both: Any) -> None:
    """The states of the bench plan, with a small d_i: rows, or the lower bound when no
    pair is inside d_i."""
    req = scene_request("qp", bench_obstacles())
    out = kdqp.plan(req)
    twin, system = _twin(dict(req, collision={"influence_distance": 0.03}))
    model = twin.native
    qs = np.hstack([np.asarray(r.q) for r in out.robots])
    empty = 0
    for k in range(0, qs.shape[0], 7):
        ctx = _context(system, qs[k], step=k)
        ref, got = both(lambda ctx=ctx: _step(twin(), ctx))
        _same_step(ref, got, model)
        empty += int(got.pairs.size == 0)
        assert np.isfinite(got.lower_bound) == (got.pairs.size == 0)
    assert 0 < empty < qs.shape[0] // 7


def test_lower_bound_of_a_generic_pair_beyond_influence(both: Any) -> None:
    """A capsule–cylinder pair (generic) that the broad phase keeps but that is beyond d_i:
    no row, and the bound is its exact distance on both paths."""
    req = scene_request("qp", [{"name": "drum", "shape": {"type": "cylinder", "radius": 0.04,
                                                          "length": 0.4},
                                "pose": {"position": [0.75, -0.35, 0.0]}}])
    req["collision"] = {"influence_distance": 0.1}
    full, system = _model(req)
    link = next(k for k, e in enumerate(full.elements) if e.name == "left/l4")
    drum = next(k for k, e in enumerate(full.elements) if e.name == "drum")
    twin = Twin(lambda: CollisionModel(full.robots, full.elements, [(link, drum)], 0.1))
    model = twin.native
    assert model.kind.tolist() == [GENERIC]
    rng = np.random.default_rng(9)
    found = 0
    for k in range(40):
        ctx = _context(system, rng.uniform(-0.6, 0.6, size=14), step=k)
        ref, got = both(lambda ctx=ctx: _step(twin(), ctx))
        _same_step(ref, got, model)
        cand, _ = model.broad_phase(model.poses)
        if cand.size and not got.pairs.size:
            found += 1
            w = full.elements[link].shape, full.elements[drum].shape
            exact = shape_distance(w[0], model.poses[link], w[1], model.poses[drum])
            assert 0.1 < got.lower_bound == pytest.approx(exact.distance, abs=GENERIC_TOL)
    assert found >= 3


def test_place_and_broad_phase_match_numpy(both: Any) -> None:
    twin, system = _twin(busy_request())
    rng = np.random.default_rng(6)
    for _ in range(10):
        ctx = _context(system, rng.uniform(-1, 1, size=14))
        poses, got = both(lambda ctx=ctx: twin().place(list(ctx.bodies),
                                                       list(ctx.tools)).copy())
        _close((poses,), (got,), tol=1e-15)
        ref_bp, got_bp = both(lambda poses=poses: twin().broad_phase(poses))
        np.testing.assert_array_equal(got_bp[0], ref_bp[0])
        _close(ref_bp[1:], got_bp[1:], tol=1e-14)  # squared gaps up to ~3 m²


def test_rows_match_numpy_with_shifted_slices(both: Any) -> None:
    """Robot columns after free variables (a slice not starting at 0), extra columns."""
    twin, system = _twin(busy_request(safety=0.1))
    q = np.random.default_rng(7).uniform(-0.5, 0.5, size=14)
    ctx = _context(system, q)
    dist = twin.native.distances(list(ctx.bodies), list(ctx.tools))
    slices = [slice(3, 10), slice(10, 17)]
    ref, got = both(lambda: twin().rate_rows(dist, list(ctx.screws), 20, slices))
    assert got.shape == (dist.pairs.size, 20) and dist.pairs.size > 5
    assert np.all(got[:, :3] == 0.0) and np.all(got[:, 17:] == 0.0)
    assert np.any(got[:, 3:17] != 0.0)
    _close((ref,), (got,))


def test_unlimited_influence_matches_numpy(both: Any) -> None:
    """d_i = inf (as in clearance_along): every pair exact, the bound is never needed."""
    twin, system = _twin(busy_request(), influence_distance=np.inf)
    model = twin.native
    rng = np.random.default_rng(8)
    for k in range(10):
        ctx = _context(system, rng.uniform(-1, 1, size=14), step=k)
        ref, got = both(lambda ctx=ctx: _step(twin(), ctx))
        _same_step(ref, got, model)
        assert np.sum(got.sub == 0) == len(model.pairs)


def test_non_finite_joints_raise_on_both_paths(both: Any) -> None:
    twin, system = _twin(busy_request())
    q = np.zeros(14)
    q[3] = np.nan
    ctx = _context(system, q)

    def run() -> str:
        with pytest.raises(CollisionError, match="non-finite") as info:
            _step(twin(), ctx)
        return str(info.value)

    ref, got = both(run)
    assert ref == got


def test_choice_selects_the_path(monkeypatch: pytest.MonkeyPatch) -> None:
    """A numpy model calls no kernel; a native one calls them (no silent fallback), and so
    do the free functions with ``kernels=``."""
    calls: list[str] = []

    class Spy:
        def __getattr__(self, name: str) -> Any:
            calls.append(name)
            return getattr(LIB, name)

    twin, system = _twin(busy_request())
    ctx = _context(system, np.full(14, 0.3))
    monkeypatch.setattr(twin.native._step, "_lib", Spy())
    monkeypatch.setattr(cdist.shape_kernels("native"), "_lib", Spy())
    ref = _step(twin.numpy, ctx)
    assert calls == [] and ref.pairs.size
    got = _step(twin.native, ctx)
    assert {"place", "exact", "rows", "polish", "core"} <= set(calls)
    _same_step(ref, got, twin.native)
    calls.clear()
    shapes = [e.shape for e in twin.native.elements]
    cyl = next(s for s in shapes if s.kind == "cylinder")
    box = next(s for s in shapes if s.kind == "box")
    far = np.eye(4)
    far[0, 3] = 1.0
    ref_w = shape_distance(cyl, np.eye(4), box, far, kernels="numpy")
    assert calls == []
    got_w = shape_distance(cyl, np.eye(4), box, far, kernels="native")
    assert calls == ["polish"]
    assert got_w.distance == pytest.approx(ref_w.distance, abs=TOL)


def test_damper_bounds_match_numpy_over_consecutive_steps(both: Any) -> None:
    """Rows G, bounds h (with the second-order term of the previous step's rows) and the
    step's clearance record over the consecutive states of a plan, also with a jump in q."""
    req = scene_request("qp", bench_obstacles())
    out = kdqp.plan(req)
    twin, system = _twin(req)
    r = parse_request(req)
    qs = _qs(out)
    qs[300:] += 1e-3 * np.sin(np.arange(14))  # unpredicted drops, jumps, new rows

    def run() -> tuple[list[Array], list[Array], Any, int]:
        model = twin()
        damper = VelocityDamper(model, r.collision.safety_distance, r.collision.gain)
        gs, hs, curvature = [], [], 0
        for k in range(0, 600):
            model._cache_key = None
            g, h = damper.inequalities(_context(system, qs[k], step=k))
            # the same bounds without the second-order term: the difference is ê
            bare = damper.share(0.01) * (model.evaluate(_context(system, qs[k], step=k))
                                         .distance - damper.d_s) / 0.01
            curvature += int(np.sum(np.abs(h - bare) > 1e-9))
            gs.append(g)
            hs.append(h)
        return gs, hs, damper.diagnose(_context(system, qs[599], step=599)), curvature

    ref, got = both(run)
    for a, b in zip(ref[0] + ref[1], got[0] + got[1], strict=True):
        _close((a,), (b,))
    assert got[2].pair == ref[2].pair is not None
    assert got[2].rows == ref[2].rows > 0
    assert got[2].clearance == pytest.approx(ref[2].clearance, abs=TOL)
    assert got[3] == ref[3] > 50  # rows with a second-order term, on both paths


def test_damper_bounds_match_numpy_on_synthetic_rows(both: Any,
                                                     monkeypatch: pytest.MonkeyPatch) -> None:
    """Distances fed to the damper directly: every pair kind and row kind (capsule ends,
    every capsule–box breakpoint), rows appearing and vanishing, curvature drops, feature
    switches beyond SWITCH_LIMIT and witness jumps."""
    twin, system = _twin(scene_request("qp", bench_obstacles()))
    model = twin.native
    r = parse_request(scene_request("qp", bench_obstacles()))
    ss = np.flatnonzero(model.kind == SWEPT_SWEPT)[:6]
    sb = np.flatnonzero(model.kind == SWEPT_BOX)[:4]
    keys = [(int(p), s) for p in ss for s in range(5)] + [(int(p), s) for p in sb
                                                          for s in range(9)]
    rng = np.random.default_rng(12)
    n_vars, steps = 16, 80
    q = np.cumsum(rng.normal(scale=1e-3, size=(steps, 14)), axis=0)
    present = rng.uniform(size=(steps, len(keys))) < 0.85
    d = np.empty((steps, len(keys)))
    d[0] = rng.uniform(0.0, 0.1, size=len(keys))
    jac = rng.normal(size=(steps, len(keys), n_vars))
    local = np.cumsum(rng.normal(scale=1e-3, size=(steps, len(keys), 3)), axis=0)
    local[rng.uniform(size=(steps, len(keys))) < 0.05] += 0.01  # witness jumps
    for k in range(1, steps):
        noise = rng.choice([-1e-5, -5e-4, 1e-5, -2e-6], size=len(keys))
        d[k] = d[k - 1] + jac[k - 1, :, :14] @ (q[k] - q[k - 1]) + noise
    dists = []
    for k in range(steps):
        i = np.flatnonzero(present[k])
        dists.append(StepDistances(
            np.array([keys[j][0] for j in i], dtype=np.int64), d[k, i], np.zeros((i.size, 3)),
            np.zeros((i.size, 3)), np.zeros((i.size, 3)), jac[k, i], np.inf,
            np.array([keys[j][1] for j in i], dtype=np.int64), local[k, i]))
    for m in (twin.numpy, twin.native):
        monkeypatch.setattr(m, "evaluate", lambda ctx: dists[ctx.step])
    ctxs = [StepContext(system.robots, q[k], [], [], 0.01, n_vars, [slice(0, 7), slice(7, 14)],
                        k) for k in range(steps)]

    def run() -> tuple[list[Array], set[tuple[int, int]]]:
        damper = VelocityDamper(twin(), r.collision.safety_distance, r.collision.gain)
        hs, curved = [], set()
        for k, ctx in enumerate(ctxs):
            h = damper.inequalities(ctx)[1]
            bare = damper.share(0.01) * (dists[k].distance - damper.d_s) / 0.01
            for p, s in zip(dists[k].pairs[h != bare], dists[k].sub[h != bare], strict=True):
                curved.add((int(model.kind[p]), int(s)))
            hs.append(h)
        return hs, curved

    ref, got = both(run)
    for a, b in zip(ref[0], got[0], strict=True):
        _close((a,), (b,))
    # ê only on rows that follow a body point: all capsule rows, box rows 0, 1 and 8.
    material = {(SWEPT_SWEPT, s) for s in range(5)} | {(SWEPT_BOX, s) for s in (0, 1, 8)}
    assert ref[1] == got[1] == material


def _qs(result: kdqp.PlanResult) -> Array:
    return np.hstack([np.asarray(r.q) for r in result.robots])


@pytest.mark.parametrize("request_", [
    pytest.param(lambda: scene_request("qp", bench_obstacles()), id="bench"),
    pytest.param(lambda: scene_request("qp", corrector_iterations=2), id="example"),
    pytest.param(lambda: dict(scene_request("qp"), collision={"repulsion_weight": 0.01}),
                 id="repulsion"),
])
def test_plans_match_numpy(both: Any, request_: Any) -> None:
    """Whole plans with velocity dampers: the same trajectories on both paths."""
    ref, got = both(lambda: kdqp.plan(request_()))
    assert ref.status == got.status == "ok"
    np.testing.assert_allclose(_qs(got), _qs(ref), rtol=0, atol=1e-9)
    assert got.diagnostics.max_task_error_m <= 1e-6


def test_clearance_along_matches_numpy(both: Any) -> None:
    """Every pair at every sample of a pinv plan (capsules, spheres, boxes: the generic
    pairs are covered above, and take long through fcl at every sample)."""
    req = scene_request("pinv", bench_obstacles())
    result = kdqp.plan(req)
    ref, got = both(lambda: clearance_along(req, result))
    np.testing.assert_allclose(got[0], ref[0], rtol=0, atol=TOL)
    assert np.min(got[0]) < 0.0
    differ = [k for k, (a, b) in enumerate(zip(ref[1], got[1], strict=True)) if a != b]
    assert len(differ) < len(ref[1]) // 20
    # A different closest pair only where two pairs tie (links sharing a joint point).
    model, system = _model(req, influence_distance=np.inf)
    qs = _qs(result)
    for k in differ:
        dist = model.distances(*_bodies_tools(system, qs[k]))
        by_name = {model.names[int(p)]: float(d) for p, d, s in zip(
            dist.pairs, dist.distance, dist.sub, strict=True) if s == 0}
        assert by_name[ref[1][k]] == pytest.approx(by_name[got[1][k]], abs=TOL)


def _bodies_tools(system: System, q: Array) -> tuple[list[Array], list[Array]]:
    ctx = _context(system, q)
    return list(ctx.bodies), list(ctx.tools)


def test_missing_extension_falls_back_to_numpy() -> None:
    """Without the extension (import fails) kdqp runs on numpy and says so."""
    code = (
        "import sys\n"
        "sys.modules['kdqp.collision._native'] = None\n"
        "import numpy as np\n"
        "from kdqp.collision import native\n"
        "from kdqp.collision.distance import swept_segments\n"
        "from kdqp import kernels\n"
        "assert not native.available() and native.kernels() is None\n"
        "assert kernels.default() == 'numpy'\n"
        "a = np.zeros((1, 3)); b = np.ones((1, 3)); r = np.zeros(1)\n"
        "print(float(swept_segments(a, a, r, b, b, r)[0][0]))\n"
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                         check=True)
    assert float(out.stdout) == pytest.approx(np.sqrt(3.0))


# -- cylinder pairs (the polish kernel) ------------------------------------------------
def _polish_cases(rng: np.random.Generator) -> list[tuple[CollisionShape, Array,
                                                          CollisionShape, Array]]:
    """Cylinders against every shape the kernel takes, both orders: random poses, and
    long shapes side by side tilted 0.1°–5° (crossing or leaning), 1e-4–1e-2 m apart."""
    cyl = make_shape({"type": "cylinder", "radius": 0.05, "length": 0.6}, "c")
    others = [make_shape({"type": "sphere", "radius": 0.04}, "s"),
              make_shape({"type": "capsule", "radius": 0.04, "length": 0.3}, "k"),
              make_shape({"type": "cylinder", "radius": 0.03, "length": 0.4}, "y"),
              make_shape({"type": "box", "size": [0.06, 0.1, 0.3]}, "b")]
    out = []
    for other in others:
        for k in range(24):
            pa = np.eye(4)
            pa[:3, :3] = rotation_about(rng.normal(size=3), rng.uniform(0, 3))
            pb = np.eye(4)
            if k < 16:
                pb[:3, :3] = rotation_about(rng.normal(size=3), rng.uniform(0, 3))
                pb[:3, 3] = rng.normal(scale=0.25, size=3)
            else:  # beside a, tilted about a's x (crossing) or y (leaning)
                tilt = rotation_about((1, 0, 0) if k % 2 else (0, 1, 0),
                                      np.radians(rng.uniform(0.1, 5.0)))
                pb[:3, :3] = pa[:3, :3] @ tilt
                thick = other.radius if other.kind != "box" else other.half_extents[0]
                lean = 0.0 if k % 2 else 0.2 * np.sin(np.radians(5.0))
                pb[:3, 3] = pa[:3, :3] @ [0.05 + thick + lean + rng.uniform(1e-4, 1e-2), 0.0,
                                          rng.uniform(-0.05, 0.05)]
            out += [(cyl, pa, other, pb), (other, pb, cyl, pa)]
    return out


def test_polish_kernel_matches_numpy(both: Any) -> None:
    """The C polish and the numpy one: the same distance and dual bound to 1e-12 and
    witnesses to :data:`WITNESS_TOL`, from a's origin and from a given start; separated pairs are
    certified on both paths, nearly always after the same number of evaluations (the
    stopping tests compare numbers that differ by rounding)."""
    rng = np.random.default_rng(14)
    cases = _polish_cases(rng)
    certified = same_count = 0
    for a, pa, b, pb in cases:
        start = pb[:3, 3] + rng.normal(scale=0.05, size=3)
        for s0 in (None, start):
            ref, got = both(lambda a=a, pa=pa, b=b, pb=pb, s0=s0: polish_pair(a, pa, b, pb, s0))
            w0, w1 = ref.witness, got.witness
            if w0.distance <= 1e-6:  # shapes that meet: a common point, no direction
                assert w1.distance == pytest.approx(w0.distance, abs=TOL)
                continue
            _close((np.array([w0.distance, ref.dual]),), (np.array([w1.distance, got.dual]),))
            _close((w0.point_a, w0.point_b, w0.normal), (w1.point_a, w1.point_b, w1.normal),
                   WITNESS_TOL)
            assert got.certified and ref.certified
            assert got.evaluations <= 40 and ref.evaluations <= 40
            certified += 1
            same_count += got.evaluations == ref.evaluations
    assert certified > 300 and same_count > 0.9 * certified


def test_cylinder_pairs_match_numpy_through_fcl(both: Any) -> None:
    """shape_distance of cylinder pairs (fcl, then the polish from its witness): the same on
    both paths, penetrating pairs included."""
    rng = np.random.default_rng(15)
    negative = 0
    for a, pa, b, pb in _polish_cases(rng)[::3]:
        pb = pb.copy()
        pb[:3, 3] *= rng.choice([1.0, 0.3])  # some of them meet
        ref, got = both(lambda a=a, pa=pa, b=b, pb=pb: shape_distance(a, pa, b, pb))
        _close((np.array([ref.distance]),), (np.array([got.distance]),))
        _close((ref.point_a, ref.point_b, ref.normal), (got.point_a, got.point_b, got.normal),
               WITNESS_TOL)
        negative += got.distance < 0.0
    assert negative > 5


def test_polish_kernel_checks_its_inputs() -> None:
    lib = LIB
    assert lib is not None
    h, pose, out = np.zeros(3), np.eye(4), np.empty(11)
    far = np.eye(4)
    far[0, 3] = 1.0
    assert lib.polish(3, 0.1, 0.2, h, pose, 0, 0.1, 0.0, h, far, None, out) > 0
    assert out[9] == pytest.approx(0.8)
    with pytest.raises(ValueError, match="shape code"):
        lib.polish(4, 0.1, 0.2, h, pose, 0, 0.1, 0.0, h, far, None, out)
    with pytest.raises(ValueError, match="pose"):
        lib.polish(3, 0.1, 0.2, h, np.eye(3), 0, 0.1, 0.0, h, far, None, out)
    with pytest.raises(ValueError, match="out"):
        lib.polish(3, 0.1, 0.2, h, pose, 0, 0.1, 0.0, h, far, None, np.empty(10))
    with pytest.raises(ValueError, match="start"):
        lib.polish(3, 0.1, 0.2, h, pose, 0, 0.1, 0.0, h, far, np.zeros(2), out)
    nan = far.copy()
    nan[1, 3] = np.nan
    assert lib.polish(3, 0.1, 0.2, h, pose, 0, 0.1, 0.0, h, nan, None, out) == -1
    assert lib.polish(3, 0.1, 0.2, h, pose, 0, 0.1, 0.0, h, far, np.array([np.inf, 0, 0]),
                      out) == -1


# -- polytope cores (box-box, meshes) -------------------------------------------------
def _rot(rng: np.random.Generator) -> Array:
    return rotation_about(rng.normal(size=3), rng.uniform(0.0, np.pi))


def _frame(position: Any, rot: Array | None = None) -> Array:
    out = np.eye(4)
    out[:3, 3] = position
    if rot is not None:
        out[:3, :3] = rot
    return out


def _hull(rng: np.random.Generator, n: int = 30, scale: float = 0.2) -> CollisionShape:
    """A random hull; half of them with all ``n`` points on a sphere (all vertices)."""
    pts = rng.normal(size=(n, 3))
    if rng.uniform() < 0.5:
        pts /= np.linalg.norm(pts, axis=1, keepdims=True)
    return make_shape({"type": "mesh", "vertices": (scale * pts).tolist()}, "m")


def _random_box(rng: np.random.Generator) -> CollisionShape:
    return make_shape({"type": "box", "size": rng.uniform(0.02, 0.8, size=3).tolist()}, "b")


def _core_cases(rng: np.random.Generator) -> list[tuple[CollisionShape, Array, CollisionShape,
                                                        Array]]:
    """Polytope pairs the core kernel takes: random boxes and hulls against boxes, hulls,
    capsules and spheres (both orders), apart and penetrating; then degenerate ones: parallel
    faces (aligned and turned by multiples of 90°), touching faces, edges and vertices,
    crossing edges, a vertex on a face, concentric and nested shapes."""
    swept = [make_shape({"type": "capsule", "radius": 0.05, "length": 0.3}, "c"),
             make_shape({"type": "sphere", "radius": 0.07}, "s"),
             make_shape({"type": "capsule", "radius": 0.02, "length": 0.8}, "c")]
    out = []
    for k in range(240):
        a = _random_box(rng) if k % 2 else _hull(rng)
        b = [_random_box(rng), _hull(rng), swept[k % 3]][k % 3]
        pa = _frame(rng.normal(scale=0.1, size=3), _rot(rng))
        pb = _frame(rng.normal(scale=0.5 if k % 4 else 0.15, size=3), _rot(rng))
        out += [(a, pa, b, pb), (b, pb, a, pa)]
    unit = make_shape({"type": "box", "size": [1.0, 1.0, 1.0]}, "b")
    small = make_shape({"type": "box", "size": [0.4, 0.4, 0.4]}, "b")
    flat = make_shape({"type": "box", "size": [1.0, 1.0, 0.1]}, "b")
    quarter = rotation_about((0, 0, 1), np.pi / 2)
    diag = rotation_about((0, 0, 1), np.pi / 4)
    tilt_x = rotation_about((1, 0, 0), np.pi / 4)
    tilt_y = rotation_about((0, 1, 0), np.pi / 4)
    corner = rotation_about((1, -1, 0), np.arctan(np.sqrt(2.0)))  # a vertex straight down
    for axis in range(3):
        for side in (1.0, -1.0):
            e = np.zeros(3)
            e[axis] = side
            for gap in (1.3, 0.7, 0.5, 0.3, 0.0, 0.5 * rng.uniform()):
                for other, rot in ((unit, None), (small, None), (small, quarter), (flat, diag),
                                   (unit, tilt_x), (unit, tilt_y)):
                    out.append((unit, _frame(np.zeros(3)), other, _frame(gap * e, rot)))
                    out.append((other, _frame(gap * e, rot), unit, _frame(np.zeros(3))))
            # a vertex onto a face, edge across edge, shifted along the face
            out.append((unit, _frame(np.zeros(3)), unit,
                        _frame((0.5 + np.sqrt(0.75) + 0.1) * e, corner if axis == 2 else None)))
            out.append((unit, _frame(np.zeros(3), tilt_x), unit,
                        _frame([0.2, 0.1, 2.0 * side * (np.sqrt(0.5) + rng.uniform(0, 0.1))],
                               tilt_y)))
    out.append((unit, _frame(np.zeros(3)), unit, _frame(np.zeros(3))))  # concentric
    out.append((unit, _frame(np.zeros(3)), small, _frame([0.05, 0.0, 0.0])))  # nested
    out.append((small, _frame([0.05, 0.0, 0.0]), unit, _frame(np.zeros(3))))
    hull = _hull(rng)
    out.append((hull, _frame(np.zeros(3)), hull, _frame(np.zeros(3))))  # the same hull
    out.append((hull, _frame(np.zeros(3)), swept[0], _frame(np.zeros(3))))  # inside
    return out


def test_polytope_core_kernel_matches_numpy(both: Any) -> None:
    """box-box, box-mesh, mesh-mesh and swept-mesh pairs: the C core and numpy give the same
    distance, witnesses and normal to 1e-12 (the same features chosen among ties: parallel
    faces, equal overlaps), apart, touching and penetrating."""
    cases = _core_cases(np.random.default_rng(21))
    counts = {"apart": 0, "touching": 0, "penetrating": 0}
    for a, pa, b, pb in cases:
        ref, got = both(lambda a=a, pa=pa, b=b, pb=pb: shape_distance(a, pa, b, pb))
        _close((np.array([ref.distance]), ref.point_a, ref.point_b, ref.normal),
               (np.array([got.distance]), got.point_a, got.point_b, got.normal))
        assert np.linalg.norm(got.normal) == pytest.approx(1.0, abs=1e-12)
        np.testing.assert_allclose(got.point_b - got.point_a, got.distance * got.normal,
                                   atol=1e-12)
        counts["touching" if abs(got.distance) <= 1e-12 else
               "apart" if got.distance > 0 else "penetrating"] += 1
    assert counts["apart"] > 350 and counts["penetrating"] > 400 and counts["touching"] > 20


def test_mesh_projection_matches_numpy(both: Any) -> None:
    """The closest point of a hull to points inside and outside (shape frame), and the
    projection Jacobians the cylinder polish uses."""
    rng = np.random.default_rng(22)
    inside = 0
    for _ in range(40):
        hull = _hull(rng)
        frame = _frame(rng.normal(scale=0.3, size=3), _rot(rng))
        for p in frame[:3, 3] + rng.normal(scale=0.15, size=(10, 3)):
            ref, got = both(lambda h=hull, f=frame, p=p: cdist._project_jacobian(
                h, f, p, cdist.shape_kernels(kernels.default())))
            _close(ref, got)
            inside += bool(np.allclose(got[0], p, rtol=0, atol=1e-14))
    assert 10 < inside < 300


def test_mesh_cylinder_pairs_match_numpy(both: Any) -> None:
    """Cylinder-mesh pairs (fcl, then the numpy polish projecting on the mesh in C)."""
    rng = np.random.default_rng(23)
    cyl = make_shape({"type": "cylinder", "radius": 0.05, "length": 0.4}, "y")
    for _ in range(10):
        hull = _hull(rng)
        pa = _frame(np.zeros(3), _rot(rng))
        pb = _frame(rng.normal(scale=0.5, size=3), _rot(rng))
        ref, got = both(lambda h=hull, pa=pa, pb=pb: shape_distance(cyl, pa, h, pb))
        _close((np.array([ref.distance]),), (np.array([got.distance]),))
        if ref.distance > 1e-6:
            _close((ref.point_a, ref.point_b, ref.normal),
                   (got.point_a, got.point_b, got.normal), WITNESS_TOL)


def test_core_kernel_checks_its_inputs() -> None:
    lib = LIB
    assert lib is not None
    poly = make_shape({"type": "box", "size": [1.0, 1.0, 1.0]}, "b").polytope
    assert poly is not None
    f, i = poly.packed
    none_f, none_i = np.zeros(0), np.zeros(0, dtype=np.int64)
    far = np.eye(4)
    far[0, 3] = 3.0
    out = np.empty(10)
    assert lib.core(0, 0.0, 0.0, f, i, np.eye(4), 0, 0.0, 0.0, f, i, far, out) == 0
    assert out[0] == pytest.approx(2.0)
    assert lib.core(1, 0.1, 0.2, none_f, none_i, far, 0, 0.0, 0.0, f, i, np.eye(4), out) == 0
    assert out[0] == pytest.approx(2.4)
    with pytest.raises(ValueError, match="kinds"):
        lib.core(2, 0.0, 0.0, f, i, np.eye(4), 0, 0.0, 0.0, f, i, far, out)
    with pytest.raises(ValueError, match="segment cores"):
        lib.core(1, 0.1, 0.0, f, i, np.eye(4), 1, 0.1, 0.0, f, i, far, out)
    with pytest.raises(ValueError, match="size"):
        lib.core(0, 0.0, 0.0, f[:-1], i, np.eye(4), 0, 0.0, 0.0, f, i, far, out)
    with pytest.raises(ValueError, match="size"):
        lib.core(0, 0.0, 0.0, f, i, np.eye(4), 0, 0.0, 0.0, f, i[:-1], far, out)
    with pytest.raises(ValueError, match="size"):
        lib.core(0, 0.0, 0.0, none_f, none_i, np.eye(4), 0, 0.0, 0.0, f, i, far, out)
    bad = i.copy()
    bad[-1] = 8
    with pytest.raises(ValueError, match="index"):
        lib.core(0, 0.0, 0.0, f, i, np.eye(4), 0, 0.0, 0.0, f, bad, far, out)
    bad[-1] = -1
    with pytest.raises(ValueError, match="index"):
        lib.core(0, 0.0, 0.0, f, i, np.eye(4), 0, 0.0, 0.0, f, bad, far, out)
    bad = i.copy()
    bad[3] = 13  # one triangle more than the buffer has
    with pytest.raises(ValueError, match="size"):
        lib.core(0, 0.0, 0.0, f, bad, np.eye(4), 0, 0.0, 0.0, f, i, far, out)
    bad[3] = -1
    with pytest.raises(ValueError, match="counts"):
        lib.core(0, 0.0, 0.0, f, bad, np.eye(4), 0, 0.0, 0.0, f, i, far, out)
    with pytest.raises(ValueError, match="pose_b"):
        lib.core(0, 0.0, 0.0, f, i, np.eye(4), 0, 0.0, 0.0, f, i, far[:3], out)
    with pytest.raises(ValueError, match="out"):
        lib.core(0, 0.0, 0.0, f, i, np.eye(4), 0, 0.0, 0.0, f, i, far, np.empty(9))
    nan = far.copy()
    nan[2, 3] = np.nan
    assert lib.core(0, 0.0, 0.0, f, i, np.eye(4), 0, 0.0, 0.0, f, i, nan, out) == -1
    q = np.empty(3)
    assert lib.mesh_project(f, i, np.array([0.1, 0.2, 0.3]), q) == -1
    assert lib.mesh_project(f, i, np.array([2.0, 0.2, 0.3]), q) >= 0
    np.testing.assert_allclose(q, [0.5, 0.2, 0.3], atol=1e-15)
    with pytest.raises(ValueError, match="point"):
        lib.mesh_project(f, i, np.zeros(2), q)
    with pytest.raises(ValueError, match="out"):
        lib.mesh_project(f, i, np.zeros(3), np.empty(2))
    with pytest.raises(ValueError, match="size"):
        lib.mesh_project(f[:5], i, np.zeros(3), q)


def test_non_finite_polytope_poses_raise_on_both_paths(kernel_path: str) -> None:
    unit = make_shape({"type": "box", "size": [1.0, 1.0, 1.0]}, "b")
    bad = np.eye(4)
    bad[0, 3] = np.inf
    with pytest.raises(CollisionError):
        shape_distance(unit, np.eye(4), unit, bad)
    cap = make_shape({"type": "capsule", "radius": 0.1, "length": 0.2}, "c")
    hull = make_shape({"type": "mesh", "vertices": [*np.eye(3).tolist(), [0, 0, 0]]}, "m")
    with pytest.raises(CollisionError):
        shape_distance(hull, bad, cap, np.eye(4))
