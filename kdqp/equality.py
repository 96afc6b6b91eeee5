"""The step's Kirchhoff–Davies equality ``A x = b`` and the sample error it feeds back.

For every circuit ``r`` (robot ``i``, sign ``σ_r``; the paper's eq. 14) the equality over
the secondary speeds ``x = [q̇; θ̇_free]`` reads::

    σ_r J_i q̇_i + Σ_e B_re C_e θ̇_e  =  σ_r · ε_i / h            (λ rows per circuit)

``J_i`` is robot ``i``'s current screws (6×n_i, ``[ω; v_O]`` in the world frame),
``C_e θ̇_e`` the free joints of virtual chain ``e`` (their columns in the world frame),
``h`` the step [s] and ``ε_i`` the world twist carrying the tool from where it is to
where the task wants it at the end of the step::

    ε_i = log(D_i A_i⁻¹) − ½ Σ_{a<b} [$_a Δ_a, $_b Δ_b]

(``D_i``: the desired, ``A_i``: the current tool pose; the second term is the BCH
second-order part of the joint step ``Δ = h q̇_pred``, predicted from earlier speeds,
which a linear step cannot represent). Free chains add their own BCH term
``½ [F, ε_raw]`` with ``F`` the free joints' motion over the step.

The robot columns, ``ε`` and ``b`` have a numpy and a C implementation of
:class:`kdqp.kernels.EqualityKernels` (README, "What runs in C"); both agree to rounding.
The planar case keeps the rows ``(ω_z, v_x, v_y)`` (λ = 3).
"""

from __future__ import annotations

import functools
import math
from collections.abc import Sequence

import numpy as np

from kdqp import kernels as _kernels
from kdqp.kernels import EqualityKernels, EqualityLayout
from kdqp.robot import RobotGroup
from kdqp.se3 import LIE_BRACKET, Array, bracket, log6
from kdqp.system import System

__all__ = ["StepEquality", "relative_poses", "sample_error", "second_order_term"]

_LIE_FLAT = np.ascontiguousarray(LIE_BRACKET.reshape(6, 36).T)
_NO_STEP = np.zeros(0)


def second_order_term(screws: Array, delta: Array) -> Array:
    """``½ Σ_{a<b} [$_a Δ_a, $_b Δ_b]``: the BCH term of a joint step's displacement.

    ``log(exp($_1Δ_1) ⋯ exp($_nΔ_n)) = Σ $_a Δ_a + ½ Σ_{a<b} [$_a Δ_a, $_b Δ_b] + O(Δ³)``.

    Args:
        screws: Current screws 6×n, or a stack R×6×n (one chain per row).
        delta: Joint steps (n,), or R×n.

    Returns:
        The term (6,), or R×6.
    """
    a = screws * delta[..., None, :]
    c = np.cumsum(a, axis=-1) - a  # Σ_{i<j} A_i for each column j
    moments = c @ np.swapaxes(a, -1, -2)  # Σ_j C_j A_jᵀ, …×6×6
    return 0.5 * (moments.reshape(*moments.shape[:-2], 36) @ _LIE_FLAT)


def relative_poses(a: Array, b: Array) -> Array:
    """Top 3×4 blocks of ``a_i b_i⁻¹`` for stacks of poses (R×4×4 each): R×3×4.

    The blocks feed :func:`~kdqp.se3.log6` (which reads only the top three rows).
    """
    rot = a[:, :3, :3] @ np.swapaxes(b[:, :3, :3], 1, 2)
    out = np.empty((a.shape[0], 3, 4))
    out[:, :, :3] = rot
    out[:, :, 3] = a[:, :3, 3] - (rot @ b[:, :3, 3, None])[..., 0]
    return out


def sample_error(tools: Array, desired: Array | Sequence[Array],
                 kernels: str | None = None) -> float:
    """Largest position [m] or rotation [rad] gap between actual and desired tool poses.

    The rotation gap is ``‖R_d − R_a‖_F / √2 = ‖R_dᵀR_a − I‖_F / √2``, equal to the angle
    to first order and never below ``2 sin(θ/2)``; cheap enough for every step.

    Args:
        tools: Actual tool poses, R×4×4 (world frame).
        desired: Desired tool poses, R×4×4.
        kernels: ``"numpy"``, ``"native"`` or None (the process-wide choice).

    Returns:
        The largest gap (NaN if a pose holds NaN).
    """
    actual = np.ascontiguousarray(tools, dtype=float)
    wanted = np.ascontiguousarray(desired, dtype=float)
    if actual.shape != wanted.shape or actual.ndim != 3:
        return NUMPY_EQUALITY.pose_gap(actual, wanted)
    return equality_kernels(_kernels.resolve(kernels)).pose_gap(actual, wanted)


class NumpyEquality:
    """:class:`~kdqp.kernels.EqualityKernels` in numpy (the reference)."""

    def equality(self, layout: EqualityLayout, screws: Sequence[Array], tools: Array,
                 targets: Array, h: float, step: Array | None
                 ) -> tuple[Array, Array, Array]:
        """See :meth:`kdqp.kernels.EqualityKernels.equality`."""
        lam, rows, n_c = layout.lam, layout.rows, layout.circuit_robot.size
        a = np.zeros((lam * n_c, layout.n_vars))
        raw = np.array([log6(e) for e in relative_poses(targets, tools)])  # world twists
        if step is None:
            eps = raw
        else:
            padded = np.zeros((len(screws), 6, layout.n_max))
            for i, s in enumerate(screws):
                padded[i, :, :s.shape[1]] = s
            eps = raw - second_order_term(padded, step)
        for c, (r, sign) in enumerate(zip(layout.circuit_robot.tolist(),
                                          layout.circuit_sign.tolist(), strict=True)):
            start = int(layout.col_start[r])
            a[c * lam:(c + 1) * lam, start:start + screws[r].shape[1]] = sign * screws[r][rows]
        b = ((layout.circuit_sign / h)[:, None] * eps[layout.circuit_robot][:, rows]).reshape(-1)
        return a, b, raw

    def pose_gap(self, actual: Array, desired: Array) -> float:
        """See :meth:`kdqp.kernels.EqualityKernels.pose_gap`."""
        diff = desired[:, :3] - actual[:, :3]
        rot = np.sqrt(0.5 * np.einsum("rij,rij->r", diff[:, :, :3], diff[:, :, :3]))
        return float(max(np.abs(diff[:, :, 3]).max(initial=0.0), rot.max(initial=0.0))) \
            if np.isfinite(diff).all() else math.nan


class NativeEquality(_kernels.NativeKernels):
    """:class:`~kdqp.kernels.EqualityKernels` by the C extension ``kdqp._kinematics``."""

    def equality(self, layout: EqualityLayout, screws: Sequence[Array], tools: Array,
                 targets: Array, h: float, step: Array | None
                 ) -> tuple[Array, Array, Array] | None:
        """See :meth:`kdqp.kernels.EqualityKernels.equality`."""
        n_c = layout.circuit_robot.size
        a = np.empty((n_c * layout.lam, layout.n_vars))
        b = np.empty(n_c * layout.lam)
        raw = np.empty((len(screws), 6))
        ok = self._lib.equality(
            layout.n_max, layout.lam, layout.n_vars, h, screws, np.ascontiguousarray(tools),
            np.ascontiguousarray(targets), _NO_STEP if step is None else
            np.ascontiguousarray(step), layout.rows, layout.circuit_robot, layout.circuit_sign,
            layout.col_start, a, b, raw)
        return (a, b, raw) if ok else None

    def pose_gap(self, actual: Array, desired: Array) -> float:
        """See :meth:`kdqp.kernels.EqualityKernels.pose_gap`."""
        return float(self._lib.pose_gap(actual.shape[0], actual, desired))


NUMPY_EQUALITY = NumpyEquality()


@functools.cache
def equality_kernels(choice: _kernels.Choice) -> EqualityKernels:
    """The implementation of a resolved choice (:func:`kdqp.kernels.resolve`)."""
    lib = _kernels.kinematics_extension(choice)
    return NUMPY_EQUALITY if lib is None else NativeEquality(lib)


class StepEquality:
    """Builds a step's equality ``A x = b`` for a system (one per planner).

    Args:
        system: Robots, chains and circuits.
        group: The robots' batched kinematics (its slices order the columns).
        kernels: ``"numpy"`` or ``"native"`` (README, "What runs in C"); default: the
            group's choice. Resolved here once.
    """

    def __init__(self, system: System, group: RobotGroup, kernels: str | None = None) -> None:
        self.system = system
        self.group = group
        robots = system.robots
        self.slices = group.slices
        self.n_joints = sum(r.dof for r in robots)
        self.n_vars = self.n_joints + system.n_free
        self.lam = system.lam
        self._padded_shape = (len(robots), group.n_max)
        self._pad_index = (np.concatenate([np.full(r.dof, i) for i, r in enumerate(robots)]),
                           np.concatenate([np.arange(r.dof) for r in robots]))
        self._equal_dofs = len({r.dof for r in robots}) == 1
        i64 = np.int64
        self.layout = EqualityLayout(
            lam=self.lam, n_vars=self.n_vars, n_max=group.n_max,
            rows=np.array(system.rows if system.planar else range(6), dtype=i64),
            circuit_robot=np.array([c.robot for c in system.circuits], dtype=i64),
            circuit_sign=np.array([float(c.sign) for c in system.circuits]),
            col_start=np.array([sl.start for sl in self.slices], dtype=i64))
        # A slice (a view, no copy) for the spatial case; the planar rows otherwise.
        self.rows: slice | list[int] = system.rows if system.planar else slice(0, 6)
        # Which chain contributes free columns to which circuit.
        self._free_cols: list[list[tuple[int, float]]] = [
            [(ci, s) for ci, s in circ.chains if system.chains[ci].chain.n_free]
            for circ in system.circuits]
        #: The resolved kernels choice, ``"numpy"`` or ``"native"``.
        self.kernels = group.kernels if kernels is None else _kernels.resolve(kernels)
        self._kernels = equality_kernels(self.kernels)

    def __call__(self, screws: Sequence[Array], tools: Array | Sequence[Array],
                 targets: Array | Sequence[Array], h: float, free: Array,
                 poses: dict[str, Array], ends: list[Array],
                 predicted: Array | None) -> tuple[Array, Array]:
        """The equality ``A x = b`` of one step.

        Args:
            screws: Per robot, current screws (6×n_i, world frame) at the step's ``q``.
            tools: Per robot, current tool pose (R×4×4, world frame).
            targets: Per robot, the desired tool pose at the end of the step (R×4×4).
            h: Step [s].
            free: Free joint values (n_free,).
            poses: Body poses at the end of the step (for free chain columns).
            ends: Chain end poses at the end of the step.
            predicted: Joint speeds (n_vars,) predicting the step's second-order term, or
                None.

        Returns:
            ``(A, b)``: (λc × n_vars) and (λc,) [rad/s, m/s].
        """
        tools_arr = np.asarray(tools, dtype=float)
        targets_arr = np.asarray(targets, dtype=float)
        step: Array | None = None
        if predicted is not None:
            if self._equal_dofs:
                step = (predicted[: self.n_joints] * h).reshape(self._padded_shape)
            else:
                step = np.zeros(self._padded_shape)
                step[self._pad_index] = predicted[: self.n_joints] * h
        out = self._kernels.equality(self.layout, screws, tools_arr, targets_arr, h, step)
        if out is None:  # a rotation error near π: the numpy path's log6 branch
            out = NUMPY_EQUALITY.equality(self.layout, screws, tools_arr, targets_arr, h, step)
        a, b, raw = out
        if self.system.n_free:
            self._add_free(a, b, raw, h, free, poses, ends, predicted)
        return a, b

    def _add_free(self, a: Array, b: Array, raw: Array, h: float, free: Array,
                  poses: dict[str, Array], ends: list[Array], predicted: Array | None) -> None:
        """Add the free joints' columns, and their BCH term ``½ [F, ε_raw]`` to ``b``."""
        lam, rows, sysm = self.lam, self.rows, self.system
        for r, circ in enumerate(sysm.circuits):
            if not self._free_cols[r]:
                continue
            free_motion = np.zeros(6)
            for ci, s in self._free_cols[r]:
                c = sysm.chains[ci]
                f = free[c.free_offset: c.free_offset + c.chain.n_free]
                cols = c.chain.columns_in_world(sysm.tail_pose(ci, poses), ends[ci],
                                                f)[:, c.chain.free_mask]
                start = self.n_joints + c.free_offset
                a[r * lam:(r + 1) * lam, start: start + c.chain.n_free] = s * cols[rows]
                if predicted is not None:
                    free_motion -= (s * circ.sign * h) * (cols @ predicted[start: start +
                                                                           c.chain.n_free])
            if predicted is not None:
                # exp(JΔ + ½Σ[..]) = exp(F) exp(ε): move the BCH terms to the right-hand side
                term = 0.5 * bracket(free_motion, raw[circ.robot])
                b[r * lam:(r + 1) * lam] += (circ.sign / h) * term[rows]
