"""Serial robots as the seed paper gives them: joint screws at the reference configuration.

A robot is a chain of 1-DOF joints, each with a type (revolute, prismatic, helical), an
axis ``s`` and a point ``s_o`` expressed in the robot **base frame** at the reference
configuration ``q = 0`` (the paper's Table 1), a pitch for helical joints, optional
position limits and a maximum speed. Forward kinematics is the product of successive
screw displacements (the paper's eq. 17)::

    tool_in_world(q) = base_in_world · A_1(q_1) · … · A_n(q_n) · tool_in_base(0)

and the *current screws* (the columns of ``D`` in the paper) are the joint screws carried
to the current configuration, expressed in the world frame as ``[ω; v_O]`` twists
(see :mod:`kdqp.se3`). Their sum weighted by joint speeds is the tool twist (eq. 6).
"""

from __future__ import annotations

import itertools
from collections.abc import Sequence
from dataclasses import dataclass, field
from enum import Enum

import numpy as np
from numpy.typing import ArrayLike

from kdqp import kernels as _kernels
from kdqp.kernels import KinematicsKernels
from kdqp.se3 import (
    LEVI_CIVITA,
    Array,
    adjoint,
    prismatic_screw,
    revolute_screw,
    skew,
)

_EYE3 = np.eye(3)
_EYE4 = np.eye(4)
_LAST_ROW = np.array([0.0, 0.0, 0.0, 1.0])


def rodrigues_basis(k: Array, k2: Array, point: Array, lead: Array) -> Array:
    """Constant coefficients of the Rodrigues displacement (the paper's eq. 18).

    The top 3×4 block of a joint's displacement ``A(q)`` is linear in
    ``[1, sin q, 1 − cos q, q]``::

        [R | p] = [I | 0] + sin q [K | −K r] + (1 − cos q) [K² | −K² r] + q [0 | lead]

    Args:
        k: Skew matrices of the rotation axes (…×3×3; zero for prismatic joints).
        k2: Their squares (…×3×3).
        point: A point ``r`` on each axis (…×3) [m].
        lead: Translation per unit joint value (…×3): ``h s`` (helical), ``s``
            (prismatic), zero (revolute).

    Returns:
        …×4×12: the four flattened 3×4 blocks.
    """
    shape = k.shape[:-2]
    out = np.zeros((*shape, 4, 3, 4))
    out[..., 0, :, :3] = _EYE3
    out[..., 1, :, :3] = k
    out[..., 1, :, 3] = -np.matmul(k, point[..., None])[..., 0]
    out[..., 2, :, :3] = k2
    out[..., 2, :, 3] = -np.matmul(k2, point[..., None])[..., 0]
    out[..., 3, :, 3] = lead
    return out.reshape(*shape, 4, 12)


def screw_displacements(basis: Array, q: Array) -> Array:
    """Displacements ``A_i(q_i)`` (…×4×4) of joints with :func:`rodrigues_basis` ``basis``."""
    coef = np.empty((*q.shape, 1, 4))
    coef[..., 0, 0] = 1.0
    np.sin(q, out=coef[..., 0, 1])
    np.cos(q, out=coef[..., 0, 2])
    np.subtract(1.0, coef[..., 0, 2], out=coef[..., 0, 2])
    coef[..., 0, 3] = q
    out = np.empty((*q.shape, 4, 4))
    out[..., :3, :] = np.matmul(coef, basis).reshape(*q.shape, 3, 4)
    out[..., 3, :] = _LAST_ROW
    return out


class JointType(str, Enum):
    """Kind of a 1-DOF joint."""

    REVOLUTE = "revolute"
    PRISMATIC = "prismatic"
    HELICAL = "helical"


@dataclass(frozen=True)
class Joint:
    """One joint at the reference configuration, in the robot base frame.

    Attributes:
        type: Revolute, prismatic or helical.
        axis: Unit direction ``s`` (3,).
        point: A point ``s_o`` on the axis (3,) [m]; unused for prismatic joints.
        pitch: Helical pitch ``h`` [m/rad]; zero for revolute joints.
        lower: Lower position limit [rad] or [m] (``-inf`` if none).
        upper: Upper position limit [rad] or [m] (``+inf`` if none).
        max_velocity: Speed limit [rad/s] or [m/s] (``+inf`` if none).
        name: Optional label.
        max_acceleration: Acceleration limit [rad/s²] or [m/s²] (``+inf`` if none).
        max_jerk: Jerk limit [rad/s³] or [m/s³] (``+inf`` if none).
    """

    type: JointType
    axis: tuple[float, float, float]
    point: tuple[float, float, float] = (0.0, 0.0, 0.0)
    pitch: float = 0.0
    lower: float = -np.inf
    upper: float = np.inf
    max_velocity: float = np.inf
    name: str = ""
    max_acceleration: float = np.inf
    max_jerk: float = np.inf

    @property
    def screw(self) -> Array:
        """Unit screw ``[s; s_o × s + h s]`` or ``[0; s]`` in the base frame (6,)."""
        if self.type is JointType.PRISMATIC:
            return prismatic_screw(self.axis)
        pitch = self.pitch if self.type is JointType.HELICAL else 0.0
        return revolute_screw(self.axis, self.point, pitch)


@dataclass
class Robot:
    """A serial robot and its fast kinematics.

    Attributes:
        name: Unique name within a system.
        joints: The joints, base to tool.
        tool_in_base: Tool frame at ``q = 0`` in the base frame (4×4).
        base_in_world: Base frame in the world (4×4).
    """

    name: str
    joints: Sequence[Joint]
    tool_in_base: Array = field(default_factory=lambda: np.eye(4))
    base_in_world: Array = field(default_factory=lambda: np.eye(4))

    def __post_init__(self) -> None:
        self.joints = tuple(self.joints)
        n = len(self.joints)
        if n == 0:
            raise ValueError(f"robot {self.name!r} needs at least one joint")
        ad_base = adjoint(self.base_in_world)
        #: Unit screws at q = 0 in the world frame, 6×n.
        self.screws_at_zero = np.column_stack([ad_base @ j.screw for j in self.joints])
        self.tool_at_zero_in_world = self.base_in_world @ self.tool_in_base
        revolute = np.array([j.type is not JointType.PRISMATIC for j in self.joints])
        w = self.screws_at_zero[:3] * revolute  # rotation axes (zero for prismatic), 3×n
        v = self.screws_at_zero[3:]
        self._w = w.T.copy()  # n×3
        self._k = np.stack([skew(a) for a in self._w]) if n else np.zeros((0, 3, 3))
        self._k2 = self._k @ self._k
        # For a revolute/helical screw [s; r×s + h s]: r⊥ = s × v, h = s·v.
        self._r = np.cross(self._w, v.T)  # point on axis, n×3 (zero for prismatic)
        pitch = np.einsum("ij,ij->i", self._w, v.T)
        self._lin = np.where(revolute[:, None], pitch[:, None] * self._w, v.T)  # n×3
        self._basis = rodrigues_basis(self._k, self._k2, self._r, self._lin)
        self.lower = np.array([j.lower for j in self.joints], dtype=float)
        self.upper = np.array([j.upper for j in self.joints], dtype=float)
        self.max_velocity = np.array([j.max_velocity for j in self.joints], dtype=float)
        self.max_acceleration = np.array([j.max_acceleration for j in self.joints], dtype=float)
        self.max_jerk = np.array([j.max_jerk for j in self.joints], dtype=float)
        self._group: RobotGroup | None = None

    @property
    def dof(self) -> int:
        """Number of joints."""
        return len(self.joints)

    @property
    def joint_names(self) -> list[str]:
        """Each joint's name, else ``joint_<j>`` (1-based, as in results, plots, messages)."""
        return [j.name or f"joint_{i + 1}" for i, j in enumerate(self.joints)]

    def joint_displacements(self, q: ArrayLike) -> Array:
        """Screw displacements ``A_i(q_i)`` of every joint in the world frame, n×4×4."""
        return screw_displacements(self._basis, np.asarray(q, dtype=float))

    def kinematics(self, q: ArrayLike) -> tuple[Array, Array]:
        """Tool pose and current joint screws at ``q``.

        Args:
            q: Joint values (n,) [rad] or [m].

        Returns:
            ``(tool_in_world, screws_in_world)``: the 4×4 tool pose and the 6×n matrix
            whose column ``j`` is the current unit screw ``[ω; v_O]`` of joint ``j`` in
            the world frame (the spatial Jacobian: ``twist = screws_in_world @ qd``).
        """
        tool, screws, _ = self.kinematics_with_bodies(q)
        return tool, screws

    def kinematics_with_bodies(self, q: ArrayLike) -> tuple[Array, Array, Array]:
        """Like :meth:`kinematics`, plus the displacement of every body.

        Returns:
            ``(tool_in_world, screws_in_world, body_displacements)`` where
            ``body_displacements[k]`` (k = 0..n, (n+1)×4×4) is the world-frame
            displacement ``A_1 ⋯ A_k`` of the body after joint ``k − 1`` from its
            reference placement (index 0: the base, identity). A frame fixed to that
            body at ``frame_at_zero_in_world`` is at ``body_displacements[k] @
            frame_at_zero_in_world``.
        """
        if self._group is None:
            self._group = RobotGroup([self])
        tools, screws, bodies = self._group.kinematics(np.asarray(q, dtype=float).reshape(-1))
        return tools[0], screws[0], bodies[0]

    def tool_in_world(self, q: ArrayLike) -> Array:
        """Tool pose at ``q`` (4×4, world frame)."""
        return self.kinematics(q)[0]

    def screws_in_world(self, q: ArrayLike) -> Array:
        """Current unit joint screws at ``q``, 6×n, ``[ω; v_O]`` in the world frame."""
        return self.kinematics(q)[1]

    def twist_in_world(self, q: ArrayLike, qd: ArrayLike) -> Array:
        """Tool twist ``Σ $_j q̇_j`` (eq. 6) at ``q`` for joint speeds ``qd`` (6,)."""
        return self.kinematics(q)[1] @ np.asarray(qd, dtype=float)

    def screw_derivatives(self, screws_in_world: Array) -> Array:
        """Derivatives of the current screws: ``out[i, :, j] = ∂$_j/∂q_i`` (n×6×n).

        ``∂$_j/∂q_i = [$_i, $_j]`` (Lie bracket) for ``i < j``, zero otherwise.
        """
        s = screws_in_world
        n = s.shape[1]
        wi = s[:3].T[:, None, :]  # n×1×3
        vi = s[3:].T[:, None, :]
        wj = s[:3].T[None, :, :]  # 1×n×3
        vj = s[3:].T[None, :, :]
        w = np.cross(wi, wj)
        v = np.cross(wi, vj) - np.cross(wj, vi)
        out = np.concatenate([w, v], axis=2).transpose(0, 2, 1)  # n(i)×6×n(j)
        mask = np.triu(np.ones((n, n), dtype=bool), k=1)
        return out * mask[:, None, :]


class NumpyKinematics:
    """:class:`~kdqp.kernels.KinematicsKernels` in numpy (the reference)."""

    def forward(self, basis: Array, s0: Array, tool0: Array, q: Array
                ) -> tuple[Array, Array, Array]:
        """See :meth:`kdqp.kernels.KinematicsKernels.forward`."""
        n, n_r = q.shape
        disp = screw_displacements(basis, q)
        prefix = np.empty((n + 1, n_r, 4, 4))
        prefix[0] = _EYE4
        for j in range(n):
            np.matmul(prefix[j], disp[j], out=prefix[j + 1])
        prot = prefix[:n, :, :3, :3]
        w = np.matmul(prot, s0[..., :3, None])[..., 0]  # n×R×3
        v = np.matmul(prot, s0[..., 3:, None])[..., 0]
        p = np.ascontiguousarray(prefix[:n, :, :3, 3])
        v += np.einsum("ijk,...j,...k->...i", LEVI_CIVITA, p, w)
        screws = np.concatenate([w, v], axis=2).transpose(1, 2, 0)  # R×6×n (padded)
        return np.matmul(prefix[n], tool0), screws, prefix


class NativeKinematics(_kernels.NativeKernels):
    """:class:`~kdqp.kernels.KinematicsKernels` by the C extension ``kdqp._kinematics``."""

    def forward(self, basis: Array, s0: Array, tool0: Array, q: Array
                ) -> tuple[Array, Array, Array]:
        """See :meth:`kdqp.kernels.KinematicsKernels.forward`."""
        n, n_r = q.shape
        prefix = np.empty((n + 1, n_r, 4, 4))
        screws = np.empty((n, n_r, 6))
        tools = np.empty((n_r, 4, 4))
        self._lib.forward(n_r, n, basis, s0, tool0, q, prefix, screws, tools)
        return tools, screws.transpose(1, 2, 0), prefix


def kinematics_kernels(choice: _kernels.Choice) -> KinematicsKernels:
    """The implementation of a resolved choice (:func:`kdqp.kernels.resolve`)."""
    lib = _kernels.kinematics_extension(choice)
    return NumpyKinematics() if lib is None else NativeKinematics(lib)


class RobotGroup:
    """Batched kinematics of several robots (one pass for all of them).

    Robots with fewer joints are padded with identity joints, so every numpy call works on
    all robots at once; results are identical to :meth:`Robot.kinematics_with_bodies`.

    Args:
        robots: The robots; their joint values are concatenated in this order.
        kernels: ``"numpy"`` or ``"native"`` (README, "What runs in C"); default: the
            process-wide choice of :mod:`kdqp.kernels`, resolved here once.
    """

    def __init__(self, robots: Sequence[Robot], kernels: str | None = None) -> None:
        self.robots = list(robots)
        self.dofs = [r.dof for r in self.robots]
        self.n_max = max(self.dofs) if self.dofs else 0
        n_r, n = len(self.robots), self.n_max
        # Joint axis first: every per-joint slice is a contiguous R×… block.
        # Padding joints have a zero basis but for the identity block: A = I.
        basis = rodrigues_basis(np.zeros((n, n_r, 3, 3)), np.zeros((n, n_r, 3, 3)),
                                np.zeros((n, n_r, 3)), np.zeros((n, n_r, 3)))
        s0 = np.zeros((n, n_r, 6))
        for i, r in enumerate(self.robots):
            basis[:r.dof, i] = r._basis
            s0[:r.dof, i] = r.screws_at_zero.T
        self._basis = np.ascontiguousarray(basis)
        self._s0 = np.ascontiguousarray(s0)
        self._tool0 = np.ascontiguousarray(np.stack([r.tool_at_zero_in_world
                                                     for r in self.robots]))
        starts = np.cumsum([0, *self.dofs])
        self.slices = [slice(int(a), int(b)) for a, b in itertools.pairwise(starts)]
        #: ``(lower, upper, max_velocity)`` of all joints, concatenated.
        self.limits = (np.concatenate([r.lower for r in self.robots]),
                       np.concatenate([r.upper for r in self.robots]),
                       np.concatenate([r.max_velocity for r in self.robots]))
        # Scatter index from the concatenated q into the padded n×R grid.
        self._flat = np.concatenate([np.arange(d) * n_r + i for i, d in enumerate(self.dofs)])
        self._equal = len(set(self.dofs)) <= 1
        #: The resolved kernels choice, ``"numpy"`` or ``"native"``.
        self.kernels = _kernels.resolve(kernels)
        self._kernels = kinematics_kernels(self.kernels)

    def kinematics(self, q: Array) -> tuple[Array, list[Array], list[Array]]:
        """Tool poses, current screws and body displacements of every robot.

        Args:
            q: Joint values of all robots, concatenated (Σ n_i,).

        Returns:
            ``(tools_in_world, screws_in_world, body_displacements)`` as in
            :meth:`Robot.kinematics_with_bodies`: an R×4×4 array of tool poses, and per
            robot its 6×n_i screws and (n_i+1)×4×4 body displacements (views of padded
            arrays: the screws of robot ``i`` are ``padded[i, :, :n_i]``).
        """
        n, n_r = self.n_max, len(self.robots)
        if q.shape != self._flat.shape:
            raise ValueError(f"expected {self._flat.size} joint values, got {q.size}")
        if self._equal:
            qq = np.ascontiguousarray(q.reshape(n_r, n).T)
        else:
            flat = np.zeros(n * n_r)
            flat[self._flat] = q
            qq = flat.reshape(n, n_r)
        return self._split(*self._kernels.forward(self._basis, self._s0, self._tool0, qq))

    def unpack(self, tools: Array, screws: Array, prefix: Array
               ) -> tuple[Array, list[Array], list[Array]]:
        """:meth:`kinematics`' result from the C kernels' buffers (joint axis first).

        Args:
            tools: R×4×4 tool poses. screws: n_max×R×6 screws. prefix: (n_max+1)×R×4×4.
        """
        return self._split(tools, screws.transpose(1, 2, 0), prefix)

    def _split(self, tools: Array, screws: Array, prefix: Array
               ) -> tuple[Array, list[Array], list[Array]]:
        """Per-robot views of padded screws (R×6×n_max) and bodies ((n_max+1)×R×4×4)."""
        return tools, [screws[i, :, :d] for i, d in enumerate(self.dofs)], \
            [prefix[: d + 1, i] for i, d in enumerate(self.dofs)]

    # The arrays the compiled step (kdqp.tick) copies: padded Rodrigues bases (n×R×4×3×4
    # as 48 numbers per joint), screws at q = 0 (n×R×6), tools at q = 0 (R×4×4), and the
    # index of each concatenated joint in the padded n×R grid.
    @property
    def basis(self) -> Array:
        """Padded Rodrigues bases, joint axis first (n_max×R×…; C-contiguous)."""
        return self._basis

    @property
    def screws_at_zero(self) -> Array:
        """Padded screws at q = 0, joint axis first (n_max×R×6; world frame)."""
        return self._s0

    @property
    def tools_at_zero(self) -> Array:
        """Tool poses at q = 0 (R×4×4, world frame)."""
        return self._tool0

    @property
    def flat_index(self) -> Array:
        """Index of each concatenated joint in the padded n_max×R grid (int64)."""
        return self._flat
