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

Steps 1–4 have a numpy and a C implementation (:class:`NumpyStep`, :class:`NativeStep` of
:class:`kdqp.kernels.StepKernels`; README, "What runs in C"), chosen once when the model is
built, with the same rows in the same order and the same numbers to rounding; pairs of the
generic kind go through :func:`~kdqp.collision.distance.shape_distance` on both.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass, field
from types import ModuleType

import numpy as np

from kdqp import kernels as _kernels
from kdqp.collision.distance import shape_distance, shape_kernels
from kdqp.collision.geometry import CollisionError
from kdqp.collision.pairs import STATIC, Element
from kdqp.kernels import Index, StepKernels
from kdqp.robot import Robot
from kdqp.se3 import Array, inverse
from kdqp.terms import StepContext

#: Pair kinds of the exact phase (exported by the C extension as ``CONSTANTS``).
SWEPT_SWEPT, SWEPT_BOX, GENERIC = 0, 1, 2
#: Most rows of a pair of each kind at a step: closest points and extra rows.
ROWS_PER_KIND = {SWEPT_SWEPT: 5, SWEPT_BOX: 9, GENERIC: 1}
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
    sub: Index = field(default_factory=lambda: np.zeros(0, dtype=np.int64))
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
        kernels: ``"numpy"`` or ``"native"`` (README, "What runs in C"); default: the
            process-wide choice of :mod:`kdqp.kernels`, resolved here once.
    """

    def __init__(self, robots: list[Robot], elements: list[Element],
                 pairs: list[tuple[int, int]], influence_distance: float,
                 grasp_in_object: Array | None = None, carrier: int = -1,
                 safety_distance: float = 0.0, kernels: str | None = None) -> None:
        self.robots = robots
        self.elements = elements
        self.d_i = float(influence_distance)
        self._d_i_sq = self.d_i ** 2
        #: Pairs closer than this get the extra (parallel-contact) rows [m].
        self.feature_distance = min(self.d_i, float(safety_distance) + FEATURE_BAND)
        self.carrier = carrier
        self.object_in_tool = inverse(grasp_in_object) if grasp_in_object is not None else None
        self.pairs, self.kind = _canonical_pairs(elements, pairs)
        self.names = [(elements[a].name, elements[b].name) for a, b in self.pairs]
        # The joint-slice starts of the last rate_rows call, for the slices they come from.
        self._starts_of: Sequence[slice] | None = None
        self._starts = np.zeros(0, dtype=np.int64)
        #: Shapes a and b of each pair (element indices, int64 as every index array here).
        self.ia = np.array([a for a, _ in self.pairs], dtype=np.int64)
        self.ib = np.array([b for _, b in self.pairs], dtype=np.int64)
        self._shape_arrays()
        self._placement()
        #: The resolved kernels choice, ``"numpy"`` or ``"native"``.
        self.kernels = _kernels.resolve(kernels)
        self._step: StepKernels = NumpyStep(self) if self.kernels == _kernels.NUMPY \
            else NativeStep(self)
        self._c_kind = self.kind  # the damper's C kernel reads it (int64)

    @property
    def native(self) -> ModuleType | None:
        """The C module of the collision kernels (``kdqp.collision._native``), or None on
        the numpy path."""
        return _kernels.collision_extension(self.kernels)

    def _shape_arrays(self) -> None:
        """Per-element sizes and local bounding boxes (n…), capsule-row indices."""
        shapes = [e.shape for e in self.elements]
        n = len(shapes)
        self.box_center = np.array([s.box_center for s in shapes], dtype=float).reshape(n, 3)
        self.box_half = np.array([s.box_half for s in shapes], dtype=float).reshape(n, 3)
        self._offset_bounds = bool(np.any(self.box_center != 0.0))
        self.radius = np.array([s.radius if s.is_swept else 0.0 for s in shapes], dtype=float)
        self.half_length = np.array([s.half_length for s in shapes], dtype=float)
        self.half_extents = np.array([s.half_extents for s in shapes], dtype=float
                                     ).reshape(n, 3)
        # Capsule–capsule rows: closest points, then each end against the other segment,
        # as indices into the stacked segment ends [e0; e1] (2n×3).
        ia, ib = self.ia, self.ib
        self._ss_a0 = np.stack([ia, ia, ia + n, ia, ia])
        self._ss_a1 = np.stack([ia + n, ia, ia + n, ia + n, ia + n])
        self._ss_b0 = np.stack([ib, ib, ib, ib, ib + n])
        self._ss_b1 = np.stack([ib + n, ib + n, ib + n, ib, ib + n])
        #: Most rows a step can have (:data:`ROWS_PER_KIND`).
        self._capacity = int(sum(ROWS_PER_KIND[int(k)] for k in self.kind))

    def _placement(self) -> None:
        """Which elements ride on which robot body (or the carried object), static poses.

        Element e is at ``bodies[robot[e]][body[e]] @ frames[e]``; the carried object's
        shapes ride on an extra "body list" (the object pose, robot index R), static
        elements (robot −1) keep their frame.
        """
        elements, n_r = self.elements, len(self.robots)
        n = len(elements)
        self.poses = np.zeros((n, 4, 4))
        self.mover = np.array([e.robot for e in elements], dtype=np.int64)
        self.body = np.array([e.body for e in elements], dtype=np.int64)
        self._place_robot = np.full(n, -1, dtype=np.int64)
        self._place_body = np.zeros(n, dtype=np.int64)
        self._place_frames = np.zeros((n, 4, 4))
        for k, e in enumerate(elements):
            if e.robot == STATIC:
                self.poses[k] = e.frame
            elif e.is_object:
                self._place_robot[k], self._place_frames[k] = n_r, e.frame
            else:
                self._place_robot[k], self._place_body[k] = e.robot, e.body
                self._place_frames[k] = e.frame
        self._has_object = bool(np.any(self._place_robot == n_r))
        # Masked screws: element e moves with the first ``body[e]`` joints of its robot.
        self._moved_by = [np.flatnonzero(self.mover == r) for r in range(n_r)]
        self._masks = [(np.arange(self.robots[r].dof)[None, :] < self.body[idx][:, None]
                        ).astype(float)[:, None, :] for r, idx in enumerate(self._moved_by)]

    # -- placement ---------------------------------------------------------------------
    def place(self, bodies: list[Array], tools: list[Array]) -> Array:
        """World poses of every element (n×4×4) from body displacements and tool poses."""
        obj = None
        if self._has_object:
            assert self.object_in_tool is not None
            obj = tools[self.carrier] @ self.object_in_tool
        return self._step.place(bodies, obj, self.poses)

    def kinematics(self, context: StepContext) -> tuple[list[Array], list[Array], list[Array]]:
        """Bodies, screws and tools of every robot at the context's ``q``."""
        if len(context.bodies) == len(self.robots):
            return list(context.bodies), list(context.screws), list(context.tools)
        kin = [r.kinematics_with_bodies(context.q[sl])
               for r, sl in zip(self.robots, context.robot_slices, strict=True)]
        return [k[2] for k in kin], [k[1] for k in kin], [k[0] for k in kin]

    # -- distances ---------------------------------------------------------------------
    def evaluate(self, context: StepContext) -> StepDistances:
        """Distances and rows of the pairs inside ``d_i`` at this step. The collision terms
        evaluate it once per step context (:meth:`kdqp.terms.StepContext.shared`)."""
        bodies, screws, tools = self.kinematics(context)
        out = self.distances(bodies, tools)
        out.rows = self.rate_rows(out, screws, context.n_vars, context.robot_slices)
        return out

    def broad_phase(self, poses: Array) -> tuple[Index, Array]:
        """Pairs whose world AABBs are within ``d_i``: ``(candidates, squared AABB gaps)``.

        The distance between the axis-aligned bounding boxes of two shapes (from each
        shape's local bounding box, rotated) is a lower bound of their distance.
        """
        sq = self._step.broad_phase(np.ascontiguousarray(poses, dtype=float))
        return np.flatnonzero(sq <= self._d_i_sq), sq

    def distances(self, bodies: list[Array], tools: list[Array]) -> StepDistances:
        """Exact distances of the pairs whose broad-phase bound is within ``d_i``.

        A pair may give several rows (field ``sub``): its closest points (0) and, for
        capsules, the points where the closest point jumps to when the shapes turn
        parallel (capsule ends against a capsule, face-plane crossings against a box),
        when the pair is within :data:`FEATURE_BAND` of the safety distance and they are
        within :data:`FEATURE_BAND` of the pair's distance.

        The step kernels (:meth:`StepKernels.exact <kdqp.kernels.StepKernels.exact>`) give
        the rows of capsule and capsule–box pairs and mark the generic candidates
        (``sub = −1``); those are computed here by
        :func:`~kdqp.collision.distance.shape_distance` and kept when within ``d_i``.

        Raises:
            CollisionError: a non-finite shape pose.
        """
        poses = self.place(bodies, tools)
        pairs, sub, d, pa, pb, nn, local, lower, n_generic = self._step.exact(poses)
        if n_generic:
            gen = np.flatnonzero(sub == -1)
            for i in gen:
                a_, b_ = int(self.ia[pairs[i]]), int(self.ib[pairs[i]])
                w = shape_distance(self.elements[a_].shape, poses[a_],
                                   self.elements[b_].shape, poses[b_], self.kernels)
                d[i], pa[i], pb[i], nn[i] = w.distance, w.point_a, w.point_b, w.normal
                local[i] = (pa[i] - poses[a_, :3, 3]) @ poses[a_, :3, :3]
            sub[gen] = 0
            lower = min(lower, float(d[gen].min()))
            beyond = np.zeros(d.size, dtype=bool)
            beyond[gen] = ~(d[gen] <= self.d_i)
            keep = np.flatnonzero(~beyond)
            pairs, sub, d, pa, pb, nn, local = (x[keep] for x in (pairs, sub, d, pa, pb, nn,
                                                                  local))
        return StepDistances(pairs, d, pa, pb, nn, np.zeros((0, 0)),
                             np.inf if d.size else float(lower), sub, local)

    def rate_rows(self, dist: StepDistances, screws: list[Array], n_vars: int,
                  slices: Sequence[slice]) -> Array:
        """Rows ``J`` (m × n_vars) with ``ḋ = J x`` for the pairs of ``dist``.

        ``J = [p_b × n; n]ᵀ S_b − [p_a × n; n]ᵀ S_a`` where ``S_e`` (6 × n_vars) holds the
        current screws of the joints moving element ``e`` (zero for static elements).
        """
        if not dist.pairs.size:
            return np.zeros((0, n_vars))
        if slices is not self._starts_of:  # the planner passes the same slices each step
            self._starts_of = slices
            self._starts = np.array([sl.start or 0 for sl in slices], dtype=np.int64)
        return self._step.rows(dist.pairs, dist.point_a, dist.point_b, dist.normal,
                               list(screws), self._starts, n_vars)


def _canonical_pairs(elements: list[Element], pairs: list[tuple[int, int]]
                     ) -> tuple[list[tuple[int, int]], Index]:
    """Pairs in canonical order (a swept shape first; a box second when paired with a swept
    one) and their kinds (:data:`SWEPT_SWEPT`, :data:`SWEPT_BOX`, :data:`GENERIC`)."""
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
    return canon, np.array(kinds, dtype=np.int64)


# -- the two implementations of kdqp.kernels.StepKernels --------------------------------
class NativeStep(_kernels.NativeKernels):
    """:class:`~kdqp.kernels.StepKernels` by the C extension ``kdqp.collision._native``."""

    family = "collision"

    def __init__(self, model: CollisionModel) -> None:
        super().__init__()
        self.model = model
        m = model
        # The model's constant arrays, in the order of the kernels' arguments.
        self._exact_args = (m.ia, m.ib, m.kind, m.radius, m.half_length, m.half_extents,
                            m.box_center, m.box_half, m._offset_bounds)
        self._place_args = (m._place_robot, m._place_body, m._place_frames)
        self._rows_args = (m.ia, m.ib, m.mover, m.body)

    def place(self, bodies: Sequence[Array], obj: Array | None, poses: Array) -> Array:
        """See :meth:`kdqp.kernels.StepKernels.place`."""
        seq = list(bodies) if obj is None else [*bodies, obj[None]]
        self._lib.place(seq, *self._place_args, poses)
        return poses

    def broad_phase(self, poses: Array) -> Array:
        """See :meth:`kdqp.kernels.StepKernels.broad_phase`."""
        m = self.model
        sq = np.empty(len(m.pairs))
        self._lib.broad_phase(poses, m.ia, m.ib, m.box_center, m.box_half, m._offset_bounds, sq)
        return sq

    def exact(self, poses: Array) -> tuple[Index, Index, Array, Array, Array, Array, Array,
                                           float, int]:
        """See :meth:`kdqp.kernels.StepKernels.exact`."""
        m, cap = self.model, self.model._capacity
        pairs, sub = np.empty(cap, dtype=np.int64), np.empty(cap, dtype=np.int64)
        d, pa, pb = np.empty(cap), np.empty((cap, 3)), np.empty((cap, 3))
        nn, local = np.empty((cap, 3)), np.empty((cap, 3))
        rows, generic, lower = self._lib.exact(
            poses, *self._exact_args, m.d_i, m.feature_distance, FEATURE_BAND, DEDUP_TOLERANCE,
            PARALLEL_COS2, pairs, sub, d, pa, pb, nn, local)
        if rows < 0:
            raise CollisionError("non-finite shape pose (joint values not finite?)")
        return (pairs[:rows], sub[:rows], d[:rows], pa[:rows], pb[:rows], nn[:rows],
                local[:rows], lower, generic)

    def rows(self, pairs: Index, point_a: Array, point_b: Array, normal: Array,
             screws: Sequence[Array], starts: Index, n_vars: int) -> Array:
        """See :meth:`kdqp.kernels.StepKernels.rows`."""
        out = np.empty((pairs.size, n_vars))
        f64 = np.ascontiguousarray
        self._lib.rows(f64(pairs, dtype=np.int64), f64(point_a, dtype=float),
                       f64(point_b, dtype=float), f64(normal, dtype=float), *self._rows_args,
                       list(screws), starts, n_vars, out)
        return out


class NumpyStep:
    """:class:`~kdqp.kernels.StepKernels` in numpy (the reference)."""

    def __init__(self, model: CollisionModel) -> None:
        self.model = model
        robot = model._place_robot
        #: Per robot (and the carried object last): its elements and their bodies.
        self._riders = [np.flatnonzero(robot == r) for r in range(len(model.robots) + 1)]
        self._screws = np.zeros((len(model.elements), 6, 0))

    def place(self, bodies: Sequence[Array], obj: Array | None, poses: Array) -> Array:
        """See :meth:`kdqp.kernels.StepKernels.place`."""
        m = self.model
        for r, idx in enumerate(self._riders[:-1]):
            if idx.size:
                poses[idx] = bodies[r][m._place_body[idx]] @ m._place_frames[idx]
        idx = self._riders[-1]
        if idx.size:
            assert obj is not None
            poses[idx] = obj @ m._place_frames[idx]
        return poses

    def broad_phase(self, poses: Array) -> Array:
        """See :meth:`kdqp.kernels.StepKernels.broad_phase`."""
        m = self.model
        rot = poses[:, :3, :3]
        pos = poses[:, :3, 3]
        centre = (rot @ m.box_center[:, :, None])[:, :, 0] + pos if m._offset_bounds else pos
        half = (np.abs(rot) @ m.box_half[:, :, None])[:, :, 0]
        gaps = np.abs(centre[m.ia] - centre[m.ib]) - half[m.ia] - half[m.ib]
        gaps = np.maximum(gaps, 0.0)
        return np.einsum("ij,ij->i", gaps, gaps)

    def exact(self, poses: Array) -> tuple[Index, Index, Array, Array, Array, Array, Array,
                                           float, int]:
        """See :meth:`kdqp.kernels.StepKernels.exact`."""
        m = self.model
        if not np.isfinite(poses).all():
            raise CollisionError("non-finite shape pose (joint values not finite?)")
        sq = self.broad_phase(poses)
        inside = sq <= m._d_i_sq
        cand = np.flatnonzero(inside)
        lower = float(np.sqrt(sq[~inside].min(initial=np.inf)))
        c = cand.size
        d, pa, pb, nn = np.full(c, np.nan), np.full((c, 3), np.nan), np.full((c, 3), np.nan), \
            np.full((c, 3), np.nan)
        extra: list[_Rows] = []
        if c:
            axis = poses[:, :3, 2] * m.half_length[:, None]
            ends = np.concatenate([poses[:, :3, 3] - axis, poses[:, :3, 3] + axis])
            kinds = m.kind[cand]
            for kind, rows_of in ((SWEPT_SWEPT, _swept_swept_rows), (SWEPT_BOX, _swept_box_rows)):
                sel = np.flatnonzero(kinds == kind)
                if sel.size:
                    prim, more = rows_of(m, cand[sel], poses, ends)
                    d[sel], pa[sel], pb[sel], nn[sel] = prim
                    extra += more
        generic = m.kind[cand] == GENERIC
        lower = min(lower, float(d[~generic].min(initial=np.inf)))
        keep = generic | (d <= m.d_i)
        pairs = [cand[keep]] + [x[0] for x in extra]
        sub = [np.where(generic[keep], -1, 0)] + [x[1] for x in extra]
        cols = [(d[keep], pa[keep], pb[keep], nn[keep])] + [x[2:] for x in extra]
        p_all = np.concatenate(pairs).astype(np.int64)
        d_all, pa_all, pb_all, n_all = (np.concatenate([x[k] for x in cols]) for k in range(4))
        frames = poses[m.ia[p_all]]
        local = ((pa_all - frames[:, :3, 3])[:, None, :] @ frames[:, :3, :3])[:, 0]
        return (p_all, np.concatenate(sub).astype(np.int64), d_all, pa_all, pb_all, n_all,
                local, lower, int(generic.sum()))

    def rows(self, pairs: Index, point_a: Array, point_b: Array, normal: Array,
             screws: Sequence[Array], starts: Index, n_vars: int) -> Array:
        """See :meth:`kdqp.kernels.StepKernels.rows`."""
        m = self.model
        if self._screws.shape[2] != n_vars:
            self._screws = np.zeros((len(m.elements), 6, n_vars))
        stack = self._screws
        for r, start in enumerate(starts.tolist()):
            idx = m._moved_by[r]
            if idx.size:
                stack[idx, :, start:start + screws[r].shape[1]] = screws[r][None] * m._masks[r]
        ia, ib = m.ia[pairs], m.ib[pairs]
        wa = np.concatenate([cross(point_a, normal), normal], axis=1)[:, None, :]  # m×1×6
        wb = np.concatenate([cross(point_b, normal), normal], axis=1)[:, None, :]
        return (wb @ stack[ib])[:, 0] - (wa @ stack[ia])[:, 0]


#: Extra rows of a kind: ``(pairs, sub, d, p_a, p_b, n)``.
_Rows = tuple[Index, Index, Array, Array, Array, Array]


def _swept_swept_rows(m: CollisionModel, pk: Index, poses: Array, ends: Array
                      ) -> tuple[tuple[Array, Array, Array, Array], list[_Rows]]:
    """Capsule pairs ``pk``: their closest points, and rows for each segment end against the
    other segment when they are near parallel and near ``d_s`` (the closest points jump
    between the ends when two capsules turn parallel), sub-major, without repeats."""
    n = poses.shape[0]
    a, b = m.ia[pk], m.ib[pk]
    ra, rb = m.radius[a], m.radius[b]
    a0, a1, b0, b1 = ends[a], ends[a + n], ends[b], ends[b + n]
    shapes = shape_kernels(m.kernels)
    dd, qa, qb, qn, s0, t0 = shapes.segments(a0, a1, ra, b0, b1, rb)
    da, db = a1 - a0, b1 - b0
    dot = (da * db).sum(axis=1)
    par = np.flatnonzero((dot * dot > PARALLEL_COS2 * (da * da).sum(axis=1)
                          * (db * db).sum(axis=1)) & (dd <= m.feature_distance))
    if not par.size:
        return (dd, qa, qb, qn), []
    kp, pp = par.size, pk[par]
    xd, xa, xb, xn, ps, pt = shapes.segments(
        ends[m._ss_a0[1:, pp].ravel()], ends[m._ss_a1[1:, pp].ravel()], np.tile(ra[par], 4),
        ends[m._ss_b0[1:, pp].ravel()], ends[m._ss_b1[1:, pp].ravel()], np.tile(rb[par], 4))
    # Parameters on a and b of each row (ends: s or t fixed at 0 or 1).
    ps = np.concatenate([s0[par], ps]).reshape(5, kp)
    pt = np.concatenate([t0[par], pt]).reshape(5, kp)
    ps[1], ps[2] = 0.0, 1.0
    pt[3], pt[4] = 0.0, 1.0
    la_, lb_ = 2.0 * m.half_length[a[par]], 2.0 * m.half_length[b[par]]
    close = ((np.abs(ps[:, None] - ps[None]) * la_ < DEDUP_TOLERANCE)
             & (np.abs(pt[:, None] - pt[None]) * lb_ < DEDUP_TOLERANCE))
    keep_x = ~np.asarray((close & _EARLIER5).any(axis=1))[1:] \
        & (xd.reshape(4, kp) <= np.minimum(dd[par] + FEATURE_BAND, m.d_i))
    sub, rr = np.nonzero(keep_x)
    flat = sub * kp + rr
    return (dd, qa, qb, qn), [(pp[rr], sub + 1, xd[flat], xa[flat], xb[flat], xn[flat])]


def _swept_box_rows(m: CollisionModel, pk: Index, poses: Array, ends: Array
                    ) -> tuple[tuple[Array, Array, Array, Array], list[_Rows]]:
    """Capsule–box pairs ``pk``: their closest points, and for pairs near ``d_s`` rows at
    the breakpoints (the capsule ends, the face-plane crossings: where the closest point
    jumps to when the capsule turns parallel to a face), pair-major, without repeats."""
    n = poses.shape[0]
    a, b = m.ia[pk], m.ib[pk]
    rb_, tb = poses[b, :3, :3], poses[b, :3, 3]
    local = (np.stack([ends[a], ends[a + n]], axis=1) - tb[:, None, :]) @ rb_
    la, lb = local[:, 0], local[:, 1]
    ra, half = m.radius[a], m.half_extents[b]
    shapes = shape_kernels(m.kernels)
    dd, qa, _qb, qn = shapes.segment_box(la, lb, ra, half, False)
    rt = rb_.transpose(0, 2, 1)
    wa = (qa[:, None, :] @ rt)[:, 0] + tb
    wn = (qn[:, None, :] @ rt)[:, 0]
    prim = (dd, wa, wa + dd[:, None] * wn, wn)
    par = np.flatnonzero(dd <= m.feature_distance)
    if not par.size:
        return prim, []
    _d, _a, _b, _n, fd, fa, _fb, fn, tm, ts = shapes.segment_box(la[par], lb[par], ra[par],
                                                                 half[par], True)
    # A breakpoint repeats the closest point or the previous breakpoint when their
    # parameters coincide (the box point is a function of it).
    seg_len = 2.0 * m.half_length[a[par]][:, None]
    fresh = np.abs(ts - tm[:, None]) * seg_len >= DEDUP_TOLERANCE
    fresh[:, 1:] &= (ts[:, 1:] - ts[:, :-1]) * seg_len >= DEDUP_TOLERANCE
    near = (fd <= np.minimum(dd[par] + FEATURE_BAND, m.d_i)[:, None]) & fresh
    rr, cc = np.nonzero(near)
    wf = np.concatenate([fa, fn], axis=1) @ rt[par]  # rows 0–7 points, 8–15 normals
    fdd = fd[rr, cc]
    fwa = wf[rr, cc] + tb[par[rr]]
    fwn = wf[rr, cc + 8]
    return prim, [(pk[par[rr]], cc + 1, fdd, fwa, fwa + fdd[:, None] * fwn, fwn)]
