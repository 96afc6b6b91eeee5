"""Velocity-damper constraint and repulsive cost (Faverjon & Tournassoud, 1987).

For every checked pair inside the influence distance ``d_i`` the continuous damper is
``ḋ ≥ −ξ (d − d_s)/(d_i − d_s)`` (``ξ = collision.gain`` [m/s]). kdqp plans in steps of
``dt`` with the speed held over the step, so it imposes the damper's exact discrete form,
the share ``σ = 1 − exp(−ξ dt/(d_i − d_s))`` of the margin per step::

    d + dt ḋ + ê  ≥  d_s + (1 − σ)(d − d_s)      i.e.   −J x ≤ (σ (d − d_s) + ê) / dt

with ``ḋ = J x = nᵀ (v_b − v_a)`` from the current screws and the witness points
(:mod:`kdqp.collision.model`). ``ê ≤ 0`` is the second-order part of the distance
change (curved point paths under rotation) that the linear prediction misses: kdqp
measures it on the previous step of the same row,
``ê = min(0, d_k − d_{k−1} − J_{k−1}(q_k − q_{k−1}))``, and subtracts it (times
:data:`CURVATURE_SAFETY`). It is not extrapolated when the row's witness jumped on its
body (:data:`WITNESS_JUMP`: parallel contact, where the closest point changes feature) or
when the drop exceeds :data:`SWITCH_LIMIT`; the extra rows of
:mod:`kdqp.collision.model` (capsule ends, face-plane crossings) see those jumps coming.
Since ``σ < 1`` the margin shrinks at most geometrically and the clearance at every sample
stays ``≥ d_s`` up to the change of the second-order term between steps (well below
1e-6 m at the speeds of the paper's example; the tests pin ``d ≥ d_s − 1e-6``). Pairs
beyond ``d_i`` get no row; a step cannot jump from beyond ``d_i`` to below ``d_s`` unless a
point moves faster than ``(d_i − d_s)/dt`` (9 m/s with the defaults).

The soft term adds, for the pairs inside ``d_i``, ::

    ½ w Σ u² (ḋ − ξ u)²,      u = clip((d_i − d)/(d_i − d_s), 0, 1)

to the step cost (``w = collision.repulsion_weight`` [s²/m² relative to the speed norm
``½ q̇ᵀ W q̇``]): each pair is asked to separate at ``ξ u`` (0 at ``d_i``, the damper's
gain ``ξ`` at ``d_s``), with a weight ``w u²`` that fades in from 0 at ``d_i``, so the term
switches on without a kick. Only each pair's closest-point row takes part (the extra
feature rows appear already inside ``d_i``; they serve the hard constraint).

The bounds ``h`` (with ``ê``) and the count of tight rows are computed by the C kernel
``damper_terms`` of ``kdqp.collision._native`` when the model runs on the C kernels
(:mod:`kdqp.kernels`), else by the numpy code of this module. The compiled controller
tick and the compiled planner step compute the same rows and bounds inside their one C
call (:meth:`kdqp.tick.CompiledStep.set_collision`, from
:meth:`VelocityDamper.kernel_tables`), keeping the damper's memory in C;
:meth:`VelocityDamper.memory` and :meth:`VelocityDamper.remember` hand it over when a
tick is redone in Python, and the planner lends the damper the compiled step's memory
(:meth:`VelocityDamper.lend`), which the damper takes back the next time it evaluates.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any

import numpy as np

from kdqp.collision.model import (
    DEDUP_TOLERANCE,
    FEATURE_BAND,
    GENERIC,
    PARALLEL_COS2,
    SWEPT_BOX,
    CollisionModel,
    StepDistances,
)
from kdqp.kernels import Index
from kdqp.se3 import Array
from kdqp.terms import (
    ClearanceRecord,
    Constraint,
    Cost,
    Inequalities,
    Objective,
    StepContext,
    zero_cost,
)

#: Factor on the measured second-order distance change ``ê`` of the previous step.
CURVATURE_SAFETY = 1.5
#: A larger unpredicted drop of a distance over one step is taken for a switch of the
#: witness features rather than curvature, and not extrapolated [m].
SWITCH_LIMIT = 2e-4
#: A witness point moving more than this on its body over one step has jumped [m].
WITNESS_JUMP = 0.005
#: A row is counted active when its slack is below this [m/s].
ACTIVE_TOLERANCE = 1e-7

#: Core kinds of the polytope kernel (``kdqp.collision._native.core``): a polytope, or a
#: segment swept by a ball.
CORE_POLYTOPE, CORE_SEGMENT = 0, 1

#: What a damper remembers of a step (:meth:`VelocityDamper.memory`).
DamperMemory = tuple[Index, Array, Array, Array, Array, float, Array]
#: Where a damper's memory is kept meanwhile (:meth:`VelocityDamper.lend`): gives it back
#: with the step it is of.
MemorySource = Callable[[], tuple[DamperMemory | None, int]]


def distances(model: CollisionModel, context: StepContext) -> StepDistances:
    """The model's distances and rows at this step, evaluated once per step context."""
    return context.shared(model, model.evaluate)


class VelocityDamper(Constraint):
    """The per-step velocity damper rows ``G x ≤ h`` of every pair inside ``d_i``.

    Args:
        model: The scene's collision model.
        safety_distance: ``d_s`` [m].
        gain: ``ξ`` [m/s] > 0: the approach speed allowed at ``d_i``.
    """

    def __init__(self, model: CollisionModel, safety_distance: float, gain: float) -> None:
        if not gain > 0.0:
            raise ValueError("gain must be positive")
        if not model.d_i > safety_distance:
            raise ValueError("the influence distance must exceed the safety distance")
        self.model = model
        self.d_s = float(safety_distance)
        self.gain = float(gain)
        self._prev: DamperMemory | None = None
        self._prev_step = -2
        self._lent: MemorySource | None = None
        self._slot = np.zeros(0, dtype=int)  # row of each key at the previous step, or −1
        self._share_key: tuple[float, float, float, float] | None = None
        self._share = 0.0

    def reset(self) -> None:
        """Forget the previous step (a new start: no second-order term is carried over)."""
        self._prev = None
        self._prev_step = -2
        self._lent = None

    def lend(self, source: MemorySource | None) -> None:
        """Leave the memory to ``source`` (a compiled step that computed this damper's
        rows: :meth:`kdqp.tick.CompiledStep.lent_memory`), which gives it back the next
        time the damper evaluates or is asked for it (``None``: keep its own)."""
        self._lent = source

    def lent_to(self, source: MemorySource) -> bool:
        """Whether the memory is left to ``source`` (the compiled step's is the newest)."""
        return self._lent is source

    def _take_back(self) -> None:
        """Take the memory back from where it was lent (:meth:`lend`)."""
        if self._lent is not None:
            source, self._lent = self._lent, None
            memory, step = source()
            self._prev, self._prev_step = memory, step if memory is not None else -2

    def memory(self, step: int) -> DamperMemory | None:
        """The rows it remembers of step ``step`` (``(keys, d, J, q, h, dt, local_a)``: the
        rows' identities (m,), distances (m,) [m], rows ``J`` (m × n_vars), the joint values
        (n_joints,), bounds (m,), step length [s] and witnesses in shape a's frame (m×3)),
        or ``None`` when it remembers none of that step (for the compiled tick, which keeps
        the same memory in C: :meth:`kdqp.tick.CompiledStep.set_collision`)."""
        self._take_back()
        return self._prev if self._prev is not None and self._prev_step == step else None

    def remember(self, memory: DamperMemory | None, step: int) -> None:
        """Remember ``memory`` (as :meth:`memory` gives it) as the rows of step ``step``
        (``None``: none, as after :meth:`reset`)."""
        self._lent = None
        self._prev = memory
        self._prev_step = step if memory is not None else -2

    def kernel_tables(self) -> dict[str, Any] | None:
        """The model's tables and the damper's settings as the compiled tick takes them
        (keywords of ``kdqp._tick.Step.set_collision``), or ``None`` when the model runs on
        the numpy kernels or has a pair with a cylinder (its distance may need fcl, from
        Python). The polytope cores (boxes, convex meshes) of the generic pairs go packed
        (:func:`_core_tables`)."""
        m = self.model
        generic = np.concatenate([m.ia[m.kind == GENERIC], m.ib[m.kind == GENERIC]])
        if m.native is None or any(m.elements[int(e)].shape.kind == "cylinder"
                                   for e in generic):
            return None
        ints = {"ia": m.ia, "ib": m.ib, "kind": m.kind, "place_robot": m._place_robot,
                "place_body": m._place_body, "mover": m.mover, "body": m.body}
        floats = {"radius": m.radius, "half_length": m.half_length,
                  "half_extents": m.half_extents, "box_center": m.box_center,
                  "box_half": m.box_half, "frames": m._place_frames, "poses": m.poses,
                  "object_in_tool": _EMPTY if m.object_in_tool is None else m.object_in_tool}
        return {**{k: np.ascontiguousarray(v, dtype=np.int64) for k, v in ints.items()},
                **{k: np.ascontiguousarray(v, dtype=float) for k, v in floats.items()},
                **_core_tables(m),
                "offset": m._offset_bounds, "carrier": m.carrier, "d_i": m.d_i,
                "feature_distance": m.feature_distance, "band": FEATURE_BAND,
                "dedup": DEDUP_TOLERANCE, "cos2": PARALLEL_COS2, "d_s": self.d_s,
                "gain": self.gain, "switch_limit": SWITCH_LIMIT, "witness_jump": WITNESS_JUMP,
                "active_tol": ACTIVE_TOLERANCE, "curvature": CURVATURE_SAFETY}

    def share(self, dt: float) -> float:
        """Share ``1 − exp(−ξ dt/(d_i − d_s))`` of the margin one step of ``dt`` may close."""
        key = (dt, self.gain, self.model.d_i, self.d_s)
        if key != self._share_key:
            self._share_key = key
            self._share = float(-np.expm1(-self.gain * dt / (self.model.d_i - self.d_s)))
        return self._share

    def _second_order(self, context: StepContext, dist: StepDistances, keys: Array) -> Array:
        """``ê`` per row (≤ 0): the previous step's unpredicted distance change.

        Only rows that follow fixed body points (the closest points, capsule ends) and were
        present at the previous step; a drop beyond :data:`SWITCH_LIMIT` is a switch of
        features, not curvature, and is not extrapolated. ``keys`` are the rows' identities
        (:func:`_keys`, (m,)).
        """
        prev = self._prev
        m = dist.pairs.size
        if prev is None or self._prev_step != context.step - 1 or not m or not prev[0].size:
            return np.zeros(m)
        keys_prev, d_prev, rows_prev, q_prev, _h, _dt, local_prev = prev
        self._check_slot()
        self._slot[keys_prev] = np.arange(keys_prev.size)
        j = self._slot[keys]
        self._slot[keys_prev] = -1
        found = j >= 0
        sub = keys % 16
        material = (self.model.kind[dist.pairs] != SWEPT_BOX) | (sub == 0) | (sub == 1) \
            | (sub == 8)
        dq = context.q - q_prev
        e = dist.distance - d_prev[j] - rows_prev[j, : dq.size] @ dq
        # A witness that jumped on its body (parallel contact) is a switch, not curvature.
        jumped = np.abs(dist.local_a - local_prev[j]).max(axis=1) > WITNESS_JUMP
        use = found & material & ~jumped & (e > -SWITCH_LIMIT)
        return np.where(use, np.minimum(e, 0.0), 0.0)

    def inequalities(self, context: StepContext) -> Inequalities:
        """Rows ``−J x ≤ (σ (d − d_s) + CURVATURE_SAFETY · ê) / dt`` (m × n_vars, m)."""
        g, h, _held = context.shared(self, self._rows)
        return Inequalities(_widen(g, context.n_vars), h)

    def rows_and_clearance(self, context: StepContext) -> tuple[Array, Array, float]:
        """The step's rows ``G x ≤ h`` (m × n_vars, m) and its smallest clearance [m] (a
        lower bound when no pair is inside ``d_i``): what a compiled tick needs, without
        the records of :meth:`inequalities` and :meth:`diagnose` (the same evaluation)."""
        g, h, _held = context.shared(self, self._rows)
        dist = distances(self.model, context)
        clearance = float(dist.distance.min()) if dist.pairs.size else float(dist.lower_bound)
        return g, h, clearance

    def _rows(self, context: StepContext) -> tuple[Array, Array, int]:
        """The step's rows ``(G, h)``, and how many rows of the previous step its solution
        held tight; once per step context (the Newton corrections reuse them)."""
        self._take_back()
        dist = distances(self.model, context)
        keys = _keys(dist)
        lib = self.model.native
        if lib is not None:
            h, held = self._native_bounds(lib, context, dist, keys)
        else:
            held = self._held_tight(context)
            e_hat = self._second_order(context, dist, keys)
            h = (self.share(context.dt) * (dist.distance - self.d_s)
                 + CURVATURE_SAFETY * e_hat) / context.dt
        g = -dist.rows
        self._prev = (keys, dist.distance, dist.rows, context.q.copy(), h, context.dt,
                      dist.local_a)
        self._prev_step = context.step
        return g, h, held

    def _held_tight(self, context: StepContext) -> int:
        """Rows of the previous step that its solution held tight (slack ≤
        :data:`ACTIVE_TOLERANCE`), from the joint motion since."""
        prev = self._prev
        if prev is None or self._prev_step != context.step - 1 or not prev[0].size:
            return 0
        x = (context.q - prev[3]) / prev[5]
        slack = prev[4] + prev[2][:, : x.size] @ x
        return int(np.count_nonzero(slack <= ACTIVE_TOLERANCE))

    def labels(self, context: StepContext) -> list[str]:
        """``collision:a|b`` for each row."""
        dist = distances(self.model, context)
        return [f"collision:{'|'.join(self.model.names[int(p)])}" for p in dist.pairs]

    def _check_slot(self) -> None:
        """Size the key → previous-row map (16 keys per pair, −1: no row)."""
        if self._slot.size != 16 * len(self.model.pairs):
            self._slot = np.full(16 * len(self.model.pairs), -1, dtype=np.int64)

    def _native_bounds(self, lib: Any, context: StepContext, dist: StepDistances,
                       keys: Array) -> tuple[Array, int]:
        """The bounds ``h`` and the previous rows held tight, by the C kernel
        ``damper_terms`` (the same as :meth:`_second_order` and :meth:`_held_tight`, to
        rounding)."""
        prev = self._prev
        linked = prev is not None and self._prev_step == context.step - 1 and prev[0].size > 0
        h = np.empty(dist.pairs.size)
        # Every array below is C-contiguous of the kernel's type by construction (the step
        # kernels' outputs, their differences, and this method's own earlier ones).
        if linked:
            assert prev is not None
            keys_prev, d_prev, rows_prev, q_prev, h_prev, dt_prev, local_prev = prev
            dq = context.q - q_prev
        else:
            keys_prev = d_prev = h_prev = _EMPTY
            rows_prev = local_prev = dq = _EMPTY
            dt_prev = 1.0
        self._check_slot()
        held = lib.damper_terms(
            linked, keys, keys_prev, self.model._c_kind, self._slot, dist.distance, d_prev,
            rows_prev, rows_prev.shape[1] if rows_prev.ndim == 2 else 0, dq, dist.local_a,
            local_prev, h_prev, float(dt_prev), SWITCH_LIMIT, WITNESS_JUMP,
            ACTIVE_TOLERANCE, self.share(context.dt), self.d_s, CURVATURE_SAFETY,
            float(context.dt), h)
        return h, int(held)

    def diagnose(self, context: StepContext) -> ClearanceRecord:
        """The step's clearance and closest pair (a lower bound when no pair is inside),
        and the rows of the previous step held tight."""
        dist = distances(self.model, context)
        held = context.shared(self, self._rows)[2]
        if not dist.pairs.size:
            return ClearanceRecord(float(dist.lower_bound), None, 0, held)
        i = int(dist.distance.argmin())
        a, b = self.model.names[int(dist.pairs[i])]
        return ClearanceRecord(float(dist.distance[i]), (a, b), int(dist.pairs.size), held)

    def explain(self, context: StepContext, x: Array | None) -> str | None:
        """The pair whose row the step without this term breaks most (else the pair
        closest to touching), for an infeasibility message."""
        dist = distances(self.model, context)
        if not dist.pairs.size:
            return None
        i = int(np.argmin(dist.distance))
        if x is not None:
            g, h, _ = context.shared(self, self._rows)
            i = int(np.argmax(g @ x[: g.shape[1]] - h))
        a, b = self.model.names[int(dist.pairs[i])]
        return (f"collision pair {a} – {b} at {dist.distance[i]:.6g} m "
                f"(safety distance {self.d_s:g} m)")


def _widen(rows: Array, n_vars: int) -> Array:
    """Rows padded with zero columns for extra variables (e.g. the task slacks of a
    relaxed step, which reuses the step's cached rows)."""
    if rows.shape[1] >= n_vars:
        return rows
    out = np.zeros((rows.shape[0], n_vars))
    out[:, : rows.shape[1]] = rows
    return out


_EMPTY = np.zeros(0)
_NO_INTS = np.zeros(0, dtype=np.int64)


def _core_tables(model: CollisionModel) -> dict[str, Array]:
    """Each element's polytope core for the compiled tick: its kind
    (:data:`CORE_POLYTOPE`, :data:`CORE_SEGMENT` for a swept shape, −1: none), and the
    elements' packed polytopes one after the other (:attr:`~kdqp.collision.geometry.
    Polytope.packed`) with where each starts (n + 1 offsets, floats and ints)."""
    shapes = [e.shape for e in model.elements]
    packed = [s.polytope.packed if s.polytope is not None else (_EMPTY, _NO_INTS)
              for s in shapes]
    kinds = [CORE_POLYTOPE if s.polytope is not None else CORE_SEGMENT if s.is_swept else -1
             for s in shapes]
    i64 = np.int64
    return {"core_kind": np.array(kinds, dtype=i64),
            "core_float_at": np.cumsum([0] + [f.size for f, _ in packed], dtype=i64),
            "core_int_at": np.cumsum([0] + [i.size for _, i in packed], dtype=i64),
            "core_floats": np.concatenate([f for f, _ in packed] + [_EMPTY]),
            "core_ints": np.concatenate([i for _, i in packed] + [_NO_INTS]).astype(i64)}


def _keys(dist: StepDistances) -> Array:
    """Identity of each row across steps: pair index and row kind."""
    return dist.pairs * 16 + dist.sub


class Repulsion(Objective):
    """Soft repulsion ``½ w Σ u² (ḋ − ξ u)²`` over the pairs inside ``d_i`` (module doc).

    Args:
        model: The scene's collision model.
        weight: ``w`` ≥ 0 [s²/m²].
        gain: ``ξ`` > 0 [m/s]: the separation speed asked for at ``d_s``.
        safety_distance: ``d_s`` [m].
    """

    def __init__(self, model: CollisionModel, weight: float, gain: float = 0.5,
                 safety_distance: float = 0.01) -> None:
        if not model.d_i > safety_distance:
            raise ValueError("the influence distance must exceed the safety distance")
        self.model = model
        self.weight = float(weight)
        self.gain = float(gain)
        self.d_s = float(safety_distance)

    def depth(self, distance: Array) -> Array:
        """``u = clip((d_i − d)/(d_i − d_s), 0, 1)`` for distances [m] (m,)."""
        return np.asarray(np.clip((self.model.d_i - distance) / (self.model.d_i - self.d_s),
                                  0.0, 1.0))

    def cost(self, context: StepContext) -> Cost:
        """``P = w Jᵀ diag(u²) J`` and ``c = −w ξ Jᵀ u³`` over the pairs inside ``d_i``."""
        p, c = zero_cost(context.n_vars)
        if self.weight <= 0.0:
            return Cost(p, c)
        dist = distances(self.model, context)
        main = dist.sub == 0
        if not main.any():
            return Cost(p, c)
        j = _widen(dist.rows, context.n_vars)[main]
        u = self.depth(dist.distance[main])
        weights = self.weight * u * u
        p += j.T @ (weights[:, None] * j)
        c -= j.T @ (weights * self.gain * u)
        return Cost(p, c)
