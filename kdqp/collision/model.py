"""The per-step collision model: place every shape, broad phase, exact distances, rows.

:class:`CollisionModel` is shared by the velocity-damper constraint and the repulsive
cost. At a step it

1. places every moving shape from the robots' body displacements (one batched matrix
   product per robot, into preallocated arrays);
2. runs an axis-aligned-bounding-box broad phase over all pairs at once (vectorised),
   keeping the pairs whose boxes are closer than the influence distance ``d_i``;
3. computes exact signed distances of those pairs only: capsule/sphere pairs and
   capsule/sphere–box pairs in one batched closed form each, any other pair through
   :func:`kdqp.collision.distance.shape_distance`; capsule pairs also get rows where the
   closest point would jump to when they turn parallel (see :meth:`distances`);
4. forms for each pair with ``d ≤ d_i`` the distance-rate row ``J`` with
   ``ḋ = J x = nᵀ (v_b(p_b) − v_a(p_a))``, where a point ``p`` on a body moved by
   joints ``0..k`` of robot ``r`` moves at ``Σ_{j≤k} (v_O,j + ω_j × p) q̇_j``, so that
   ``nᵀ v(p) = Σ_{j≤k} [p × n; n]ᵀ $_j q̇_j`` (``$_j = [ω_j; v_O,j]``, current screws).

Results are cached per step (the planner's Newton corrector re-reads the same step).

Steps 1–4 run in the C kernels of ``kdqp.collision._native`` when the extension is built
and :data:`kdqp.collision.native.enabled` (the default then), with the same rows in the
same order and the same numbers to rounding; pairs of the generic kind still go through
:func:`~kdqp.collision.distance.shape_distance`. The numpy code below is the fallback.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np
import numpy.typing as npt

from kdqp.collision import native
from kdqp.collision.distance import (
    shape_distance,
    swept_box,
    swept_segments,
)
from kdqp.collision.geometry import CollisionError
from kdqp.collision.pairs import STATIC, Element
from kdqp.qp.problem import StepContext
from kdqp.robot import Robot
from kdqp.se3 import Array, inverse

#: Integer (index) arrays.
Index = npt.NDArray[Any]

#: Pair kinds of the exact phase.
SWEPT_SWEPT, SWEPT_BOX, GENERIC = 0, 1, 2
#: Extra segment-end rows closer than this to another row of the pair are dropped [m].
DEDUP_TOLERANCE = 1e-4
#: Capsule pairs whose axes make an angle below 30° (cos² above this) get end rows.
PARALLEL_COS2 = 0.75
#: Extra rows are added for features at most this much farther than the pair [m].
FEATURE_BAND = 0.02


@dataclass
class StepDistances:
    """Exact distances of the pairs inside the influence distance at one step.

    Attributes:
        pairs: Pair indices (into :attr:`CollisionModel.pairs`) (m,).
        distance: Signed distances (m,) [m].
        point_a, point_b: Witness points, world frame (m×3) [m].
        normal: Unit normals a → b (m×3).
        rows: Distance-rate rows ``J`` over the QP variables (m × n_vars).
        lower_bound: Smallest broad-phase lower bound over all pairs [m] (a lower bound of
            the clearance when no pair is inside ``d_i``).
        sub: Which row of its pair each row is (m,): 0 the closest points, 1… the
            distance of a capsule end (a pair may have several rows).
        local_a: ``point_a`` in the frame of shape a (m×3) [m] (tells a witness that
            slides from one that jumps).
    """

    pairs: Index
    distance: Array
    point_a: Array
    point_b: Array
    normal: Array
    rows: Array
    lower_bound: float
    sub: Index = field(default_factory=lambda: np.zeros(0, dtype=int))
    local_a: Array = field(default_factory=lambda: np.zeros((0, 3)))


#: ``[i, j]``: row j comes before row i (dedup of a pair's five capsule rows).
_EARLIER5 = np.tril(np.ones((5, 5), dtype=bool), k=-1)[:, :, None]


def cross(a: Array, b: Array) -> Array:
    """Row-wise cross product of M×3 arrays (faster than ``np.cross`` for small M)."""
    out = np.empty_like(a)
    out[:, 0] = a[:, 1] * b[:, 2] - a[:, 2] * b[:, 1]
    out[:, 1] = a[:, 2] * b[:, 0] - a[:, 0] * b[:, 2]
    out[:, 2] = a[:, 0] * b[:, 1] - a[:, 1] * b[:, 0]
    return out


class CollisionModel:
    """Shapes, pairs and per-step distances of a scene.

    Args:
        robots: The robots (variable order).
        elements: The collision elements.
        pairs: Element index pairs to check.
        influence_distance: ``d_i`` [m]: pairs farther apart get no exact query.
        grasp_in_object: Carried object: the carrier's ``tool_in_object`` (4×4), or None.
        carrier: Index of the robot carrying the object (−1: none).
        safety_distance: ``d_s`` [m]: pairs within :data:`FEATURE_BAND` of it also get
            rows where their closest points may jump to.
    """

    def __init__(self, robots: list[Robot], elements: list[Element],
                 pairs: list[tuple[int, int]], influence_distance: float,
                 grasp_in_object: Array | None = None, carrier: int = -1,
                 safety_distance: float = 0.0) -> None:
        self.robots = robots
        self.elements = elements
        self.d_i = float(influence_distance)
        #: Pairs closer than this get the extra (parallel-contact) rows [m].
        self.feature_distance = min(self.d_i, float(safety_distance) + FEATURE_BAND)
        self.carrier = carrier
        self.object_in_tool = inverse(grasp_in_object) if grasp_in_object is not None else None
        # Canonical order: swept shape first; a box second when paired with a swept one.
        canon: list[tuple[int, int]] = []
        kinds: list[int] = []
        for a, b in pairs:
            sa, sb = elements[a].shape, elements[b].shape
            if sb.is_swept and not sa.is_swept:
                a, b, sa, sb = b, a, sb, sa
            if sa.is_swept and sb.is_swept:
                kinds.append(SWEPT_SWEPT)
            elif sa.is_swept and sb.kind == "box":
                kinds.append(SWEPT_BOX)
            else:
                kinds.append(GENERIC)
            canon.append((a, b))
        self.pairs = canon
        self.names = [(elements[a].name, elements[b].name) for a, b in canon]
        n = len(elements)
        self.ia = np.array([a for a, _ in canon], dtype=int)
        self.ib = np.array([b for _, b in canon], dtype=int)
        self.kind = np.array(kinds, dtype=int)

        self._d_i_sq = self.d_i ** 2
        self.box_center = np.array([e.shape.box_center for e in elements]).reshape(n, 3)
        self.box_half = np.array([e.shape.box_half for e in elements]).reshape(n, 3)
        self._offset_bounds = bool(np.any(self.box_center != 0.0))
        # Capsule–capsule rows: closest points, then each end against the other segment,
        # as indices into the stacked segment ends [e0; e1] (2n×3).
        self._ss_a0 = np.stack([self.ia, self.ia, self.ia + n, self.ia, self.ia])
        self._ss_a1 = np.stack([self.ia + n, self.ia, self.ia + n, self.ia + n, self.ia + n])
        self._ss_b0 = np.stack([self.ib, self.ib, self.ib, self.ib, self.ib + n])
        self._ss_b1 = np.stack([self.ib + n, self.ib + n, self.ib + n, self.ib, self.ib + n])
        self.radius = np.array([e.shape.radius if e.shape.is_swept else 0.0 for e in elements])
        self.half_length = np.array([e.shape.half_length for e in elements])
        self.half_extents = np.array([e.shape.half_extents for e in elements]).reshape(n, 3)
        # Placement: per robot, which elements ride on it and on which body.
        self.poses = np.zeros((n, 4, 4))
        self._robot_idx: list[Array] = []
        self._robot_body: list[Array] = []
        self._robot_frames: list[Array] = []
        for r in range(len(robots)):
            idx = np.array([k for k, e in enumerate(elements)
                            if e.robot == r and not e.is_object], dtype=int)
            self._robot_idx.append(idx)
            self._robot_body.append(np.array([elements[k].body for k in idx], dtype=int))
            self._robot_frames.append(np.array([elements[k].frame for k in idx]).reshape(-1, 4, 4))
        self._object_idx = np.array([k for k, e in enumerate(elements) if e.is_object], int)
        self._object_frames = np.array([elements[k].frame for k in self._object_idx]
                                       ).reshape(-1, 4, 4)
        for k, e in enumerate(elements):
            if e.robot == STATIC:
                self.poses[k] = e.frame
        self.mover = np.array([e.robot for e in elements], dtype=int)
        self.body = np.array([e.body for e in elements], dtype=int)
        # Masked screws: element e moves with the first ``body[e]`` joints of its robot.
        self._moved_by = [np.flatnonzero(self.mover == r) for r in range(len(robots))]
        self._masks = [(np.arange(robots[r].dof)[None, :] < self.body[idx][:, None]
                        ).astype(float)[:, None, :] for r, idx in enumerate(self._moved_by)]
        self._screws = np.zeros((n, 6, 0))
        self._native_constants(n)
        self._cache_key: tuple[int, bytes] | None = None
        self._cache: StepDistances | None = None

    def _native_constants(self, n: int) -> None:
        """Per-model arrays of the C kernels (C-contiguous int64 / float64)."""
        i64 = np.int64
        self._c_ia = np.ascontiguousarray(self.ia, dtype=i64)
        self._c_ib = np.ascontiguousarray(self.ib, dtype=i64)
        self._c_kind = np.ascontiguousarray(self.kind, dtype=i64)
        self._c_mover = np.ascontiguousarray(self.mover, dtype=i64)
        self._c_body = np.ascontiguousarray(self.body, dtype=i64)
        self._c_radius = np.ascontiguousarray(self.radius, dtype=float)
        self._c_half_length = np.ascontiguousarray(self.half_length, dtype=float)
        self._c_half_extents = np.ascontiguousarray(self.half_extents, dtype=float)
        self._c_box_center = np.ascontiguousarray(self.box_center, dtype=float)
        self._c_box_half = np.ascontiguousarray(self.box_half, dtype=float)
        # Placement: element e is bodies[robot[e]][body[e]] @ frames[e]; the carried
        # object's shapes ride on an extra "body list" (the object pose), robot −1: static.
        robot = np.full(n, -1, dtype=i64)
        body = np.zeros(n, dtype=i64)
        frames = np.zeros((n, 4, 4))
        for r, (idx, bod, fr) in enumerate(zip(self._robot_idx, self._robot_body,
                                               self._robot_frames, strict=True)):
            robot[idx], body[idx], frames[idx] = r, bod, fr
        robot[self._object_idx] = len(self.robots)
        frames[self._object_idx] = self._object_frames
        self._c_place_robot, self._c_place_body, self._c_place_frames = robot, body, frames
        #: Most rows a step can have: 5 per capsule pair, 9 per capsule–box pair, 1 else.
        self._capacity = int(np.sum(np.where(self.kind == SWEPT_SWEPT, 5,
                                             np.where(self.kind == SWEPT_BOX, 9, 1))))

    # -- placement ---------------------------------------------------------------------
    def place(self, bodies: list[Array], tools: list[Array]) -> Array:
        """World poses of every element (n×4×4) from body displacements and tool poses."""
        lib = native.kernels()
        if lib is not None:
            seq = list(bodies)
            if self._object_idx.size:
                assert self.object_in_tool is not None
                seq.append((tools[self.carrier] @ self.object_in_tool)[None])
            lib.place(seq, self._c_place_robot, self._c_place_body, self._c_place_frames,
                      self.poses)
            return self.poses
        for idx, body, frames, disp in zip(self._robot_idx, self._robot_body,
                                           self._robot_frames, bodies, strict=True):
            if idx.size:
                self.poses[idx] = disp[body] @ frames
        if self._object_idx.size:
            assert self.object_in_tool is not None
            obj = tools[self.carrier] @ self.object_in_tool
            self.poses[self._object_idx] = obj @ self._object_frames
        return self.poses

    def kinematics(self, context: StepContext) -> tuple[list[Array], list[Array], list[Array]]:
        """Bodies, screws and tools of every robot at the context's ``q``."""
        if len(context.bodies) == len(self.robots):
            return list(context.bodies), list(context.screws), list(context.tools)
        kin = [r.kinematics_with_bodies(context.q[sl])
               for r, sl in zip(self.robots, context.robot_slices, strict=True)]
        return [k[2] for k in kin], [k[1] for k in kin], [k[0] for k in kin]

    # -- distances ---------------------------------------------------------------------
    def evaluate(self, context: StepContext) -> StepDistances:
        """Distances and rows of the pairs inside ``d_i`` at this step (cached)."""
        key = (context.step, context.q.tobytes())
        if key == self._cache_key and self._cache is not None:
            return self._cache
        bodies, screws, tools = self.kinematics(context)
        out = self.distances(bodies, tools)
        out.rows = self.rate_rows(out, screws, context.n_vars, context.robot_slices)
        self._cache_key, self._cache = key, out
        return out

    def broad_phase(self, poses: Array) -> tuple[Index, Array]:
        """Pairs whose world AABBs are within ``d_i``: ``(candidates, squared AABB gaps)``.

        The distance between the axis-aligned bounding boxes of two shapes (from each
        shape's local bounding box, rotated) is a lower bound of their distance.
        """
        lib = native.kernels()
        if lib is not None:
            sq = np.empty(len(self.pairs))
            lib.broad_phase(np.ascontiguousarray(poses, dtype=float), self._c_ia, self._c_ib,
                            self._c_box_center, self._c_box_half, self._offset_bounds, sq)
            return np.flatnonzero(sq <= self._d_i_sq), sq
        rot = poses[:, :3, :3]
        pos = poses[:, :3, 3]
        centre = (rot @ self.box_center[:, :, None])[:, :, 0] + pos if self._offset_bounds \
            else pos
        half = (np.abs(rot) @ self.box_half[:, :, None])[:, :, 0]
        gaps = np.abs(centre[self.ia] - centre[self.ib]) - half[self.ia] - half[self.ib]
        gaps = np.maximum(gaps, 0.0)
        sq = np.einsum("ij,ij->i", gaps, gaps)
        return np.flatnonzero(sq <= self._d_i_sq), sq

    def distances(self, bodies: list[Array], tools: list[Array]) -> StepDistances:
        """Exact distances of the pairs whose broad-phase bound is within ``d_i``.

        A pair may give several rows (field ``sub``): its closest points (0) and, for
        capsules, the points where the closest point jumps to when the shapes turn
        parallel (capsule ends against a capsule, face-plane crossings against a box),
        when the pair is within :data:`FEATURE_BAND` of the safety distance and they are
        within :data:`FEATURE_BAND` of the pair's distance.
        """
        lib = native.kernels()
        if lib is not None:
            return self._native_distances(lib, bodies, tools)
        poses = self.place(bodies, tools)
        if not np.isfinite(poses).all():
            raise CollisionError("non-finite shape pose (joint values not finite?)")
        rot = poses[:, :3, :3]
        pos = poses[:, :3, 3]
        cand, sq = self.broad_phase(poses)
        m = cand.size
        lower = np.inf
        d = np.empty(m)
        pa = np.empty((m, 3))
        pb = np.empty((m, 3))
        nn = np.empty((m, 3))
        x_p: list[Index] = []
        x_s: list[Index] = []
        x_d: list[Array] = []
        x_a: list[Array] = []
        x_b: list[Array] = []
        x_n: list[Array] = []
        if m:
            kinds = self.kind[cand]
            ia, ib = self.ia[cand], self.ib[cand]
            axis = rot[:, :, 2] * self.half_length[:, None]
            ends = np.concatenate([pos - axis, pos + axis])
            e0, e1 = ends[: pos.shape[0]], ends[pos.shape[0]:]
            sel = np.flatnonzero(kinds == SWEPT_SWEPT)
            if sel.size:
                a, b = ia[sel], ib[sel]
                ra, rb = self.radius[a], self.radius[b]
                pk = cand[sel]
                a0, a1, b0, b1 = e0[a], e1[a], e0[b], e1[b]
                dd, qa, qb, qn, s0, t0 = swept_segments(a0, a1, ra, b0, b1, rb, params=True)
                d[sel], pa[sel], pb[sel], nn[sel] = dd, qa, qb, qn
                # The closest points jump between the segment ends when two capsules turn
                # parallel: near-parallel pairs inside d_i also get rows for each end
                # against the other segment.
                da, db = a1 - a0, b1 - b0
                dot = (da * db).sum(axis=1)
                par = np.flatnonzero((dot * dot > PARALLEL_COS2 * (da * da).sum(axis=1)
                                      * (db * db).sum(axis=1)) & (dd <= self.feature_distance))
                if par.size:
                    kp = par.size
                    pp = pk[par]
                    xd, xa, xb, xn, ps, pt = swept_segments(
                        ends[self._ss_a0[1:, pp].ravel()], ends[self._ss_a1[1:, pp].ravel()],
                        np.tile(ra[par], 4),
                        ends[self._ss_b0[1:, pp].ravel()], ends[self._ss_b1[1:, pp].ravel()],
                        np.tile(rb[par], 4), params=True)
                    # Parameters on a and b of each row (ends: s or t fixed at 0 or 1).
                    ps = np.concatenate([s0[par], ps]).reshape(5, kp)
                    pt = np.concatenate([t0[par], pt]).reshape(5, kp)
                    ps[1], ps[2] = 0.0, 1.0
                    pt[3], pt[4] = 0.0, 1.0
                    la_ = 2.0 * self.half_length[a[par]]
                    lb_ = 2.0 * self.half_length[b[par]]
                    close = ((np.abs(ps[:, None] - ps[None]) * la_ < DEDUP_TOLERANCE)
                             & (np.abs(pt[:, None] - pt[None]) * lb_ < DEDUP_TOLERANCE))
                    keep_x = ~(close & _EARLIER5).any(axis=1)[1:] \
                        & (xd.reshape(4, kp) <= np.minimum(dd[par] + FEATURE_BAND, self.d_i))
                    sub, rr = np.nonzero(keep_x)
                    if rr.size:
                        flat = sub * kp + rr
                        x_p.append(pp[rr])
                        x_s.append(sub + 1)
                        x_d.append(xd[flat])
                        x_a.append(xa[flat])
                        x_b.append(xb[flat])
                        x_n.append(xn[flat])
            sel = np.flatnonzero(kinds == SWEPT_BOX)
            if sel.size:
                a, b = ia[sel], ib[sel]
                rb_, tb = rot[b], pos[b]
                local = (np.stack([e0[a], e1[a]], axis=1) - tb[:, None, :]) @ rb_
                la, lb = local[:, 0], local[:, 1]
                ra, half = self.radius[a], self.half_extents[b]
                dd, qa, _qb, qn = swept_box(la, lb, ra, half)
                rt = rb_.transpose(0, 2, 1)
                wa = (qa[:, None, :] @ rt)[:, 0] + tb
                wn = (qn[:, None, :] @ rt)[:, 0]
                d[sel], pa[sel], nn[sel] = dd, wa, wn
                pb[sel] = wa + dd[:, None] * wn
                # Pairs close to the safety distance also get rows at the breakpoints (the
                # capsule ends, the face-plane crossings), where the closest point jumps
                # to when the capsule turns parallel to a face.
                par = np.flatnonzero(dd <= self.feature_distance)
                if par.size:
                    _d, _a, _b, _n, fd, fa, _fb, fn, tm, ts = swept_box(
                        la[par], lb[par], ra[par], half[par], features=True)
                    # A breakpoint repeats the closest point or the previous breakpoint
                    # when their parameters coincide (the box point is a function of it).
                    seg_len = 2.0 * self.half_length[a[par]][:, None]
                    fresh = np.abs(ts - tm[:, None]) * seg_len >= DEDUP_TOLERANCE
                    fresh[:, 1:] &= (ts[:, 1:] - ts[:, :-1]) * seg_len >= DEDUP_TOLERANCE
                    near = (fd <= np.minimum(dd[par] + FEATURE_BAND, self.d_i)[:, None]) \
                        & fresh
                    rr, cc = np.nonzero(near)
                    if rr.size:
                        rp = rt[par]
                        wf = np.concatenate([fa, fn], axis=1) @ rp  # rows 0–7 points, 8–15 normals
                        fdd = fd[rr, cc]
                        fwa = wf[rr, cc] + tb[par[rr]]
                        fwn = wf[rr, cc + 8]
                        x_p.append(cand[sel[par[rr]]])
                        x_s.append(cc + 1)
                        x_d.append(fdd)
                        x_a.append(fwa)
                        x_b.append(fwa + fdd[:, None] * fwn)
                        x_n.append(fwn)
            for s in np.flatnonzero(kinds == GENERIC):
                a_, b_ = int(ia[s]), int(ib[s])
                w = shape_distance(self.elements[a_].shape, poses[a_],
                                   self.elements[b_].shape, poses[b_])
                d[s], pa[s], pb[s], nn[s] = w.distance, w.point_a, w.point_b, w.normal
        keep = d <= self.d_i
        if not keep.any() and sq.size:  # no row: the smallest bound (exact for candidates)
            bound = np.sqrt(sq)
            bound[cand] = d
            lower = float(bound.min())
        pairs, subs = cand[keep], np.zeros(int(keep.sum()), dtype=int)
        d, pa, pb, nn = d[keep], pa[keep], pb[keep], nn[keep]
        if x_p:
            d = np.concatenate([d, *x_d])
            pa = np.concatenate([pa, *x_a])
            pb = np.concatenate([pb, *x_b])
            nn = np.concatenate([nn, *x_n])
            pairs = np.concatenate([pairs, *x_p])
            subs = np.concatenate([subs, *x_s])
        frames = poses[self.ia[pairs]]
        local = ((pa - frames[:, :3, 3])[:, None, :] @ frames[:, :3, :3])[:, 0]
        return StepDistances(pairs, d, pa, pb, nn, np.zeros((0, 0)), lower, subs, local)

    def _native_distances(self, lib: Any, bodies: list[Array], tools: list[Array]
                          ) -> StepDistances:
        """:meth:`distances` by the C kernels (same rows, same order, to rounding).

        The kernel places nothing: it reads the poses of :meth:`place`, runs the broad
        phase and the capsule and capsule–box pairs (with their extra rows); other pair
        kinds come back as rows marked ``sub = −1`` and are filled here.
        """
        poses = self.place(bodies, tools)
        cap = self._capacity
        pairs: Index = np.empty(cap, dtype=np.int64)
        sub: Index = np.empty(cap, dtype=np.int64)
        d: Array = np.empty(cap)
        pa: Array = np.empty((cap, 3))
        pb: Array = np.empty((cap, 3))
        nn: Array = np.empty((cap, 3))
        local: Array = np.empty((cap, 3))
        m, n_generic, lower = lib.exact(
            poses, self._c_ia, self._c_ib, self._c_kind, self._c_radius, self._c_half_length,
            self._c_half_extents, self._c_box_center, self._c_box_half, self._offset_bounds,
            float(self.d_i), float(self.feature_distance), FEATURE_BAND, DEDUP_TOLERANCE,
            PARALLEL_COS2, pairs, sub, d, pa, pb, nn, local)
        if m < 0:
            raise CollisionError("non-finite shape pose (joint values not finite?)")
        keep: slice | Index = slice(0, m)  # rows kept: all m, or without far generics
        if n_generic:
            gen = np.flatnonzero(sub[:m] == -1)
            for i in gen:
                p = int(pairs[i])
                a_, b_ = int(self.ia[p]), int(self.ib[p])
                w = shape_distance(self.elements[a_].shape, poses[a_],
                                   self.elements[b_].shape, poses[b_])
                d[i], pa[i], pb[i], nn[i] = w.distance, w.point_a, w.point_b, w.normal
                local[i] = (pa[i] - poses[a_, :3, 3]) @ poses[a_, :3, :3]
            sub[gen] = 0
            lower = min(lower, float(d[gen].min()))
            inside = np.ones(cap, dtype=bool)
            inside[m:] = False
            inside[gen] = d[gen] <= self.d_i
            keep = np.flatnonzero(inside)
        out = StepDistances(pairs[keep], d[keep], pa[keep], pb[keep], nn[keep],
                            np.zeros((0, 0)), np.inf, sub[keep], local[keep])
        if not out.distance.size:
            out.lower_bound = float(lower)
        return out

    def rate_rows(self, dist: StepDistances, screws: list[Array], n_vars: int,
                  slices: Sequence[slice]) -> Array:
        """Rows ``J`` (m × n_vars) with ``ḋ = J x`` for the pairs of ``dist``.

        ``J = [p_b × n; n]ᵀ S_b − [p_a × n; n]ᵀ S_a`` where ``S_e`` (6 × n_vars) holds the
        current screws of the joints moving element ``e`` (zero for static elements).
        """
        m = dist.pairs.size
        if not m:
            return np.zeros((0, n_vars))
        lib = native.kernels()
        if lib is not None:
            out = np.empty((m, n_vars))
            starts = np.array([sl.start or 0 for sl in slices], dtype=np.int64)
            f64 = np.ascontiguousarray
            lib.rows(f64(dist.pairs, dtype=np.int64), f64(dist.point_a, dtype=float),
                     f64(dist.point_b, dtype=float), f64(dist.normal, dtype=float), self._c_ia,
                     self._c_ib, self._c_mover, self._c_body, list(screws), starts, n_vars,
                     out)
            return out
        if self._screws.shape[2] != n_vars:
            self._screws = np.zeros((len(self.elements), 6, n_vars))
        stack = self._screws
        for r, sl in enumerate(slices):
            idx = self._moved_by[r]
            if idx.size:
                stack[idx, :, sl] = screws[r][None] * self._masks[r]
        ia, ib = self.ia[dist.pairs], self.ib[dist.pairs]
        n = dist.normal
        wa = np.concatenate([cross(dist.point_a, n), n], axis=1)[:, None, :]  # m×1×6
        wb = np.concatenate([cross(dist.point_b, n), n], axis=1)[:, None, :]
        return (wb @ stack[ib])[:, 0] - (wa @ stack[ia])[:, 0]
