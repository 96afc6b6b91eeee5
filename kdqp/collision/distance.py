"""Exact signed distances, witness points and normals between collision shapes.

Conventions: for shapes ``a`` and ``b`` the result has the signed distance ``d`` [m]
(negative: penetration depth, the smallest translation separating them), the witness
points ``p_a`` on the surface of ``a`` and ``p_b`` on the surface of ``b`` (world
frame) and the unit normal ``n`` pointing from ``a`` to ``b``, with ``p_b = p_a + d n``.
Moving ``b`` along ``n`` (or ``a`` along ``−n``) increases ``d`` at rate one.

Why kdqp does not simply call ``fcl.distance`` (python-fcl 0.7):

* box–box (and convex mesh) distances are wrong off the x axis: two unit boxes 3.0 m
  apart along y or z give 2.236 with either GJK solver type (``GST_LIBCCD``,
  ``GST_INDEP``), the solver type being ignored;
* GJK stops at 1e-6, so capsule–box and cylinder–box distances are off by up to ~1e-5 m
  (the velocity damper needs far better to keep ``d ≥ d_s − 1e-6``);
* unsigned mode returns −1 for any penetration; signed mode hangs on near-coincident
  spheres and segfaults on NaN transforms; a reused ``DistanceResult`` keeps a stale
  minimum.

So sphere, capsule, box and mesh pairs use kdqp's closed-form/enumeration routines
(cores are points, segments and polytopes, possibly swept by a ball): separated cores by
enumerating vertex–face and edge–edge feature pairs (exact for convex polytopes), and
penetration by the separating-axis theorem, whose smallest overlap over the face normals
and edge–edge cross products **is** the penetration depth of convex polytopes. Only pairs
with a cylinder reach fcl (fresh request and result per query, inputs checked finite),
and a separated fcl answer is then polished (:func:`polish_pair`).

The polish solves for the fixed point of alternating exact projections,
``y = P_B(P_A(y))``, by safeguarded Newton steps. Plain alternating projections converge
linearly at a rate that tends to 1 exactly where cylinders matter: long shapes side by
side at a small angle θ (rate 1 − O(θ²) along their axes), or leaning so that the closest
points sit at an end (2000 of them left errors up to ~4e-6 m). The Newton steps use the
projections' Jacobians, are cut at the first boundary of the projections' pieces, and
fall back to a plain step when they do not shorten the pair. The result is certified:
``min_{y ∈ B} n·y − max_{x ∈ A} n·x`` (the support planes normal to the witness direction)
is a lower bound of the distance, and the iteration stops when it is within
:data:`POLISH_GAP` (1e-13 m) of the witness distance ``|p_b − p_a|``, an upper bound.

Every query has a numpy implementation (the reference) and a C one
(:class:`NumpyShapes`, :class:`NativeShapes` of :class:`kdqp.kernels.ShapeKernels`; README,
"What runs in C"), chosen by the ``kernels`` argument or the process-wide choice; ties among
equivalent features are resolved to the first within :data:`CORE_TIE` on both paths.
"""

from __future__ import annotations

import functools
import math
import time
from dataclasses import dataclass

import numpy as np

from kdqp import kernels as _kernels
from kdqp.collision.geometry import CollisionError, CollisionShape, Polytope
from kdqp.kernels import ShapeKernels
from kdqp.se3 import Array

#: Distances below this are zero (normals from other features) [m].
_EPS = 1e-12
#: Polish of cylinder pairs (:func:`polish_pair`; the C kernel has the same values):
#: Newton iterations, and step halvings of each line search;
POLISH_ITERATIONS = 60
POLISH_LINE_SEARCH = 20
#: certified when distance − dual ≤ POLISH_GAP [m]; the points meet below POLISH_TOUCH [m];
POLISH_GAP = 1e-13
POLISH_TOUCH = 1e-13
#: and the last step moved the point on b by at most POLISH_STEP [m] (converged);
POLISH_STEP = 1e-9
#: singular values of I − J_B J_A below POLISH_SINGULAR are flat directions, residuals
#: along them below POLISH_DEAD_ZONE [m] rounding; region boundaries closer than
#: POLISH_CROSSING [m] along a step are ignored;
POLISH_SINGULAR = 1e-14
POLISH_DEAD_ZONE = 1e-14
POLISH_CROSSING = 1e-12
#: a step may lengthen the pair by POLISH_SLACK [m] (rounding) if it shrinks the gap;
#: POLISH_STALL iterations improving neither by more than POLISH_STALL_STEP [m] end it.
POLISH_SLACK = 1e-15
POLISH_STALL = 3
POLISH_STALL_STEP = 1e-16
#: Shape codes of the C polish (exported by the extension as ``CONSTANTS``).
NATIVE_SHAPE = {"sphere": 0, "capsule": 1, "box": 2, "cylinder": 3}
#: Penetrating segment–box pairs: the segment end deeper by less than this is a tie [m].
DEPTH_TIE = 1e-12
#: Polytope cores (:func:`_core_distance`): separating axes, closest feature pairs and
#: deepest vertices within CORE_TIE [m] of the best are ties, resolved to the first in
#: order, so that rounding (numpy or C) does not choose among equivalent features (parallel
#: faces, equal overlaps); the distance is then within CORE_TIE of the smallest.
CORE_TIE = 1e-12
#: Queries and wall time [s] spent in python-fcl, building its objects included (for the
#: benchmark's fcl share).
FCL_STATS: dict[str, float] = {"calls": 0, "seconds": 0.0}


@dataclass
class Witness:
    """Signed distance between two shapes.

    Attributes:
        distance: Signed distance [m] (negative: penetration depth).
        point_a: Witness point on shape a, world frame (3,) [m].
        point_b: Witness point on shape b, world frame (3,) [m].
        normal: Unit normal from a to b, world frame (3,).
    """

    distance: float
    point_a: Array
    point_b: Array
    normal: Array


# -- batched closed forms --------------------------------------------------------------
def _f64(x: Array) -> Array:
    """``x`` as a C-contiguous float64 array (no copy when it already is one)."""
    return np.ascontiguousarray(x, dtype=np.float64)


def _batch_ok(m: int, points: tuple[Array, ...], radii: tuple[Array, ...]) -> bool:
    """Whether batch inputs have exactly the shapes the C kernels take: M×3 and (M,).

    Anything else (broadcast radii, other ranks) stays on the numpy path.
    """
    return m >= 0 and all(p.shape == (m, 3) for p in points) \
        and all(r.shape == (m,) for r in radii)


def _clip01(x: Array) -> Array:
    return np.minimum(np.maximum(x, 0.0), 1.0)


def closest_segment_params(p1: Array, d1: Array, p2: Array, d2: Array) -> tuple[Array, Array]:
    """Parameters ``(s, t) ∈ [0, 1]²`` of the closest points ``p1 + s d1``, ``p2 + t d2``.

    Batched over the leading axis (M×3 inputs, M outputs); degenerate (zero-length)
    segments are points. Closed form of Ericson, *Real-Time Collision Detection*, 5.1.9:
    the unconstrained ``s`` (for parallel or degenerate segments the point of the first
    segment closest to ``p2``), then ``t`` for that ``s``; when ``t`` is clamped, ``s`` is
    recomputed for the clamped ``t``.
    """
    m = np.stack([d1, d2, p1 - p2], axis=1)  # M×3×3
    gram = m @ m.transpose(0, 2, 1)  # all the dot products at once
    a, e, b = gram[:, 0, 0], gram[:, 1, 1], gram[:, 0, 1]
    c, f = gram[:, 0, 2], gram[:, 1, 2]
    a_safe = np.maximum(a, 1e-300)
    e_safe = np.maximum(e, 1e-300)
    denom = a * e - b * b
    general = denom > 1e-12 * a * e
    s = np.where(general, _clip01((b * f - c * e) / np.where(general, denom, 1.0)),
                 _clip01(-c / a_safe))
    t = (b * s + f) / e_safe
    tc = _clip01(t)
    s = np.where(t != tc, _clip01((b * tc - c) / a_safe), s)
    return s, tc


def _any_perpendicular(d: Array) -> Array:
    """A unit vector perpendicular to each row of ``d`` (M×3); x when ``d`` is zero."""
    trial = np.where(np.abs(d[:, :1]) < 0.9, np.array([[1.0, 0.0, 0.0]]),
                     np.array([[0.0, 1.0, 0.0]]))
    out = np.cross(d, trial)
    norm = np.linalg.norm(out, axis=1, keepdims=True)
    return np.where(norm > _EPS, out / np.where(norm > _EPS, norm, 1.0),
                    np.array([[1.0, 0.0, 0.0]]))


def swept_segments(a0: Array, a1: Array, ra: Array, b0: Array, b1: Array, rb: Array,
                   params: bool = False, kernels: str | None = None) -> tuple[Array, ...]:
    """Signed distances between ball-swept segments (capsules; spheres: a0 = a1).

    Args:
        a0, a1: Segment ends of shape a (M×3) [m], world frame.
        ra: Sweep radii of a (M,) [m].
        b0, b1: Segment ends of shape b (M×3) [m].
        rb: Sweep radii of b (M,) [m].
        params: Also return the segment parameters ``(s, t)`` of the closest points.
        kernels: ``"numpy"``, ``"native"`` or None (the process-wide choice).

    Returns:
        ``(d, p_a, p_b, n)``: (M,), (M×3), (M×3), (M×3) (and ``s, t`` (M,) with
        ``params``). Exact for every input, also for coincident centres (the normal is
        then any unit vector perpendicular to the segments, and ``d = −(ra + rb)``, the
        true depth).
    """
    out = shape_kernels(_kernels.resolve(kernels)).segments(a0, a1, ra, b0, b1, rb)
    return out if params else out[:4]


def _swept_segments_numpy(a0: Array, a1: Array, ra: Array, b0: Array, b1: Array, rb: Array
                          ) -> tuple[Array, ...]:
    """:func:`swept_segments` in numpy: ``(d, p_a, p_b, n, s, t)``."""
    da = a1 - a0
    db = b1 - b0
    s, t = closest_segment_params(a0, da, b0, db)
    ca = a0 + s[:, None] * da
    cb = b0 + t[:, None] * db
    diff = cb - ca
    core = np.sqrt((diff * diff).sum(axis=1))
    ok = core > _EPS
    n = diff / np.where(ok, core, 1.0)[:, None]
    if not ok.all():
        perp = np.cross(da, db)
        pn = np.linalg.norm(perp, axis=1, keepdims=True)
        fallback = np.where(pn > _EPS, perp / np.where(pn > _EPS, pn, 1.0),
                            _any_perpendicular(np.where(np.linalg.norm(da, axis=1,
                                                                       keepdims=True) > _EPS,
                                                        da, db)))
        n = np.where(ok[:, None], n, fallback)
    d = core - ra - rb
    return d, ca + ra[:, None] * n, cb - rb[:, None] * n, n, s, t


def swept_box(a0: Array, a1: Array, ra: Array, half: Array, features: bool = False,
              kernels: str | None = None) -> tuple[Array, ...]:
    """Signed distances between ball-swept segments and boxes, in each box's frame.

    The squared distance from ``p(t) = a0 + t (a1 − a0)`` to the box is a convex, C¹,
    piecewise quadratic function of ``t`` whose pieces end where a coordinate crosses a
    face plane, so its derivative is piecewise linear between those breakpoints: the
    minimiser is found exactly by locating the sign change of the derivative. Segments
    meeting the box go to the separating-axis depth (:func:`_segment_box_depth`).

    Args:
        a0, a1: Segment ends in the box frame (M×3) [m] (a0 = a1 for spheres).
        ra: Sweep radii (M,) [m].
        half: Box half extents (M×3) [m].
        features: Also return the distances at every breakpoint (see Returns).
        kernels: ``"numpy"``, ``"native"`` or None (the process-wide choice).

    Returns:
        ``(d, p_a, p_b, n)`` in the box frames: (M,), (M×3), (M×3), (M×3); with
        ``features`` also ``(fd, fa, fb, fn, t, ts)``: (M×8), (M×8×3) ×3, the same for the
        segment's points at the sorted breakpoints (index 0: ``a0``, 7: ``a1``; the other
        ones cross face planes, where the closest point jumps to when the segment turns
        parallel to a face), ``fd = inf`` for points inside the box; the segment
        parameter of the closest point (M,) and of the breakpoints (M×8).
    """
    return shape_kernels(_kernels.resolve(kernels)).segment_box(a0, a1, ra, half, features)


def _box_breakpoints(a0: Array, b: Array, half: Array, features: bool
                     ) -> tuple[Array, Array, Array, Array]:
    """Segment parameters ``ts`` (M×8: 0, the six face-plane crossings clipped to [0, 1]
    (sorted with ``features``), 1), the points there, their closest box points and the
    residuals (M×8×3 each), box frame."""
    m = a0.shape[0]
    inv = 1.0 / np.where(np.abs(b) > 1e-300, b, np.inf)  # 0 for axes the segment spans not
    bp = np.empty((m, 6))
    bp[:, :3] = (half - a0) * inv
    bp[:, 3:] = (-half - a0) * inv
    ts = np.empty((m, 8))
    ts[:, 0] = 0.0
    ts[:, 7] = 1.0
    # Sorted for the feature rows (neighbours are compared); the root search itself
    # only needs the largest breakpoint of negative slope and the smallest of another.
    ts[:, 1:7] = np.sort(_clip01(bp), axis=1) if features else _clip01(bp)
    pts = a0[:, None, :] + ts[:, :, None] * b[:, None, :]  # M×8×3
    box_pts = np.minimum(np.maximum(pts, -half[:, None, :]), half[:, None, :])
    return ts, pts, box_pts, pts - box_pts


def _closest_parameter(ts: Array, grad: Array) -> Array:
    """The minimiser ``t`` (M,) of the squared distance from the derivative ``grad`` at the
    breakpoints ``ts`` (nondecreasing in t, linear between breakpoints: its root)."""
    neg = grad < 0.0
    t_lo = np.where(neg, ts, -1.0).max(axis=1)  # −1: none (the minimum is at t = 0)
    t_hi = np.where(neg, 2.0, ts).min(axis=1)  # 2: none (the minimum is at t = 1)
    g_lo = np.where(neg, grad, -1e300).max(axis=1)  # finite sentinels: no inf − inf
    g_hi = np.where(neg, 1e300, grad).min(axis=1)
    t_root = t_lo - g_lo * (t_hi - t_lo) / (g_hi - g_lo)
    return np.where(t_lo < 0.0, 0.0, np.where(t_hi > 1.0, 1.0,
                                               np.minimum(np.maximum(t_root, t_lo), t_hi)))


def _swept_box_numpy(a0: Array, a1: Array, ra: Array, half: Array, features: bool
                     ) -> tuple[Array, ...]:
    """:func:`swept_box` in numpy."""
    b = a1 - a0
    ts, pts, box_pts, res = _box_breakpoints(a0, b, half, features)
    t = _closest_parameter(ts, (res @ b[:, :, None])[:, :, 0])
    ca = a0 + t[:, None] * b
    cb = np.minimum(np.maximum(ca, -half), half)
    diff = cb - ca
    core = np.sqrt((diff * diff).sum(axis=1))
    ok = core > _EPS
    n = diff / np.where(ok, core, 1.0)[:, None]
    d = core - ra
    pa = ca + ra[:, None] * n
    pb = cb
    for i in np.flatnonzero(~ok):  # the segment meets the box: separating-axis depth
        d[i], pa[i], pb[i], n[i] = _segment_box_depth(a0[i], a1[i], float(ra[i]), half[i])
    if not features:
        return d, pa, pb, n
    fcore = np.sqrt((res * res).sum(axis=2))
    fok = fcore > _EPS
    fn = -res / np.where(fok, fcore, 1.0)[..., None]
    fd = np.where(fok, fcore - ra[:, None], np.inf)
    return d, pa, pb, n, fd, pts + ra[:, None, None] * fn, box_pts, fn, t, ts


def _segment_box_depth(a0: Array, a1: Array, ra: float, half: Array
                       ) -> tuple[float, Array, Array, Array]:
    """Penetration of a swept segment meeting a box (box frame)."""
    seg = np.vstack([a0, a1])
    box = Polytope(np.array([[x, y, z] for x in (-1, 1) for y in (-1, 1) for z in (-1, 1)],
                            float) * half, np.zeros((0, 3), int), np.vstack([np.eye(3),
                                                                            -np.eye(3)]),
                   np.concatenate([half, half]), np.zeros((0, 2), int), np.eye(3))
    dirs = _segment_dirs(seg)
    depth, n = _sat(seg, np.zeros((0, 3)), dirs, box.vertices, box.normals, box.edge_dirs)
    if depth is None:  # touching (to rounding): the core distance is zero
        depth = 0.0
    # The deepest end along n; a0 unless a1 is deeper by more than DEPTH_TIE (for an
    # edge-edge axis n is perpendicular to the segment: both ends are equally deep, and
    # rounding must not pick one).
    pa_core = seg[1] if float(seg[1] @ n) > float(seg[0] @ n) + DEPTH_TIE else seg[0]
    pa = pa_core + ra * n
    d = -depth - ra
    return d, pa, pa + d * n, n


# -- polytopes -------------------------------------------------------------------------
def _segment_dirs(seg: Array) -> Array:
    d = seg[1] - seg[0]
    norm = float(np.linalg.norm(d))
    return (d / norm)[None] if norm > _EPS else np.zeros((0, 3))


def _sat(va: Array, na: Array, da: Array, vb: Array, nb: Array, db: Array,
         tie: float = 0.0) -> tuple[float | None, Array]:
    """Separating-axis test of two convex cores given by vertices, facet normals, edge dirs.

    The axes are ``na``, then ``nb``, then the unit cross products ``da[i] × db[j]`` (row
    major, those of norm above 1e-9), all world frame. For each axis ``u`` the gaps
    ``bmin − amax`` (b on the +u side) and ``amin − bmax`` (b on the −u side) of the
    projected cores; the gap of the axis is the larger one, and the overlap its negative.

    Args:
        va, vb: Core vertices (V×3) [m].
        na, nb: Facet normals (N×3, unit).
        da, db: Edge directions (D×3, unit).
        tie: Gaps within ``tie`` [m] of the largest are ties, resolved to the first axis
            (and the +u side within ``tie``): 0 is plain ``argmax``; the polytope cores use
            :data:`CORE_TIE` so that rounding does not pick among equivalent axes.

    Returns:
        ``(depth, n)``: ``depth`` is the penetration depth (≥ 0) and ``n`` the unit
        direction (a to b) along which it is smallest, or ``(None, n)`` with ``n`` the
        best separating axis when the cores are apart (or touching: the largest gap is at
        least ``−tie``).
    """
    axes = [na, nb]
    if da.shape[0] and db.shape[0]:
        cr = np.cross(da[:, None, :], db[None, :, :]).reshape(-1, 3)
        norm = np.linalg.norm(cr, axis=1)
        keep = norm > 1e-9
        axes.append(cr[keep] / norm[keep, None])
    u = np.vstack(axes)
    pa = va @ u.T
    pb = vb @ u.T
    amin, amax = pa.min(axis=0), pa.max(axis=0)
    bmin, bmax = pb.min(axis=0), pb.max(axis=0)
    gap_pos = bmin - amax  # b on the +u side
    gap_neg = amin - bmax  # b on the −u side
    gap = np.maximum(gap_pos, gap_neg)
    top = float(gap.max())
    best = int(np.argmax(gap >= top - tie))  # the overlap amax − bmin or bmax − amin: −gap
    sign = 1.0 if gap_pos[best] >= gap_neg[best] - tie else -1.0
    if top >= -tie:
        return None, sign * u[best]
    return float(-gap[best]), sign * u[best]


def closest_on_triangles(points: Array, tri: Array) -> tuple[Array, Array]:
    """Closest points on triangles: all point × triangle combinations.

    Args:
        points: P×3 [m].
        tri: Triangles as F×3×3 vertex coordinates [m].

    Returns:
        ``(closest, dist)``: P×F×3 closest points and P×F distances.
    """
    a, b, c = tri[:, 0], tri[:, 1], tri[:, 2]
    ab, ac = b - a, c - a
    nrm = np.cross(ab, ac)
    nn = np.einsum("ij,ij->i", nrm, nrm)
    ap = points[:, None, :] - a[None]  # P×F×3
    # Barycentric coordinates of the projection onto the plane.
    v = np.einsum("pfj,fj->pf", np.cross(ap, ac[None]), nrm) / nn
    w = np.einsum("pfj,fj->pf", np.cross(ab[None], ap), nrm) / nn
    inside = (v >= 0.0) & (w >= 0.0) & (v + w <= 1.0)
    proj = a[None] + v[..., None] * ab[None] + w[..., None] * ac[None]
    best = proj
    best_d = np.where(inside, np.linalg.norm(points[:, None, :] - proj, axis=2), np.inf)
    npnt, nf = points.shape[0], tri.shape[0]
    pp = np.repeat(points, nf, axis=0)
    for s0, s1 in ((a, b), (b, c), (c, a)):
        e0 = np.tile(s0, (npnt, 1))
        e1 = np.tile(s1, (npnt, 1))
        _, t = closest_segment_params(pp, np.zeros_like(pp), e0, e1 - e0)
        q = (e0 + t[:, None] * (e1 - e0)).reshape(npnt, nf, 3)
        dq = np.linalg.norm(points[:, None, :] - q, axis=2)
        better = dq < best_d
        best = np.where(better[..., None], q, best)
        best_d = np.where(better, dq, best_d)
    return best, best_d


@dataclass
class _Core:
    """A shape's core placed in the world: vertices, triangles, edges, normals, dirs."""

    vertices: Array
    triangles: Array  # F×3×3 coordinates
    edges: Array  # E×2×3 coordinates
    normals: Array
    dirs: Array
    radius: float


def _core(shape: CollisionShape, pose: Array) -> _Core:
    rot, pos = pose[:3, :3], pose[:3, 3]
    if shape.polytope is not None:
        p = shape.polytope
        v = p.vertices @ rot.T + pos
        return _Core(v, v[p.triangles], v[p.edges], p.normals @ rot.T, p.edge_dirs @ rot.T,
                     0.0)
    z = rot[:, 2] * shape.half_length
    seg = np.vstack([pos - z, pos + z])
    return _Core(seg, np.zeros((0, 3, 3)), seg[None], np.zeros((0, 3)), _segment_dirs(seg),
                 shape.radius)


def _core_distance(a: _Core, b: _Core) -> Witness:
    """Signed distance of two cores swept by their radii (a polytope among them).

    Penetration (the largest separating-axis gap below ``−CORE_TIE``): the depth and axis
    of :func:`_sat`, the witness on a its deepest vertex along the normal (the first within
    :data:`CORE_TIE`). Else the closest of the feature pairs, in the order a's vertices ×
    b's triangles, b's vertices × a's triangles, a's edges × b's edges (each row major): the
    first pair within :data:`CORE_TIE` of the smallest distance; the normal is the
    separating axis when the cores touch (≤ 1e-12 m). The C kernel ``core`` computes the
    same.
    """
    depth, n = _sat(a.vertices, a.normals, a.dirs, b.vertices, b.normals, b.dirs, CORE_TIE)
    ra, rb = a.radius, b.radius
    if depth is not None:
        proj = a.vertices @ n
        pa_core = a.vertices[int(np.argmax(proj >= proj.max() - CORE_TIE))]
        d = -depth - ra - rb
        pa = pa_core + ra * n
        return Witness(d, pa, pa + d * n, n)
    blocks: list[tuple[Array, Array, Array]] = []  # (distances, points on a, points on b)
    if b.triangles.shape[0]:
        q, dist = closest_on_triangles(a.vertices, b.triangles)
        pts_a = np.broadcast_to(a.vertices[:, None, :], q.shape)
        blocks.append((dist.ravel(), pts_a.reshape(-1, 3), q.reshape(-1, 3)))
    if a.triangles.shape[0]:
        q, dist = closest_on_triangles(b.vertices, a.triangles)
        pts_b = np.broadcast_to(b.vertices[:, None, :], q.shape)
        blocks.append((dist.ravel(), q.reshape(-1, 3), pts_b.reshape(-1, 3)))
    ea, eb = a.edges, b.edges
    na, nb = ea.shape[0], eb.shape[0]
    a0 = np.repeat(ea[:, 0], nb, axis=0)
    a1 = np.repeat(ea[:, 1], nb, axis=0)
    b0 = np.tile(eb[:, 0], (na, 1))
    b1 = np.tile(eb[:, 1], (na, 1))
    s, t = closest_segment_params(a0, a1 - a0, b0, b1 - b0)
    ca = a0 + s[:, None] * (a1 - a0)
    cb = b0 + t[:, None] * (b1 - b0)
    blocks.append((np.linalg.norm(cb - ca, axis=1), ca, cb))
    smallest = min(float(blk[0].min()) for blk in blocks)
    for dist, pts_a, pts_b in blocks:
        hit = dist <= smallest + CORE_TIE
        if hit.any():
            k = int(np.argmax(hit))
            best_d, best_a, best_b = float(dist[k]), pts_a[k], pts_b[k]
            break
    if best_d > 1e-12:
        n = (best_b - best_a) / best_d
    pa = best_a + ra * n
    pb = best_b - rb * n
    return Witness(best_d - ra - rb, pa, pb, n)


# -- cylinder pairs: python-fcl, then the certified polish --------------------------
def project(shape: CollisionShape, pose: Array, point: Array,
            kernels: str | None = None) -> Array:
    """Closest point of a shape (solid) to a world point (3,) [m], world frame.

    The projection of :func:`_project_jacobian` (which also gives its Jacobian);
    ``kernels``: ``"numpy"``, ``"native"`` or None (the process-wide choice).
    """
    return _project_jacobian(shape, pose, point, shape_kernels(_kernels.resolve(kernels)))[0]


def _mesh_closest(poly: Polytope, p: Array) -> tuple[int, Array]:
    """Closest point of a convex polytope (solid) to a point, shape frame.

    Args:
        poly: The polytope.
        p: The point (3,) [m], shape frame.

    Returns:
        ``(k, q)``: ``k = −1`` and ``q = p`` when ``p`` is inside, else the first closest
        triangle and the closest point on it (3,) [m] (numpy;
        :meth:`NativeShapes.mesh_project` is the C kernel).
    """
    if np.all(poly.normals @ p <= poly.offsets):
        return -1, p
    close, dist = closest_on_triangles(p[None], poly.vertices[poly.triangles])
    k = int(np.argmin(dist[0]))
    return k, close[0, k]


def fcl_signed_distance(shape_a: CollisionShape, pose_a: Array, shape_b: CollisionShape,
                        pose_b: Array) -> Witness:
    """One python-fcl signed-distance query with kdqp's guards.

    Both poses must be finite (checked: fcl segfaults on NaN with signed distance); the
    request and result objects are fresh for every call (a reused ``DistanceResult``
    keeps the smallest distance of earlier calls).

    Raises:
        CollisionError: non-finite pose or an fcl failure.
    """
    import fcl

    if not (np.isfinite(pose_a).all() and np.isfinite(pose_b).all()):
        raise CollisionError("non-finite pose passed to a distance query")
    tic = time.perf_counter()  # FCL_STATS: every python-fcl call (objects and query)
    try:
        oa = fcl.CollisionObject(shape_a.fcl_geometry(),
                                 fcl.Transform(pose_a[:3, :3], pose_a[:3, 3]))
        ob = fcl.CollisionObject(shape_b.fcl_geometry(),
                                 fcl.Transform(pose_b[:3, :3], pose_b[:3, 3]))
        request = fcl.DistanceRequest(enable_nearest_points=True, enable_signed_distance=True)
        result = fcl.DistanceResult()
        d = float(fcl.distance(oa, ob, request, result))
        pa, pb = (np.array(p, dtype=float) for p in result.nearest_points)
    except Exception as exc:  # fcl raises plain RuntimeErrors and TypeErrors
        raise CollisionError(f"python-fcl distance query failed: {exc}") from exc
    finally:
        FCL_STATS["seconds"] += time.perf_counter() - tic
        FCL_STATS["calls"] += 1
    diff = pb - pa
    norm = math.sqrt(float(diff @ diff))
    if d < 0.0:
        n = -diff / norm if norm > _EPS else np.array([1.0, 0.0, 0.0])
        return Witness(d, pa, pa + d * n, n)
    n = diff / norm if norm > _EPS else np.array([1.0, 0.0, 0.0])
    return Witness(d, pa, pb, n)


_PolishState = tuple[Array, Array, Array, Array, float, float]


def _project_jacobian(shape: CollisionShape, pose: Array, point: Array,
                      shapes: ShapeKernels) -> tuple[Array, Array]:
    """Closest point of a solid to a world point, and the Jacobian of that projection.

    The projection onto a convex set is piecewise smooth; its Jacobian (symmetric, eigenvalues
    in [0, 1]) on each piece, in the shape frame: inside, ``I``; box, ``diag(free axes)``;
    cylinder, ``(r/ρ) t tᵀ`` on the radial plane outside the lateral surface (``t`` the
    circle's tangent) and ``0`` along the axis beyond a cap; sphere/capsule outside,
    ``(r/ρ)(I − u uᵀ)`` (``u`` from the closest core point) plus ``e_z e_zᵀ`` when that core
    point is inside the segment; mesh, the facet plane projection, an edge's ``e eᵀ`` or
    ``0`` at a vertex.

    Args:
        shape: The shape.
        pose: Its frame in the world (4×4).
        point: The world point (3,) [m].
        shapes: The kernels (meshes: their closest point).

    Returns:
        ``(closest, jacobian)``: the closest point (3,) [m] and ``∂closest/∂point`` (3×3),
        world frame.
    """
    rot, pos = pose[:3, :3], pose[:3, 3]
    p = rot.T @ (point - pos)
    q = p.copy()
    jac = np.eye(3)
    kind = shape.kind
    if kind == "box":
        half = shape.half_extents
        q = np.minimum(np.maximum(p, -half), half)
        jac[(0, 1, 2), (0, 1, 2)] = np.abs(p) <= half
    elif kind == "cylinder":
        rho = math.hypot(p[0], p[1])
        if rho > shape.radius:
            f = shape.radius / rho
            q[:2] *= f
            tangent = np.array([-p[1], p[0]]) / rho
            jac[:2, :2] = f * np.outer(tangent, tangent)
        if abs(p[2]) > shape.half_length:
            q[2] = math.copysign(shape.half_length, p[2])
            jac[2, 2] = 0.0
    elif shape.is_swept:
        h = shape.half_length
        z = min(max(float(p[2]), -h), h)
        off = p - np.array([0.0, 0.0, z])
        r_off = float(np.sqrt(off @ off))
        if r_off > shape.radius:
            f = shape.radius / r_off
            u = off / r_off
            q = np.array([0.0, 0.0, z]) + shape.radius * u
            jac = f * (np.eye(3) - np.outer(u, u))
            if h > 0.0 and abs(p[2]) <= h:  # closest core point inside the segment
                jac[2, 2] = 1.0
    else:
        q, jac = _project_mesh(shape, p, shapes)
    return rot @ q + pos, rot @ jac @ rot.T


def _project_mesh(shape: CollisionShape, p: Array, shapes: ShapeKernels
                  ) -> tuple[Array, Array]:
    """Closest point of a convex mesh to ``p`` and its Jacobian (shape frame)."""
    poly = shape.polytope
    assert poly is not None
    k, q = shapes.mesh_project(poly, p)
    if k < 0:
        return p, np.eye(3)
    a, b, c = poly.vertices[poly.triangles[k]]
    e0, e1, e2 = b - a, c - a, q - a
    d00, d01, d11 = e0 @ e0, e0 @ e1, e1 @ e1
    d20, d21 = e2 @ e0, e2 @ e1
    den = d00 * d11 - d01 * d01
    v = (d11 * d20 - d01 * d21) / den
    w = (d00 * d21 - d01 * d20) / den
    lam = np.array([1.0 - v - w, v, w])
    on_edge = lam <= 1e-9  # barycentric coordinates that vanish: q on an edge or a vertex
    if not on_edge.any():
        n = np.cross(e0, e1)
        n /= np.linalg.norm(n)
        return q, np.eye(3) - np.outer(n, n)
    if on_edge.sum() == 1:
        ends = np.array([a, b, c])[~on_edge]
        e = (ends[1] - ends[0]) / np.linalg.norm(ends[1] - ends[0])
        return q, np.outer(e, e)
    return q, np.zeros((3, 3))


def _support(shape: CollisionShape, pose: Array, n: Array) -> float:
    """Support function ``max_{x ∈ shape} n · x`` for a world unit vector ``n`` [m]."""
    rot, pos = pose[:3, :3], pose[:3, 3]
    m = rot.T @ n
    base = float(pos @ n)
    if shape.kind == "box":
        return base + float(np.abs(m) @ shape.half_extents)
    if shape.kind == "cylinder":
        return base + (shape.half_length * abs(m[2]) + shape.radius * math.hypot(m[0], m[1]))
    if shape.is_swept:
        return base + (shape.half_length * abs(m[2]) + shape.radius * float(np.sqrt(m @ m)))
    assert shape.polytope is not None
    return base + float(np.max(shape.polytope.vertices @ m))


def _crossing(shape: CollisionShape, pose: Array, point: Array, step: Array) -> float:
    """First ``α ∈ (0, 1]`` where ``point + α step`` crosses a boundary of the shape's
    projection pieces (box face planes, cylinder and capsule cap planes, the cylinder's
    lateral surface), 1 if none; crossings closer than :data:`POLISH_CROSSING` [m] along
    the step are ignored (the point may sit on a boundary)."""
    rot, pos = pose[:3, :3], pose[:3, 3]
    q = rot.T @ (point - pos)
    e = rot.T @ step
    length = float(np.sqrt(e @ e))
    if not length > 0.0 or shape.kind in ("sphere", "mesh"):
        return 1.0
    lo = POLISH_CROSSING / length
    best = 1.0
    planes = [(k, float(shape.half_extents[k])) for k in range(3)] if shape.kind == "box" \
        else [(2, shape.half_length)]
    for k, bound in planes:
        if e[k] != 0.0:
            for b in (bound, -bound):
                alpha = (b - q[k]) / e[k]
                if lo < alpha < best:
                    best = alpha
    if shape.kind == "cylinder":  # |q_xy + α e_xy| = r
        a2 = e[0] * e[0] + e[1] * e[1]
        b1 = q[0] * e[0] + q[1] * e[1]
        c0 = q[0] * q[0] + q[1] * q[1] - shape.radius * shape.radius
        disc = b1 * b1 - a2 * c0
        if a2 > 0.0 and disc >= 0.0:
            root = math.sqrt(disc)
            for alpha in ((-b1 - root) / a2, (-b1 + root) / a2):
                if lo < alpha < best:
                    best = alpha
    return float(best)


def _newton_step(ja: Array, jb: Array, r: Array) -> Array:
    """Newton step ``d`` of the fixed point ``y = P_B(P_A(y))``: ``(I − J_B J_A) d = r``.

    Solved by the SVD's pseudo-inverse. Along flat directions (singular value below
    :data:`POLISH_SINGULAR`: parallel faces, rulings or edges) the residual's component
    ``c`` becomes the long step ``c / POLISH_SINGULAR`` (a fixed point along a flat direction
    lies where a region ends, and the step is cut there by :func:`_crossing`), unless it is
    rounding (``|c| ≤`` :data:`POLISH_DEAD_ZONE`).
    """
    u, s, vt = np.linalg.svd(np.eye(3) - jb @ ja)
    step = np.zeros(3)
    for i in range(3):
        if s[i] >= POLISH_SINGULAR:
            step += vt[i] * (float(u[:, i] @ r) / s[i])
        else:
            c = float(vt[i] @ r)
            if abs(c) > POLISH_DEAD_ZONE:
                step += vt[i] * (c / POLISH_SINGULAR)
    return step


def _polish_numpy(a: CollisionShape, pose_a: Array, b: CollisionShape, pose_b: Array,
                  start: Array, shapes: ShapeKernels) -> tuple[_PolishState, int]:
    """:func:`polish_pair` in numpy (the C kernel's reference); returns the last state
    ``(p_a, p_b, J_A, J_B, distance, gap)`` and the number of evaluations."""

    def evaluate(y: Array) -> _PolishState:
        x, ja = _project_jacobian(a, pose_a, y, shapes)
        yb, jb = _project_jacobian(b, pose_b, x, shapes)
        diff = yb - x
        f = float(np.sqrt(diff @ diff))
        if f > 0.0:
            n = diff / f
            return x, yb, ja, jb, f, f + _support(b, pose_b, -n) + _support(a, pose_a, n)
        return x, yb, ja, jb, f, math.inf

    y = _project_jacobian(b, pose_b, start, shapes)[0]
    state = evaluate(y)
    evals, stall, moved = 1, 0, math.inf
    for _ in range(POLISH_ITERATIONS):
        x, yb, ja, jb, f, gap = state
        if (gap <= POLISH_GAP and f - gap > 0.0 and moved <= POLISH_STEP) or f <= POLISH_TOUCH:
            break
        step = _newton_step(ja, jb, yb - y)
        alpha = min(_crossing(a, pose_a, y, step), _crossing(b, pose_b, x, ja @ step))
        for _ls in range(POLISH_LINE_SEARCH):
            yc = _project_jacobian(b, pose_b, y + alpha * step, shapes)[0]
            trial = evaluate(yc)
            evals += 1
            if trial[4] <= f or (trial[4] <= f + POLISH_SLACK
                                 and (trial[5] < gap or trial[5] <= POLISH_GAP)):
                moved = float(np.linalg.norm(yc - y))
                y, state = yc, trial
                break
            alpha *= 0.5
        else:  # no descent along the Newton step: an alternating-projection step
            moved = float(np.linalg.norm(yb - y))
            y = yb
            state = evaluate(y)
            evals += 1
        if f - state[4] <= POLISH_STALL_STEP and gap - state[5] <= POLISH_STALL_STEP:
            stall += 1
            if stall >= POLISH_STALL:
                break
        else:
            stall = 0
    return state, evals


@dataclass
class Polished:
    """A pair refined by :func:`polish_pair`.

    Attributes:
        witness: The closest points found: ``distance = |p_b − p_a| ≥ 0`` [m], ``p_a`` on
            shape a, ``p_b`` on shape b (world frame), normal a → b (``[1, 0, 0]`` when
            the points coincide).
        dual: ``min_{y ∈ b} n·y − max_{x ∈ a} n·x`` for the witness normal ``n`` [m]: the
            width of the slab between the shapes' support planes, a lower bound of their
            distance (> 0: they are apart).
        evaluations: Projection pairs evaluated.
        certified: ``dual > 0`` and ``distance − dual ≤`` :data:`POLISH_GAP`: the shapes are
            apart and ``witness.distance`` is their distance to within that.
    """

    witness: Witness
    dual: float
    evaluations: int
    certified: bool


def polish_pair(shape_a: CollisionShape, pose_a: Array, shape_b: CollisionShape,
                pose_b: Array, start: Array | None = None, kernels: str | None = None
                ) -> Polished:
    """Closest points of two convex shapes, certified by a separating slab.

    Fixed point of alternating exact projections ``y ← P_B(P_A(y))`` (whose fixed points
    are the closest pairs of two convex sets), accelerated by Newton steps on
    ``y − P_B(P_A(y)) = 0`` with the projections' Jacobians (:func:`_project_jacobian`,
    :func:`_newton_step`). A step is cut where the linearisation stops holding (the first
    region boundary, :func:`_crossing`), projected onto b, halved up to
    :data:`POLISH_LINE_SEARCH` times until the pair distance does not grow (within
    :data:`POLISH_SLACK`, then the duality gap must shrink or stay certified), else replaced
    by a plain alternating step (which never increases it). The iteration stops when the
    duality gap ``distance − dual`` is at most :data:`POLISH_GAP` (certified) and the last
    step moved the point by at most :data:`POLISH_STEP` (converged), when the points meet
    (:data:`POLISH_TOUCH`), when neither distance nor gap improves for
    :data:`POLISH_STALL` iterations, or after :data:`POLISH_ITERATIONS`.

    Cylinders, spheres, capsules and boxes have a C kernel (README, "What runs in C");
    meshes are polished in numpy on both paths.

    Args:
        shape_a, shape_b: The shapes.
        pose_a, pose_b: Their frames in the world (4×4).
        start: World point (3,) [m] whose projection on b starts the iteration (default:
            the origin of a's frame).
        kernels: ``"numpy"``, ``"native"`` or None (the process-wide choice).

    Returns:
        The :class:`Polished` pair.

    Raises:
        CollisionError: non-finite poses or start.
    """
    if start is None:
        start = pose_a[:3, 3]
    out, evals = shape_kernels(_kernels.resolve(kernels)).polish(shape_a, pose_a, shape_b,
                                                                 pose_b, start)
    f, gap = float(out[9]), float(out[10])
    normal = out[6:9] if f > 0.0 else np.array([1.0, 0.0, 0.0])
    return Polished(Witness(f, out[0:3], out[3:6], normal), f - gap, evals,
                    bool(gap <= POLISH_GAP and f - gap > 0.0))


def _cylinder_distance(shape_a: CollisionShape, pose_a: Array, shape_b: CollisionShape,
                       pose_b: Array, kernels: str | None) -> Witness:
    """Signed distance of a pair with a cylinder: python-fcl, then the certified polish.

    fcl's signed distance (its guards: finite poses, fresh result) answers penetration; a
    separated (or touching) answer, good to ~1e-6 m only, is refined by
    :func:`polish_pair` from fcl's witness on b (from a's origin when fcl gives NaN
    witnesses, as it does for shapes touching exactly).
    """
    w = fcl_signed_distance(shape_a, pose_a, shape_b, pose_b)
    if w.distance < 0.0:
        return w
    start = w.point_b if np.isfinite(w.point_b).all() else None
    best = polish_pair(shape_a, pose_a, shape_b, pose_b, start, kernels).witness
    if best.distance > _EPS:
        return best
    return Witness(best.distance, best.point_a, best.point_b, w.normal)


# -- dispatch --------------------------------------------------------------------------
def _check_finite(*poses: Array) -> None:
    if not all(np.all(np.isfinite(p)) for p in poses):
        raise CollisionError("non-finite pose passed to a distance query")


def shape_distance(shape_a: CollisionShape, pose_a: Array, shape_b: CollisionShape,
                   pose_b: Array, kernels: str | None = None) -> Witness:
    """Signed distance between two placed shapes (the generic, one-pair path).

    Args:
        shape_a, shape_b: The shapes.
        pose_a, pose_b: Their frames in the world (4×4).
        kernels: ``"numpy"``, ``"native"`` or None (the process-wide choice).

    Returns:
        The :class:`Witness` (world frame).

    Raises:
        CollisionError: non-finite poses, or a failing fcl query (cylinder pairs).
    """
    if shape_a.kind == "cylinder" or shape_b.kind == "cylinder":
        return _cylinder_distance(shape_a, pose_a, shape_b, pose_b, kernels)  # checks poses
    if shape_b.is_swept and not shape_a.is_swept:
        return flip(shape_distance(shape_b, pose_b, shape_a, pose_a, kernels))
    shapes = shape_kernels(_kernels.resolve(kernels))
    if shape_a.is_swept and shape_b.is_swept:
        _check_finite(pose_a, pose_b)
        ends = _ends(shape_a, pose_a) + _ends(shape_b, pose_b)
        d, pa, pb, n = shapes.segments(ends[0], ends[1], np.array([shape_a.radius]),
                                       ends[2], ends[3], np.array([shape_b.radius]))[:4]
        return Witness(float(d[0]), pa[0], pb[0], n[0])
    if shape_a.is_swept and shape_b.kind == "box":
        _check_finite(pose_a, pose_b)
        rot, pos = pose_b[:3, :3], pose_b[:3, 3]
        e0, e1 = _ends(shape_a, pose_a)
        d, pa, pb, n = shapes.segment_box((e0 - pos) @ rot, (e1 - pos) @ rot,
                                          np.array([shape_a.radius]),
                                          shape_b.half_extents[None], False)
        return Witness(float(d[0]), rot @ pa[0] + pos, rot @ pb[0] + pos, rot @ n[0])
    out = shapes.core(shape_a, pose_a, shape_b, pose_b)  # polytopes (a may be swept)
    return Witness(float(out[0]), out[1:4], out[4:7], out[7:10])


def _ends(shape: CollisionShape, pose: Array) -> list[Array]:
    z = pose[:3, 2] * shape.half_length
    c = pose[:3, 3]
    return [(c - z)[None], (c + z)[None]]


def flip(w: Witness) -> Witness:
    """The same distance seen from the other shape (points swapped, normal reversed)."""
    return Witness(w.distance, w.point_b, w.point_a, -w.normal)


# -- the two implementations of kdqp.kernels.ShapeKernels -------------------------------
_NO_FLOATS = np.zeros(0)
_NO_INTS = np.zeros(0, dtype=np.int64)


def _pack_witness(w: Witness) -> Array:
    return np.concatenate([[w.distance], w.point_a, w.point_b, w.normal])


class NumpyShapes:
    """:class:`~kdqp.kernels.ShapeKernels` in numpy (the reference)."""

    def segments(self, a0: Array, a1: Array, ra: Array, b0: Array, b1: Array, rb: Array
                 ) -> tuple[Array, ...]:
        """See :meth:`kdqp.kernels.ShapeKernels.segments`."""
        return _swept_segments_numpy(a0, a1, ra, b0, b1, rb)

    def segment_box(self, a0: Array, a1: Array, ra: Array, half: Array, features: bool
                    ) -> tuple[Array, ...]:
        """See :meth:`kdqp.kernels.ShapeKernels.segment_box`."""
        return _swept_box_numpy(a0, a1, ra, half, features)

    def polish(self, a: CollisionShape, pose_a: Array, b: CollisionShape, pose_b: Array,
               start: Array) -> tuple[Array, int]:
        """See :meth:`kdqp.kernels.ShapeKernels.polish`."""
        _check_finite(pose_a, pose_b, start)
        (x, yb, _ja, _jb, f, gap), evals = _polish_numpy(a, pose_a, b, pose_b,
                                                         np.asarray(start, dtype=float), self)
        normal = (yb - x) / f if f > 0.0 else np.zeros(3)
        return np.concatenate([x, yb, normal, [f, gap]]), evals

    def core(self, a: CollisionShape, pose_a: Array, b: CollisionShape, pose_b: Array
             ) -> Array:
        """See :meth:`kdqp.kernels.ShapeKernels.core`."""
        _check_finite(pose_a, pose_b)
        return _pack_witness(_core_distance(_core(a, pose_a), _core(b, pose_b)))

    def mesh_project(self, poly: Polytope, p: Array) -> tuple[int, Array]:
        """See :meth:`kdqp.kernels.ShapeKernels.mesh_project`."""
        return _mesh_closest(poly, p)


class NativeShapes(_kernels.NativeKernels):
    """:class:`~kdqp.kernels.ShapeKernels` by the C extension ``kdqp.collision._native``.

    Inputs the kernels do not take (a radius broadcast over the batch, other ranks; the
    polish of a mesh) go to the numpy code, with this object's kernels inside.
    """

    family = "collision"

    def segments(self, a0: Array, a1: Array, ra: Array, b0: Array, b1: Array, rb: Array
                 ) -> tuple[Array, ...]:
        """See :meth:`kdqp.kernels.ShapeKernels.segments`."""
        m = ra.shape[0] if ra.ndim == 1 else -1
        if not _batch_ok(m, (a0, a1, b0, b1), (ra, rb)):
            return _swept_segments_numpy(a0, a1, ra, b0, b1, rb)
        d, s, t = np.empty(m), np.empty(m), np.empty(m)
        pa, pb, n = np.empty((m, 3)), np.empty((m, 3)), np.empty((m, 3))
        self._lib.segments(_f64(a0), _f64(a1), _f64(ra), _f64(b0), _f64(b1), _f64(rb), d, pa,
                           pb, n, s, t)
        return d, pa, pb, n, s, t

    def segment_box(self, a0: Array, a1: Array, ra: Array, half: Array, features: bool
                    ) -> tuple[Array, ...]:
        """See :meth:`kdqp.kernels.ShapeKernels.segment_box`."""
        k = ra.shape[0] if ra.ndim == 1 else -1
        if not _batch_ok(k, (a0, a1, half), (ra,)):
            return _swept_box_numpy(a0, a1, ra, half, features)
        d, t = np.empty(k), np.empty(k)
        pa, pb, n = np.empty((k, 3)), np.empty((k, 3)), np.empty((k, 3))
        fd, ts = np.empty((k, 8)), np.empty((k, 8))
        fa, fb, fn = np.empty((k, 8, 3)), np.empty((k, 8, 3)), np.empty((k, 8, 3))
        self._lib.segment_box(_f64(a0), _f64(a1), _f64(ra), _f64(half), d, pa, pb, n, t, fd,
                              fa, fb, fn, ts)
        return (d, pa, pb, n, fd, fa, fb, fn, t, ts) if features else (d, pa, pb, n)

    def polish(self, a: CollisionShape, pose_a: Array, b: CollisionShape, pose_b: Array,
               start: Array) -> tuple[Array, int]:
        """See :meth:`kdqp.kernels.ShapeKernels.polish`."""
        ka, kb = NATIVE_SHAPE.get(a.kind), NATIVE_SHAPE.get(b.kind)
        if ka is None or kb is None:  # meshes: numpy, with the C mesh projection
            _check_finite(pose_a, pose_b, start)
            (x, yb, _ja, _jb, f, gap), evals = _polish_numpy(a, pose_a, b, pose_b,
                                                             np.asarray(start, dtype=float),
                                                             self)
            normal = (yb - x) / f if f > 0.0 else np.zeros(3)
            return np.concatenate([x, yb, normal, [f, gap]]), evals
        out = np.empty(11)
        evals = self._lib.polish(ka, a.radius, a.half_length, _f64(a.half_extents),
                                 _f64(pose_a), kb, b.radius, b.half_length,
                                 _f64(b.half_extents), _f64(pose_b), _f64(start), out)
        if evals < 0:
            raise CollisionError("non-finite pose passed to a distance query")
        return out, int(evals)

    def core(self, a: CollisionShape, pose_a: Array, b: CollisionShape, pose_b: Array
             ) -> Array:
        """See :meth:`kdqp.kernels.ShapeKernels.core`."""
        pa, pb = a.polytope, b.polytope
        fa, ia = (_NO_FLOATS, _NO_INTS) if pa is None else pa.packed
        fb, ib = (_NO_FLOATS, _NO_INTS) if pb is None else pb.packed
        out = np.empty(10)
        if self._lib.core(int(pa is None), a.radius, a.half_length, fa, ia, _f64(pose_a),
                          int(pb is None), b.radius, b.half_length, fb, ib, _f64(pose_b),
                          out) < 0:
            raise CollisionError("non-finite pose passed to a distance query")
        return out

    def mesh_project(self, poly: Polytope, p: Array) -> tuple[int, Array]:
        """See :meth:`kdqp.kernels.ShapeKernels.mesh_project`."""
        floats, ints = poly.packed
        q = np.empty(3)
        k = int(self._lib.mesh_project(floats, ints, _f64(p), q))
        return k, (p if k < 0 else q)


NUMPY_SHAPES = NumpyShapes()


@functools.cache
def shape_kernels(choice: _kernels.Choice) -> ShapeKernels:
    """The implementation of a resolved choice (:func:`kdqp.kernels.resolve`)."""
    lib = _kernels.collision_extension(choice)
    return NUMPY_SHAPES if lib is None else NativeShapes(lib)
