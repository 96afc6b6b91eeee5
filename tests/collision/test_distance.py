"""Signed distances against values computed by hand, and every python-fcl fault handled.

Hand values (unit box = 1 m cube centred on its pose unless said otherwise):

* spheres r=0.2 at 0 and r=0.3 at (1,0,0): 1 − 0.2 − 0.3 = 0.5;
* sphere r=0.2 at (1,1,0) – unit box: the box edge at (0.5, 0.5): √0.5 − 0.2;
* capsule (r=0.1, length 0.6, along z) at (0,0,1) – unit box: 1 − 0.3 − 0.1 − 0.5 = 0.1;
* capsule along z at 0 – capsule along y at (0.5,0,0), both r=0.1: 0.5 − 0.2 = 0.3;
* unit boxes 3 m apart along x, y or z: 3 − 1 = 2 (python-fcl: 2.236 along y and z);
* cylinder (r=0.2, length 1, along z) – unit box at (0,1.5,0): 1.5 − 0.5 − 0.2 = 0.8;
  at (1,1,0): √0.5 − 0.2; at (0,0,1.5): 1.5 − 0.5 − 0.5 = 0.5;
* unit box – unit box turned π/4 about z at (2,0,0): 2 − 0.5 − √0.5;
* penetration: spheres r=1 1.5 m apart: −0.5; unit boxes 0.8 apart: −0.2; the capsule at
  (0,0,0.6): its lowest point 0.2 is 0.3 below the top face: −0.3; a sphere r=0.1 at
  (0.3,0,0) inside the box: −(0.2 + 0.1) = −0.3.
"""

from __future__ import annotations

import math
from typing import Any

import numpy as np
import pytest
import qpsolvers

from kdqp.collision.distance import (
    closest_segment_params,
    fcl_signed_distance,
    polish_pair,
    project,
    shape_distance,
    swept_box,
    swept_segments,
)
from kdqp.collision.geometry import CollisionError, CollisionShape, make_shape
from kdqp.errors import KdqpError
from kdqp.se3 import Array, rotation_about
from tests.collision.test_native import kernel_path  # noqa: F401

SQRT_HALF = math.sqrt(0.5)


def pose(position: Any = (0.0, 0.0, 0.0), axis: Any = (0.0, 0.0, 1.0), angle: float = 0.0
         ) -> Array:
    out = np.eye(4)
    out[:3, :3] = rotation_about(axis, angle)
    out[:3, 3] = position
    return out


def sphere(r: float) -> CollisionShape:
    return make_shape({"type": "sphere", "radius": r}, "s")


def capsule(r: float, length: float) -> CollisionShape:
    return make_shape({"type": "capsule", "radius": r, "length": length}, "c")


def box(x: float = 1.0, y: float = 1.0, z: float = 1.0) -> CollisionShape:
    return make_shape({"type": "box", "size": [x, y, z]}, "b")


def cylinder(r: float, length: float) -> CollisionShape:
    return make_shape({"type": "cylinder", "radius": r, "length": length}, "y")


UNIT = box()
ALONG_Y = (1.0, 0.0, 0.0), -math.pi / 2  # z onto y


def assert_on_surface(shape: CollisionShape, frame: Array, point: Array, outward: Array
                      ) -> None:
    """``point`` is in the shape and ``point + ε·outward`` is ε outside it."""
    np.testing.assert_allclose(project(shape, frame, point), point, atol=1e-9)
    eps = 1e-4
    out = point + eps * outward
    assert np.linalg.norm(project(shape, frame, out) - out) == pytest.approx(eps, abs=1e-9)


GOLDEN = [
    ("sphere-sphere", sphere(0.2), pose(), sphere(0.3), pose((1, 0, 0)), 0.5),
    ("sphere-box", sphere(0.2), pose((1, 1, 0)), UNIT, pose(), SQRT_HALF - 0.2),
    ("capsule-box", capsule(0.1, 0.6), pose((0, 0, 1)), UNIT, pose(), 0.1),
    ("box-capsule", UNIT, pose(), capsule(0.1, 0.6), pose((0, 0, 1)), 0.1),
    ("capsule-capsule", capsule(0.1, 0.6), pose(), capsule(0.1, 0.6),
     pose((0.5, 0, 0), *ALONG_Y), 0.3),
    ("capsule-capsule parallel", capsule(0.1, 0.6), pose(), capsule(0.1, 0.6),
     pose((0.3, 0, 0.2)), 0.1),
    ("box-box x", UNIT, pose(), UNIT, pose((3, 0, 0)), 2.0),
    ("box-box y", UNIT, pose(), UNIT, pose((0, 3, 0)), 2.0),
    ("box-box z", UNIT, pose(), UNIT, pose((0, 0, 3)), 2.0),
    ("box-box -y flat", box(2.0, 0.2, 0.5), pose(), box(0.4, 0.4, 3.0), pose((0.3, -1.5, 0)),
     1.5 - 0.1 - 0.2),
    ("cylinder-box y", cylinder(0.2, 1.0), pose(), UNIT, pose((0, 1.5, 0)), 0.8),
    ("cylinder-box diagonal", cylinder(0.2, 1.0), pose(), UNIT, pose((1, 1, 0)),
     SQRT_HALF - 0.2),
    ("cylinder-box end", cylinder(0.2, 1.0), pose(), UNIT, pose((0, 0, 1.5)), 0.5),
    ("box-cylinder y", UNIT, pose((0, 1.5, 0)), cylinder(0.2, 1.0), pose(), 0.8),
    ("rotated box", UNIT, pose(), UNIT, pose((2, 0, 0), (0, 0, 1), math.pi / 4),
     2.0 - 0.5 - SQRT_HALF),
    ("rotated box face", UNIT, pose(), UNIT, pose((0, 0, 2), (0, 0, 1), math.pi / 4), 1.0),
    ("rotated box about x", UNIT, pose(), UNIT, pose((0, 2, 0), (1, 0, 0), math.pi / 4),
     2.0 - 0.5 - SQRT_HALF),
    ("mesh-sphere", make_shape({"type": "mesh", "vertices": [[0, 0, 0], [1, 0, 0], [0, 1, 0],
                                                             [0, 0, 1]]}, "m"),
     pose(), sphere(0.2), pose((1, 1, 1)), math.sqrt(3.0) - 1.0 / math.sqrt(3.0) - 0.2),
    ("mesh-box", make_shape({"type": "mesh", "vertices": [[x, y, z] for x in (-.5, .5)
                                                          for y in (-.5, .5) for z in (-.5, .5)]},
                            "m"), pose(), UNIT, pose((0, 0, -3)), 2.0),
]


@pytest.mark.parametrize(("name", "a", "pa", "b", "pb", "expected"), GOLDEN,
                         ids=[g[0] for g in GOLDEN])
@pytest.mark.usefixtures("kernel_path")
def test_golden_distance_and_witnesses(name: str, a: CollisionShape, pa: Array,
                                       b: CollisionShape, pb: Array, expected: float) -> None:
    w = shape_distance(a, pa, b, pb)
    assert w.distance == pytest.approx(expected, abs=1e-10), name
    assert np.linalg.norm(w.normal) == pytest.approx(1.0)
    np.testing.assert_allclose(w.point_b - w.point_a, w.distance * w.normal, atol=1e-10)
    assert_on_surface(a, pa, w.point_a, w.normal)
    assert_on_surface(b, pb, w.point_b, -w.normal)


@pytest.mark.usefixtures("kernel_path")
def test_golden_witness_points_by_hand() -> None:
    w = shape_distance(sphere(0.2), pose(), sphere(0.3), pose((1, 0, 0)))
    np.testing.assert_allclose(w.point_a, [0.2, 0, 0])
    np.testing.assert_allclose(w.point_b, [0.7, 0, 0])
    w = shape_distance(capsule(0.1, 0.6), pose((0, 0, 1)), UNIT, pose())
    np.testing.assert_allclose(w.point_a, [0, 0, 0.6], atol=1e-12)
    np.testing.assert_allclose(w.point_b, [0, 0, 0.5], atol=1e-12)
    np.testing.assert_allclose(w.normal, [0, 0, -1], atol=1e-12)
    w = shape_distance(capsule(0.1, 0.6), pose(), capsule(0.1, 0.6), pose((0.5, 0, 0), *ALONG_Y))
    np.testing.assert_allclose(w.point_a, [0.1, 0, 0], atol=1e-12)
    np.testing.assert_allclose(w.point_b, [0.4, 0, 0], atol=1e-12)
    w = shape_distance(sphere(0.2), pose((1, 1, 0)), UNIT, pose())
    np.testing.assert_allclose(w.point_b, [0.5, 0.5, 0], atol=1e-12)


TOUCHING = [
    ("spheres", sphere(0.5), pose(), sphere(0.5), pose((1, 0, 0))),
    ("boxes", UNIT, pose(), UNIT, pose((0, 1, 0))),
    ("capsule-box", capsule(0.1, 0.6), pose((0, 0, 0.9)), UNIT, pose()),
    ("capsule-capsule", capsule(0.1, 0.6), pose(), capsule(0.1, 0.6), pose((0.2, 0, 0))),
]


@pytest.mark.parametrize(("name", "a", "pa", "b", "pb"), TOUCHING, ids=[t[0] for t in TOUCHING])
@pytest.mark.usefixtures("kernel_path")
def test_touching_is_zero_not_minus_one(name: str, a: CollisionShape, pa: Array,
                                        b: CollisionShape, pb: Array) -> None:
    assert shape_distance(a, pa, b, pb).distance == pytest.approx(0.0, abs=1e-12), name


PENETRATING = [
    ("spheres", sphere(1.0), pose(), sphere(1.0), pose((1.5, 0, 0)), -0.5, 1e-12),
    ("boxes x", UNIT, pose(), UNIT, pose((0.8, 0, 0)), -0.2, 1e-12),
    ("boxes y", UNIT, pose(), UNIT, pose((0.1, 0.8, 0.05)), -0.2, 1e-12),
    ("capsule-box", capsule(0.1, 0.6), pose((0, 0, 0.6)), UNIT, pose(), -0.3, 1e-12),
    ("sphere in box", sphere(0.1), pose((0.3, 0, 0)), UNIT, pose(), -0.3, 1e-12),
    ("capsule-capsule", capsule(0.1, 0.6), pose(), capsule(0.1, 0.6), pose((0.15, 0, 0)),
     -0.05, 1e-12),
    ("cylinder-box (fcl EPA)", cylinder(0.2, 1.0), pose(), UNIT, pose((0.6, 0, 0)), -0.1, 1e-5),
]


@pytest.mark.parametrize(("name", "a", "pa", "b", "pb", "expected", "tol"), PENETRATING,
                         ids=[p[0] for p in PENETRATING])
@pytest.mark.usefixtures("kernel_path")
def test_penetration_gives_the_true_depth(name: str, a: CollisionShape, pa: Array,
                                          b: CollisionShape, pb: Array, expected: float,
                                          tol: float) -> None:
    w = shape_distance(a, pa, b, pb)
    assert w.distance == pytest.approx(expected, abs=tol), name
    # Translating b by the depth along the normal makes the shapes touch.
    moved = pb.copy()
    moved[:3, 3] -= w.distance * w.normal
    assert shape_distance(a, pa, b, moved).distance == pytest.approx(0.0, abs=max(tol, 1e-9))


def test_fcl_fault_box_box_off_axis_is_real_and_avoided() -> None:
    """python-fcl's GJK (either solver type) gives √5 = 2.236 for boxes 3 m apart along y."""
    import fcl

    for solver in (fcl.GJKSolverType.GST_LIBCCD, fcl.GJKSolverType.GST_INDEP):
        req = fcl.DistanceRequest(enable_nearest_points=True, enable_signed_distance=True,
                                  gjk_solver_type=solver)
        a = fcl.CollisionObject(fcl.Box(1, 1, 1), fcl.Transform(np.eye(3), np.zeros(3)))
        b = fcl.CollisionObject(fcl.Box(1, 1, 1), fcl.Transform(np.eye(3), np.array([0, 3.0, 0])))
        assert abs(fcl.distance(a, b, req, fcl.DistanceResult()) - 2.0) > 0.1
    assert shape_distance(UNIT, pose(), UNIT, pose((0, 3, 0))).distance == pytest.approx(2.0)


def test_fcl_fault_unsigned_penetration_is_minus_one_and_avoided() -> None:
    import fcl

    a = fcl.CollisionObject(fcl.Sphere(1.0), fcl.Transform(np.eye(3), np.zeros(3)))
    b = fcl.CollisionObject(fcl.Sphere(1.0), fcl.Transform(np.eye(3), np.array([1.5, 0, 0])))
    assert fcl.distance(a, b, fcl.DistanceRequest(), fcl.DistanceResult()) == -1.0
    assert shape_distance(sphere(1.0), pose(), sphere(1.0), pose((1.5, 0, 0))).distance == \
        pytest.approx(-0.5)


def test_fcl_fault_reused_result_is_stale_and_kdqp_uses_fresh_ones() -> None:
    import fcl

    near = fcl.CollisionObject(fcl.Cylinder(0.2, 1.0), fcl.Transform(np.eye(3), np.zeros(3)))
    far = fcl.CollisionObject(fcl.Cylinder(0.2, 1.0), fcl.Transform(np.eye(3), np.zeros(3)))
    other = fcl.CollisionObject(fcl.Box(1, 1, 1), fcl.Transform(np.eye(3), np.array([1.0, 0, 0])))
    far.setTransform(fcl.Transform(np.eye(3), np.array([-3.0, 0, 0])))
    req = fcl.DistanceRequest(enable_nearest_points=True)
    reused = fcl.DistanceResult()
    fcl.distance(near, other, req, reused)
    fcl.distance(far, other, req, reused)
    assert reused.min_distance == pytest.approx(0.3, abs=1e-5)  # stale: the far pair is 3.3
    cyl = cylinder(0.2, 1.0)
    assert fcl_signed_distance(cyl, pose(), UNIT, pose((1, 0, 0))).distance == \
        pytest.approx(0.3, abs=1e-5)
    assert fcl_signed_distance(cyl, pose((-3, 0, 0)), UNIT, pose((1, 0, 0))).distance == \
        pytest.approx(3.3, abs=1e-5)


def test_fcl_is_loose_and_kdqp_polishes_cylinder_pairs() -> None:
    cyl = cylinder(0.2, 1.0)
    raw = fcl_signed_distance(cyl, pose(), UNIT, pose((0, 1.5, 0))).distance
    assert abs(raw - 0.8) > 1e-7  # GJK stops at ~1e-6
    assert shape_distance(cyl, pose(), UNIT, pose((0, 1.5, 0))).distance == \
        pytest.approx(0.8, abs=1e-12)


@pytest.mark.usefixtures("kernel_path")
def test_near_coincident_spheres_never_reach_fcl(monkeypatch: pytest.MonkeyPatch) -> None:
    """fcl's signed distance hangs on near-coincident spheres: kdqp's closed form answers."""
    import fcl

    def hang(*_: Any) -> float:
        raise AssertionError("fcl.distance must not be called for spheres")

    monkeypatch.setattr(fcl, "distance", hang)
    for offset in (0.0, 1e-15, 1e-13, 1e-9):
        w = shape_distance(sphere(0.2), pose(), sphere(0.3), pose((offset, 0, 0)))
        assert w.distance == pytest.approx(offset - 0.5, abs=1e-12)
        assert np.linalg.norm(w.normal) == pytest.approx(1.0)
    w = shape_distance(capsule(0.1, 0.4), pose(), capsule(0.1, 0.4), pose())
    assert w.distance == pytest.approx(-0.2)
    assert np.linalg.norm(w.normal) == pytest.approx(1.0)


def test_fcl_exceptions_become_kdqp_errors(monkeypatch: pytest.MonkeyPatch) -> None:
    import fcl

    def fail(*_: Any) -> float:
        raise RuntimeError("boom")

    monkeypatch.setattr(fcl, "distance", fail)
    with pytest.raises(CollisionError, match="python-fcl") as info:
        shape_distance(cylinder(0.2, 1.0), pose(), UNIT, pose((0, 2, 0)))
    assert isinstance(info.value, KdqpError)


def test_segment_closest_points_never_exceed_brute_force() -> None:
    rng = np.random.default_rng(7)
    m = 400
    p1, d1, p2, d2 = (rng.normal(size=(m, 3)) for _ in range(4))
    d1[:40] = 0.0  # points
    d2[20:60] = 0.0
    d2[100:140] = d1[100:140] * rng.uniform(-2, 2, size=(40, 1))  # parallel
    s, t = closest_segment_params(p1, d1, p2, d2)
    assert np.all((s >= 0) & (s <= 1) & (t >= 0) & (t <= 1))
    got = np.linalg.norm(p1 + s[:, None] * d1 - p2 - t[:, None] * d2, axis=1)
    g = np.linspace(0.0, 1.0, 201)
    pa = p1[:, None, None] + g[None, :, None, None] * d1[:, None, None]
    pb = p2[:, None, None] + g[None, None, :, None] * d2[:, None, None]
    brute = np.linalg.norm(pa - pb, axis=3).min(axis=(1, 2))
    assert np.all(got <= brute + 1e-12)
    step = (np.linalg.norm(d1, axis=1) + np.linalg.norm(d2, axis=1)) / 200
    assert np.all(got >= brute - step)


@pytest.mark.usefixtures("kernel_path")
def test_swept_segments_matches_sphere_sphere() -> None:
    a = np.array([[0.0, 0, 0]])
    b = np.array([[1.0, 2, 2]])
    d, pa, pb, n = swept_segments(a, a, np.array([0.5]), b, b, np.array([1.0]))
    np.testing.assert_allclose(pa[0], [0.5 / 3, 1 / 3, 1 / 3])
    np.testing.assert_allclose(pb[0], [2 / 3, 4 / 3, 4 / 3])
    assert d[0] == pytest.approx(1.5)
    np.testing.assert_allclose(n[0], [1 / 3, 2 / 3, 2 / 3])


@pytest.mark.usefixtures("kernel_path")
def test_segment_box_matches_dense_sampling() -> None:
    rng = np.random.default_rng(3)
    m = 300
    half = rng.uniform(0.05, 0.5, size=(m, 3))
    a0 = rng.normal(scale=0.8, size=(m, 3))
    a1 = a0 + rng.normal(scale=0.5, size=(m, 3))
    a1[:30] = a0[:30]  # spheres
    a1[30:60, 1:] = a0[30:60, 1:]  # parallel to x
    r = np.full(m, 0.02)
    d, pa, pb, n = swept_box(a0, a1, r, half)
    g = np.linspace(0.0, 1.0, 4001)
    pts = a0[:, None] + g[None, :, None] * (a1 - a0)[:, None]
    outside = np.linalg.norm(pts - np.clip(pts, -half[:, None], half[:, None]), axis=2)
    brute = outside.min(axis=1) - 0.02
    sep = brute > 1e-9
    assert sep.sum() > 150
    assert np.all(d[sep] <= brute[sep] + 1e-12)
    assert np.all(d[sep] >= brute[sep] - np.linalg.norm(a1 - a0, axis=1)[sep] / 4000)
    np.testing.assert_allclose(pb - pa, d[:, None] * n, atol=1e-10)


def _box_box_qp(ha: Array, ra: Array, ta: Array, hb: Array, rb: Array, tb: Array) -> float:
    """Distance of two boxes as a QP: min ‖x − y‖² with x in box a, y in box b."""
    p = np.block([[np.eye(3), -np.eye(3)], [-np.eye(3), np.eye(3)]])
    g = np.zeros((12, 6))
    h = np.zeros(12)
    for k, (half, rot, pos, cols) in enumerate(((ha, ra, ta, slice(0, 3)),
                                                (hb, rb, tb, slice(3, 6)))):
        g[6 * k: 6 * k + 3, cols] = rot.T
        g[6 * k + 3: 6 * k + 6, cols] = -rot.T
        h[6 * k: 6 * k + 3] = half + rot.T @ pos
        h[6 * k + 3: 6 * k + 6] = half - rot.T @ pos
    x = qpsolvers.solve_qp(2 * p + 1e-12 * np.eye(6), np.zeros(6), g, h, solver="daqp",
                           primal_tol=1e-12)
    return float(np.linalg.norm(x[:3] - x[3:]))


def test_box_box_matches_a_qp_at_random_poses() -> None:
    rng = np.random.default_rng(11)
    checked = 0
    for _ in range(60):
        ha, hb = rng.uniform(0.05, 0.4, size=3), rng.uniform(0.05, 0.4, size=3)
        pa = pose(rng.normal(scale=0.2, size=3), rng.normal(size=3), rng.uniform(0, math.pi))
        pb = pose(rng.normal(scale=0.6, size=3), rng.normal(size=3), rng.uniform(0, math.pi))
        a = box(*(2 * ha))
        b = box(*(2 * hb))
        w = shape_distance(a, pa, b, pb)
        if w.distance <= 1e-6:
            continue
        ref = _box_box_qp(ha, pa[:3, :3], pa[:3, 3], hb, pb[:3, :3], pb[:3, 3])
        assert w.distance == pytest.approx(ref, abs=1e-7)
        checked += 1
    assert checked > 20


def test_cylinder_pairs_agree_with_projections_at_random_poses() -> None:
    """Polished cylinder pairs: the witness points are mutual closest points."""
    rng = np.random.default_rng(5)
    cyl = cylinder(0.05, 0.6)
    checked = 0
    for other in (capsule(0.04, 0.3), box(0.2, 0.3, 0.1), cylinder(0.1, 0.2)):
        for _ in range(6):
            pb = pose(rng.normal(scale=0.3, size=3) + np.array([0.5, 0, 0]), rng.normal(size=3),
                      rng.uniform(0, 3))
            w = shape_distance(cyl, pose(), other, pb)
            if w.distance <= 0:
                continue
            checked += 1
            np.testing.assert_allclose(project(other, pb, w.point_a), w.point_b, atol=1e-9)
            np.testing.assert_allclose(project(cyl, pose(), w.point_b), w.point_a, atol=1e-9)
            assert w.distance == pytest.approx(np.linalg.norm(w.point_b - w.point_a))
    assert checked >= 12


@pytest.mark.usefixtures("kernel_path")
def test_segment_box_with_and_without_features_agree() -> None:
    rng = np.random.default_rng(4)
    m = 200
    half = rng.uniform(0.05, 0.5, size=(m, 3))
    a0 = rng.normal(scale=0.8, size=(m, 3))
    a1 = a0 + rng.normal(scale=0.5, size=(m, 3))
    a1[:20, :2] = a0[:20, :2]  # parallel to z
    r = np.full(m, 0.03)
    plain = swept_box(a0, a1, r, half)
    full = swept_box(a0, a1, r, half, features=True)
    for x, y in zip(plain, full[:4], strict=True):
        np.testing.assert_allclose(x, y, atol=1e-12)
    fd, fa, fb, fn, _t, ts = full[4:]
    assert np.all(np.diff(ts, axis=1) >= 0.0)
    assert np.all(fd >= plain[0][:, None] - 1e-12)  # the closest point is the minimum
    ok = np.isfinite(fd)
    np.testing.assert_allclose((fb - fa)[ok], fd[ok][:, None] * fn[ok], atol=1e-10)


# -- cylinder pairs: exact to 1e-12 m, also where alternating projections crawl ----------
#: The cylinder a of the cylinder-pair tests: radius 0.05, along z, 0.6 long, at the origin.
CYL = cylinder(0.05, 0.6)
#: The other shapes b, with their half thickness across their long axis [m].
OTHERS = {"capsule": (capsule(0.04, 0.3), 0.04), "cylinder": (cylinder(0.03, 0.4), 0.03),
          "box": (box(0.3, 0.1, 0.06), 0.03)}
#: A box's long local x onto world z and its thin local z onto world −x (its 0.3 × 0.1 face
#: at x_min faces the cylinder); round shapes keep their axis on z.
BOX_UPRIGHT = np.array([[0.0, 0.0, -1.0], [0.0, 1.0, 0.0], [1.0, 0.0, 0.0]])


def _side_by_side(kind: str, tilt: str, theta: float, gap: float) -> tuple[Array, float]:
    """Pose of ``OTHERS[kind]`` beside ``CYL`` (+x side), long axes tilted by ``theta``,
    and its distance by hand.

    ``tilt = "cross"``: turned about x (the common perpendicular of the axes), the axes
    cross in projection and the closest points are mid-length (lateral surface against
    lateral surface, capsule side, or the box face): the distance is the gap ``D − r_a −
    t_b`` set by the centre offset ``D``. ``tilt = "lean"``: turned about y, the lower end
    of b leans in: with ``b = (sin θ, 0, cos θ)`` the point of b nearest the axis of a is
    at ``x = D − h sin θ`` (capsule core end), ``D − h sin θ − r cos θ`` (cylinder rim) or
    ``D − h_x sin θ − h_z cos θ`` (box edge), on y = 0, so its distance to a is that
    ``x − r_a (− r_b for the capsule)``; ``D`` is chosen so it is ``gap``.
    """
    shape, thick = OTHERS[kind]
    base = BOX_UPRIGHT if kind == "box" else np.eye(3)
    frame = pose((0.0, 0.0, 0.05))
    if tilt == "cross":
        frame[:3, :3] = rotation_about((1, 0, 0), theta) @ base
        frame[0, 3] = 0.05 + thick + gap
    else:
        frame[:3, :3] = rotation_about((0, 1, 0), theta) @ base
        s, c = math.sin(theta), math.cos(theta)
        if kind == "capsule":
            frame[0, 3] = 0.05 + gap + shape.half_length * s + shape.radius
        elif kind == "cylinder":
            frame[0, 3] = 0.05 + gap + shape.half_length * s + shape.radius * c
        else:
            hx, _, hz = shape.half_extents
            frame[0, 3] = 0.05 + gap + hx * s + hz * c
    return frame, gap


TILTED = [(kind, tilt, deg, gap) for kind in OTHERS for tilt in ("cross", "lean")
          for deg in (0.01, 0.5, 2.0, 5.0) for gap in (1e-4, 1e-2)]


@pytest.mark.parametrize(("kind", "tilt", "deg", "gap"), TILTED,
                         ids=[f"{k}-{t}-{d}deg-{g}" for k, t, d, g in TILTED])
@pytest.mark.usefixtures("kernel_path")
def test_near_parallel_cylinder_pairs_match_hand_values(kind: str, tilt: str, deg: float,
                                                       gap: float) -> None:
    """Side by side, tilted by 0.01°–5°: alternating projections converge at a rate
    1 − O(θ²) there (2000 of them from fcl's witness were off by up to 1.3e-7 m in these
    cases, fcl by 5e-7 m); the Newton polish is exact, certified, and needs a few
    evaluations, also from a's origin."""
    frame, expected = _side_by_side(kind, tilt, math.radians(deg), gap)
    other = OTHERS[kind][0]
    for a, pa, b, pb in ((CYL, pose(), other, frame), (other, frame, CYL, pose())):
        w = shape_distance(a, pa, b, pb)
        assert w.distance == pytest.approx(expected, abs=1e-12)
        assert np.linalg.norm(w.normal) == pytest.approx(1.0)
        np.testing.assert_allclose(w.point_b - w.point_a, w.distance * w.normal, atol=1e-13)
        assert_on_surface(a, pa, w.point_a, w.normal)
        assert_on_surface(b, pb, w.point_b, -w.normal)
        polished = polish_pair(a, pa, b, pb)  # from a's origin, not from fcl's witness
        assert polished.certified and polished.evaluations <= 40
        assert polished.witness.distance == pytest.approx(expected, abs=1e-12)
    if tilt == "lean":  # the witness is at b's lower end (capsule core end, rim, edge)
        local = frame[:3, :3].T @ (w.point_a - frame[:3, 3])
        end = {"capsule": local[2] + other.half_length, "cylinder": local[2] + other.half_length,
               "box": local[0] + other.half_extents[0]}[kind]
        assert end == pytest.approx(0.0, abs=(other.radius if kind == "capsule" else 1e-9))


def test_alternating_projections_alone_crawl_where_the_polish_is_exact() -> None:
    """The case the Newton steps are for: a capsule crossing the cylinder at 0.5°, 0.01 m
    apart. 2000 alternating projections from fcl's witness are still 1e-7 m off (the rate
    is 1 − O(θ²) along the axes); the polish is exact in a handful of evaluations."""
    frame, expected = _side_by_side("capsule", "cross", math.radians(0.5), 1e-2)
    other = OTHERS["capsule"][0]
    start = fcl_signed_distance(CYL, pose(), other, frame)
    pb = project(other, frame, start.point_b)
    for _ in range(2000):
        pa = project(CYL, pose(), pb)
        pb = project(other, frame, pa)
    assert np.linalg.norm(pb - pa) - expected > 5e-8
    polished = polish_pair(CYL, pose(), other, frame, start.point_b)
    assert polished.certified and polished.evaluations <= 10
    assert polished.witness.distance == pytest.approx(expected, abs=1e-13)


# Independent reference: the distance from points of one surface to the other solid
# (closed forms written here), minimised over each surface patch (dense grid, then
# L-BFGS-B with analytic gradients), over the patches of both shapes.
def _point_to_solid(shape: CollisionShape, frame: Array, p: Array) -> tuple[float, Array]:
    """Distance [m] from the world point ``p`` to the solid and its gradient (world)."""
    q = frame[:3, :3].T @ (p - frame[:3, 3])
    if shape.kind == "box":
        c = np.clip(q, -shape.half_extents, shape.half_extents)
    elif shape.kind == "cylinder":
        rho = math.hypot(q[0], q[1])
        s = min(1.0, shape.radius / rho) if rho > 0.0 else 1.0
        c = np.array([q[0] * s, q[1] * s, np.clip(q[2], -shape.half_length, shape.half_length)])
    else:
        core = np.array([0.0, 0.0, np.clip(q[2], -shape.half_length, shape.half_length)])
        off = q - core
        n = float(np.linalg.norm(off))
        c = q if n <= shape.radius else core + off * shape.radius / n
    diff = q - c
    d = float(np.linalg.norm(diff))
    return d, frame[:3, :3] @ (diff / d if d > 0.0 else diff)


def _patches(shape: CollisionShape) -> list[tuple[Any, list[tuple[Any, Any]], Array, Array]]:
    """Surface patches ``(x ↦ (point, ∂point/∂x) in the shape frame, bounds, grid, grid)``."""
    out: list[tuple[Any, list[tuple[Any, Any]], Array, Array]] = []
    r, h = shape.radius, shape.half_length
    turn = np.linspace(0.0, 2 * math.pi, 37)[:-1]
    if shape.kind in ("cylinder", "capsule"):  # lateral surface (φ, z)
        def lateral(x: Array) -> tuple[Array, Array]:
            c, s = math.cos(x[0]), math.sin(x[0])
            return np.array([r * c, r * s, x[1]]), np.array([[-r * s, 0], [r * c, 0], [0, 1]])
        out.append((lateral, [(None, None), (-h, h)], turn, np.linspace(-h, h, 25)))
    if shape.kind == "cylinder":  # caps (ρ, φ)
        for sign in (1.0, -1.0):
            def cap(x: Array, sign: float = sign) -> tuple[Array, Array]:
                c, s = math.cos(x[1]), math.sin(x[1])
                return (np.array([x[0] * c, x[0] * s, sign * h]),
                        np.array([[c, -x[0] * s], [s, x[0] * c], [0, 0]]))
            out.append((cap, [(0.0, r), (None, None)], np.linspace(0, r, 6), turn))
    if shape.kind in ("sphere", "capsule"):  # (hemi)spheres (polar angle, φ)
        for sign in ((1.0, -1.0) if shape.kind == "capsule" else (1.0,)):
            def ball(x: Array, sign: float = sign) -> tuple[Array, Array]:
                st, ct, sp, cp = math.sin(x[0]), math.cos(x[0]), math.sin(x[1]), math.cos(x[1])
                return (np.array([r * st * cp, r * st * sp, sign * (h + r * ct)]),
                        np.array([[r * ct * cp, -r * st * sp], [r * ct * sp, r * st * cp],
                                  [-sign * r * st, 0]]))
            top = math.pi / 2 if shape.kind == "capsule" else math.pi
            out.append((ball, [(0.0, top), (None, None)], np.linspace(0, top, 10), turn))
    if shape.kind == "box":  # faces (u, v)
        he = shape.half_extents
        for axis in range(3):
            u, v = (k for k in range(3) if k != axis)
            for sign in (1.0, -1.0):
                def face(x: Array, axis: int = axis, sign: float = sign, u: int = u,
                         v: int = v) -> tuple[Array, Array]:
                    p = np.zeros(3)
                    p[axis], p[u], p[v] = sign * he[axis], x[0], x[1]
                    jac = np.zeros((3, 2))
                    jac[u, 0] = jac[v, 1] = 1.0
                    return p, jac
                out.append((face, [(-he[u], he[u]), (-he[v], he[v])],
                            np.linspace(-he[u], he[u], 13), np.linspace(-he[v], he[v], 13)))
    return out


def _reference_distance(a: CollisionShape, pa: Array, b: CollisionShape, pb: Array) -> float:
    """min over the surface of either shape of the distance to the other solid [m]."""
    from scipy.optimize import minimize

    best = math.inf
    for surf, fs, solid, fo in ((a, pa, b, pb), (b, pb, a, pa)):
        rot, pos = fs[:3, :3], fs[:3, 3]
        for patch, bounds, g1, g2 in _patches(surf):
            grid = sorted((_point_to_solid(solid, fo, rot @ patch((x, y))[0] + pos)[0], x, y)
                          for x in g1 for y in g2)

            def objective(x: Array, patch: Any = patch, solid: CollisionShape = solid,
                          fo: Array = fo, rot: Array = rot, pos: Array = pos
                          ) -> tuple[float, Array]:
                p, jac = patch(x)
                d, g = _point_to_solid(solid, fo, rot @ p + pos)
                return d, (rot @ jac).T @ g

            for _, x, y in grid[:3]:
                res = minimize(objective, np.array([x, y]), jac=True, method="L-BFGS-B",
                               bounds=bounds, options={"ftol": 1e-17, "gtol": 1e-15,
                                                       "maxiter": 10000, "maxls": 60})
                best = min(best, _point_to_solid(solid, fo, rot @ patch(res.x)[0] + pos)[0])
    return best


def _support(shape: CollisionShape, frame: Array, n: Array) -> float:
    """max over the solid of n · x (closed forms written here)."""
    m = frame[:3, :3].T @ n
    base = float(frame[:3, 3] @ n)
    if shape.kind == "box":
        return base + float(np.abs(m) @ shape.half_extents)
    if shape.kind == "cylinder":
        return base + shape.half_length * abs(m[2]) + shape.radius * math.hypot(m[0], m[1])
    return base + shape.half_length * abs(m[2]) + shape.radius * float(np.linalg.norm(m))


def _random_cylinder_pairs() -> list[tuple[str, CollisionShape, Array, CollisionShape, Array]]:
    """Separated pairs at random poses, a quarter of them nearly parallel (b's axis within
    3° of a's, side by side)."""
    rng = np.random.default_rng(21)
    others = {"sphere": sphere(0.04), **{k: v[0] for k, v in OTHERS.items()}}
    out = []
    for kind, other in others.items():
        k = 0
        while k < 8:
            pa = pose(rng.normal(scale=0.05, size=3), rng.normal(size=3), rng.uniform(0, 3))
            if k % 4 == 3 and kind != "sphere":
                axis = pa[:3, :3] @ rotation_about(rng.normal(size=3), math.radians(3.0)
                                                   * rng.uniform(-1, 1))
                pb = pa.copy()
                pb[:3, :3] = axis @ (BOX_UPRIGHT if kind == "box" else np.eye(3))
                pb[:3, 3] = pa[:3, 3] + pa[:3, :3] @ [0.05 + OTHERS[kind][1]
                                                      + rng.uniform(1e-4, 0.02), 0.0,
                                                      rng.uniform(-0.2, 0.2)]
            else:
                pb = pose(pa[:3, 3] + rng.normal(scale=0.25, size=3), rng.normal(size=3),
                          rng.uniform(0, 3))
            if fcl_signed_distance(CYL, pa, other, pb).distance > 1e-5:
                out.append((f"{kind}-{k}", CYL, pa, other, pb))
                k += 1
    return out


RANDOM_PAIRS = _random_cylinder_pairs()
_REFERENCE: dict[str, float] = {}


@pytest.mark.parametrize(("name", "a", "pa", "b", "pb"), RANDOM_PAIRS,
                         ids=[c[0] for c in RANDOM_PAIRS])
@pytest.mark.usefixtures("kernel_path")
def test_cylinder_pairs_match_an_independent_reference(name: str, a: CollisionShape,
                                                       pa: Array, b: CollisionShape,
                                                       pb: Array) -> None:
    """Random and nearly parallel poses: the distance is the reference's to 1e-12 m, never
    above it (the reference is an upper bound), the witnesses lie on the surfaces, and the
    slab between the two support planes normal to the witness direction (support
    functions written here) is as wide as the distance: the pair is optimal."""
    if name not in _REFERENCE:
        _REFERENCE[name] = _reference_distance(a, pa, b, pb)
    ref = _REFERENCE[name]
    w = shape_distance(a, pa, b, pb)
    assert w.distance == pytest.approx(ref, abs=1e-12)
    assert w.distance <= ref + 1e-14
    slab = -_support(b, pb, -w.normal) - _support(a, pa, w.normal)
    assert slab <= w.distance + 1e-14 and slab == pytest.approx(w.distance, abs=1e-12)
    np.testing.assert_allclose(w.point_b - w.point_a, w.distance * w.normal, atol=1e-13)
    assert_on_surface(a, pa, w.point_a, w.normal)
    assert_on_surface(b, pb, w.point_b, -w.normal)
    flipped = shape_distance(b, pb, a, pa)
    assert flipped.distance == pytest.approx(ref, abs=1e-12)


@pytest.mark.usefixtures("kernel_path")
def test_mesh_cylinder_pairs_polish_like_the_box() -> None:
    """A mesh with a box's vertices (numpy polish with facet/edge/vertex Jacobians) is as
    far from a cylinder as that box (the C kernel on the native path)."""
    half = np.array([0.15, 0.05, 0.03])
    corners = [[x, y, z] for x in (-1, 1) for y in (-1, 1) for z in (-1, 1)] * half
    mesh = make_shape({"type": "mesh", "vertices": corners.tolist()}, "m")
    plain = box(*(2 * half))
    rng = np.random.default_rng(8)
    checked = 0
    for k in range(16):
        pb = pose(rng.normal(scale=0.25, size=3), rng.normal(size=3), rng.uniform(0, 3))
        if k % 4 == 0:  # leaning beside the cylinder
            pb, _ = _side_by_side("box", "lean", math.radians(rng.uniform(0.1, 3.0)), 1e-3)
        ref = shape_distance(CYL, pose(), plain, pb)
        if ref.distance <= 1e-5:
            continue
        w = shape_distance(CYL, pose(), mesh, pb)
        assert w.distance == pytest.approx(ref.distance, abs=1e-12)
        assert polish_pair(CYL, pose(), mesh, pb).certified
        checked += 1
    assert checked >= 10


@pytest.mark.usefixtures("kernel_path")
def test_penetrating_and_touching_cylinder_pairs() -> None:
    """fcl's signed distance answers penetration (cylinders crossing 0.02 m deep: fcl's
    EPA to ~1e-5); touching pairs come out at zero, not negative."""
    other = cylinder(0.03, 0.4)
    crossing = pose((0.06, 0.0, 0.0), (1, 0, 0), math.pi / 2)
    w = shape_distance(CYL, pose(), other, crossing)
    assert w.distance == pytest.approx(-0.02, abs=1e-5)
    touching = pose((0.08, 0.0, 0.0), (1, 0, 0), math.pi / 2)
    w = shape_distance(CYL, pose(), other, touching)
    assert w.distance == pytest.approx(0.0, abs=1e-9)
    assert np.linalg.norm(w.normal) == pytest.approx(1.0)


@pytest.mark.usefixtures("kernel_path")
def test_polish_rejects_non_finite_input() -> None:
    bad = pose()
    bad[0, 3] = np.nan
    with pytest.raises(CollisionError, match="non-finite"):
        polish_pair(CYL, pose(), OTHERS["box"][0], bad)
    with pytest.raises(CollisionError, match="non-finite"):
        polish_pair(CYL, pose(), OTHERS["box"][0], pose((1, 0, 0)), np.array([np.inf, 0, 0]))
    with pytest.raises(CollisionError, match="non-finite"):
        shape_distance(CYL, bad, OTHERS["box"][0], pose((1, 0, 0)))


SMALL = box(0.4, 0.4, 0.4)
R2 = math.sqrt(2.0)


def _axis(axis: int, side: float) -> Array:
    e = np.zeros(3)
    e[axis] = side
    return e


def _first_facing(axis: int, side: float) -> Array:
    """SMALL's first vertex (binary order of the signs, x major) on its face towards the
    origin, relative to its centre: its coordinate along ``axis`` is ``−side``, the others
    −0.2 (the witness the tie rule picks among the face's four)."""
    v = np.full(3, -0.2)
    v[axis] = -0.2 * side
    return v


@pytest.mark.parametrize("side", [1.0, -1.0])
@pytest.mark.parametrize("axis", [0, 1, 2])
@pytest.mark.usefixtures("kernel_path")
def test_golden_box_box_along_every_axis(axis: int, side: float) -> None:
    """The 0.4 m cube 2 m from the unit cube along ±x, ±y, ±z: 2 − 0.5 − 0.2 = 1.3, normal
    ±e; parallel faces: the witness on the small cube is its first vertex on the facing
    face, the one on the unit cube its foot on the face x = ±0.5 (a vertex–face pair)."""
    e = _axis(axis, side)
    w = shape_distance(UNIT, pose(), SMALL, pose(2.0 * e))
    assert w.distance == pytest.approx(1.3, abs=1e-12)
    np.testing.assert_allclose(w.normal, e, atol=1e-12)
    pb = 2.0 * e + _first_facing(axis, side)
    np.testing.assert_allclose(w.point_b, pb, atol=1e-12)
    np.testing.assert_allclose(w.point_a, pb - 1.3 * e, atol=1e-12)
    # and seen from the small cube
    w = shape_distance(SMALL, pose(2.0 * e), UNIT, pose())
    assert w.distance == pytest.approx(1.3, abs=1e-12)
    np.testing.assert_allclose(w.normal, -e, atol=1e-12)
    np.testing.assert_allclose(w.point_a, pb, atol=1e-12)


@pytest.mark.parametrize("side", [1.0, -1.0])
@pytest.mark.parametrize("axis", [0, 1, 2])
@pytest.mark.usefixtures("kernel_path")
def test_golden_box_box_penetration_along_every_axis(axis: int, side: float) -> None:
    """Unit cubes 0.8 m apart along ±e overlap by 0.2: d = −0.2, normal ±e (a's face normal
    comes first among the tied axes), the witness on a its first vertex (binary order) on the
    face x_axis = ±0.5, the one on b 0.2 back inside a."""
    e = _axis(axis, side)
    w = shape_distance(UNIT, pose(), UNIT, pose(0.8 * e))
    assert w.distance == pytest.approx(-0.2, abs=1e-12)
    np.testing.assert_allclose(w.normal, e, atol=1e-12)
    pa = np.full(3, -0.5)
    pa[axis] = 0.5 * side
    np.testing.assert_allclose(w.point_a, pa, atol=1e-12)
    np.testing.assert_allclose(w.point_b, pa - 0.2 * e, atol=1e-12)


@pytest.mark.usefixtures("kernel_path")
def test_golden_box_box_rotated_by_hand() -> None:
    """Rotated cubes, witnesses by hand.

    * the unit cube turned π/4 about z at (2, 0, 0): its edge x = 2 − √½, y = 0 faces the
      face x = 0.5: d = 1.5 − √½; the edge's first vertex (local signs (−, +, −)) at
      z = −0.5;
    * turned π/4 about x at (0, 2, 0): the edge y = 2 − √½, z = 0, local signs (−, −, +)
      first: x = −0.5;
    * edge across edge: a turned π/4 about x (its top edge along x at z = √½), b turned π/4
      about y at (0, 0, 2) (its bottom edge along y at z = 2 − √½): d = 2 − √2, the
      crossing points on the z axis;
    * a vertex on a face: b turned so that a diagonal is vertical, at height 0.5 + √¾ +
      0.1: its lowest vertex is 0.1 above the top face, straight above the origin.
    """
    h = math.sqrt(0.5)
    w = shape_distance(UNIT, pose(), UNIT, pose((2, 0, 0), (0, 0, 1), math.pi / 4))
    assert w.distance == pytest.approx(1.5 - h, abs=1e-12)
    np.testing.assert_allclose(w.point_b, [2 - h, 0, -0.5], atol=1e-12)
    np.testing.assert_allclose(w.point_a, [0.5, 0, -0.5], atol=1e-12)
    np.testing.assert_allclose(w.normal, [1, 0, 0], atol=1e-12)
    w = shape_distance(UNIT, pose(), UNIT, pose((0, 2, 0), (1, 0, 0), math.pi / 4))
    assert w.distance == pytest.approx(1.5 - h, abs=1e-12)
    np.testing.assert_allclose(w.point_b, [-0.5, 2 - h, 0], atol=1e-12)
    np.testing.assert_allclose(w.point_a, [-0.5, 0.5, 0], atol=1e-12)
    np.testing.assert_allclose(w.normal, [0, 1, 0], atol=1e-12)
    w = shape_distance(UNIT, pose((0, 0, 0), (1, 0, 0), math.pi / 4), UNIT,
                       pose((0, 0, 2), (0, 1, 0), math.pi / 4))
    assert w.distance == pytest.approx(2 - R2, abs=1e-12)
    np.testing.assert_allclose(w.point_a, [0, 0, h], atol=1e-12)
    np.testing.assert_allclose(w.point_b, [0, 0, 2 - h], atol=1e-12)
    np.testing.assert_allclose(w.normal, [0, 0, 1], atol=1e-12)
    corner = pose((0, 0, 0.6 + math.sqrt(0.75)), (1, -1, 0), math.atan(R2))
    w = shape_distance(UNIT, pose(), UNIT, corner)
    assert w.distance == pytest.approx(0.1, abs=1e-12)
    np.testing.assert_allclose(w.point_b, [0, 0, 0.6], atol=1e-12)
    np.testing.assert_allclose(w.point_a, [0, 0, 0.5], atol=1e-12)
    np.testing.assert_allclose(w.normal, [0, 0, 1], atol=1e-12)


@pytest.mark.usefixtures("kernel_path")
def test_golden_concentric_and_touching_boxes() -> None:
    """Equal concentric cubes: every axis ties at overlap 1; the first (a's +x) wins with the
    +u side: d = −1, n = +x, a's first vertex on x = 0.5. Cubes touching face to face along y:
    d = 0 and the normal is the separating axis +y."""
    w = shape_distance(UNIT, pose(), UNIT, pose())
    assert w.distance == pytest.approx(-1.0, abs=1e-12)
    np.testing.assert_allclose(w.normal, [1, 0, 0], atol=1e-12)
    np.testing.assert_allclose(w.point_a, [0.5, -0.5, -0.5], atol=1e-12)
    np.testing.assert_allclose(w.point_b, [-0.5, -0.5, -0.5], atol=1e-12)
    w = shape_distance(UNIT, pose(), UNIT, pose((0, 1, 0)))
    assert w.distance == pytest.approx(0.0, abs=1e-12)
    np.testing.assert_allclose(w.normal, [0, 1, 0], atol=1e-12)
    np.testing.assert_allclose(w.point_a, w.point_b, atol=1e-12)
    assert w.point_a[1] == pytest.approx(0.5, abs=1e-12)
