"""Assur virtual chains: serial chains of virtual joints that close an open chain.

A virtual chain runs from a *tail* body (the ground, or a tool) to a *head* body (the
object, or a tool) and has as many joints as the screw system's order λ: six in space,
three in the plane. Every chain is a position sub-chain followed by an orientation joint
at the held point:

========  ======================  =================================================
type      position sub-chain      coordinates of the held point in the tail frame
========  ======================  =================================================
3P3R      ``Px Py Pz``            Cartesian ``x, y, z``; then ``Rx Ry Rz``
PPPS      ``Px Py Pz``            Cartesian; then spherical ``Sx Sy Sz``
RPPS      ``R Pr Pz``             cylindrical: azimuth about z, radius, height
RRPS      ``Ra Re Pr``            spherical: azimuth, elevation, radius
PPR       ``Px Py``               planar Cartesian; then ``Rz``
RPR       ``R Pr``                planar polar: azimuth, radius; then ``Rz``
========  ======================  =================================================

Revolute joints of the position sub-chain turn everything after them (their axes pass
through the tail origin). The orientation joint (the paper's Table 2 ``Rx Ry Rz``, or a
spherical joint swapped for three orthogonal revolutes) is represented by revolutes about
the axes of the **held frame** through its origin, so ``3P3R`` and ``PPPS`` have the same
screws and differ in joint names only.

Each joint is *prescribed* (its value follows the task) or *free* (solved for; e.g. a
free ``Rz`` lets a welding tool turn about its own axis). The desired end pose, given the
task pose ``X`` of the head in the tail frame and the free values, is::

    position  p = position(c)          c: coordinates of X, free ones replaced
    rotation  R = R_W(c) R_W(c_X)ᵀ R_X · Π_free exp(ê_k δ_k)

where ``R_W`` is the rotation made by the revolute joints of the position sub-chain.
With no free joint the end pose is ``X`` exactly.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from kdqp.se3 import PLANAR_ROWS, Array, adjoint

_E = np.eye(3)


def principal_rotation(axis: int, angle: float) -> Array:
    """Rotation by ``angle`` [rad] about the frame's axis ``axis`` (0: x, 1: y, 2: z), 3×3.

    The same matrix as :func:`kdqp.se3.rotation_about` for a unit axis (to rounding),
    without its general Rodrigues products (the chains call it at every step).
    """
    c, s = math.cos(angle), math.sin(angle)
    if axis == 0:
        return np.array([[1.0, 0.0, 0.0], [0.0, c, -s], [0.0, s, c]])
    if axis == 1:
        return np.array([[c, 0.0, s], [0.0, 1.0, 0.0], [-s, 0.0, c]])
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


def _cross(a: Array, b: Array) -> tuple[float, float, float]:
    """``a × b`` of two 3-vectors (scalar arithmetic: ``np.cross`` costs ≈10 µs here)."""
    a0, a1, a2 = float(a[0]), float(a[1]), float(a[2])
    b0, b1, b2 = float(b[0]), float(b[1]), float(b[2])
    return a1 * b2 - a2 * b1, a2 * b0 - a0 * b2, a0 * b1 - a1 * b0


@dataclass(frozen=True)
class ChainKind:
    """Static description of an Assur chain type."""

    name: str
    joints: tuple[str, ...]
    position: str  # "PPP", "RPP", "RRP", "PP", "RP"
    planar: bool


CHAIN_KINDS: dict[str, ChainKind] = {
    "3P3R": ChainKind("3P3R", ("Px", "Py", "Pz", "Rx", "Ry", "Rz"), "PPP", False),
    "PPPS": ChainKind("PPPS", ("Px", "Py", "Pz", "Sx", "Sy", "Sz"), "PPP", False),
    "RPPS": ChainKind("RPPS", ("R", "Pr", "Pz", "Sx", "Sy", "Sz"), "RPP", False),
    "RRPS": ChainKind("RRPS", ("Ra", "Re", "Pr", "Sx", "Sy", "Sz"), "RRP", False),
    "PPR": ChainKind("PPR", ("Px", "Py", "Rz"), "PP", True),
    "RPR": ChainKind("RPR", ("R", "Pr", "Rz"), "RP", True),
}

#: Below this radius [m] the polar/cylindrical/spherical coordinates are singular.
MIN_RADIUS = 1e-6


class VirtualChain:
    """An Assur virtual chain of a given type with a set of free joints.

    Args:
        kind: Chain type name (a key of :data:`CHAIN_KINDS`).
        free: Names of the free joints.

    Raises:
        ValueError: unknown type or joint name.
    """

    def __init__(self, kind: str, free: tuple[str, ...] | list[str] = ()) -> None:
        if kind not in CHAIN_KINDS:
            raise ValueError(f"unknown virtual chain type {kind!r}; one of {sorted(CHAIN_KINDS)}")
        self.kind = CHAIN_KINDS[kind]
        names = self.kind.joints
        for name in free:
            if name not in names:
                raise ValueError(f"{kind} has no joint {name!r}; its joints are {list(names)}")
        self.free_mask = np.array([n in free for n in names])
        npos = len(self.kind.position)
        self.n_position = npos
        self._free_pos = self.free_mask[:npos]
        self._free_rot = self.free_mask[npos:]
        self._rot_axes = [2] if self.kind.planar else [0, 1, 2]
        # Plain flags and counts (the chains are evaluated at every step).
        self._any_free = bool(self.free_mask.any())
        self._any_free_pos = bool(self._free_pos.any())
        self._n_free_rot = int(self._free_rot.sum())
        self._free_count = int(self.free_mask.sum())

    @property
    def dof(self) -> int:
        """Number of virtual joints λ (6 spatial, 3 planar)."""
        return len(self.kind.joints)

    @property
    def n_free(self) -> int:
        """Number of free joints."""
        return self._free_count

    # -- coordinates -------------------------------------------------------------------
    def coordinates(self, point: Array) -> Array:
        """Position coordinates of a point in the tail frame (n_position,)."""
        x, y, z = point
        kind = self.kind.position
        if kind == "PPP":
            return np.array([x, y, z])
        if kind == "PP":
            return np.array([x, y])
        r = math.hypot(x, y)
        if r < MIN_RADIUS:  # the azimuth of a point on the chain's z axis is undefined
            raise ValueError(f"{self.kind.name} is singular on the chain's z axis "
                             f"(radius {r:.3g} m)")
        phi = math.atan2(y, x)
        if kind == "RPP":
            return np.array([phi, r, z])
        if kind == "RP":
            return np.array([phi, r])
        return np.array([phi, math.atan2(z, r), math.sqrt(x * x + y * y + z * z)])

    def _position(self, c: Array, z: float) -> Array:
        kind = self.kind.position
        if kind == "PPP":
            return np.array(c, dtype=float)
        if kind == "PP":
            return np.array([c[0], c[1], z])
        if kind == "RPP":
            return np.array([c[1] * math.cos(c[0]), c[1] * math.sin(c[0]), c[2]])
        if kind == "RP":
            return np.array([c[1] * math.cos(c[0]), c[1] * math.sin(c[0]), z])
        phi, psi, rho = c
        return rho * np.array([math.cos(psi) * math.cos(phi), math.cos(psi) * math.sin(phi),
                               math.sin(psi)])

    def _wrist(self, c: Array) -> Array:
        kind = self.kind.position
        if kind in ("PPP", "PP"):
            return _E
        rz = principal_rotation(2, float(c[0]))
        if kind == "RRP":  # elevation: a turn about −y
            return rz @ principal_rotation(1, -float(c[1]))
        return rz

    # -- free state --------------------------------------------------------------------
    def initial_free(self, task_in_tail: Array) -> Array:
        """Initial values of the free joints: those of the task pose (n_free,)."""
        c = self.coordinates(task_in_tail[:3, 3])
        out = np.concatenate([c, np.zeros(len(self._rot_axes))])
        return out[self.free_mask]

    def end_pose(self, task_in_tail: Array, free: Array) -> Array:
        """Desired pose of the chain end in the tail frame (4×4).

        Args:
            task_in_tail: Task pose ``X`` of the head in the tail frame (4×4).
            free: Values of the free joints (n_free,), chain order.
        """
        if not self._any_free:
            return task_in_tail
        c_task = self.coordinates(task_in_tail[:3, 3])
        values = np.concatenate([c_task, np.zeros(len(self._rot_axes))])
        values[self.free_mask] = free
        c = values[: self.n_position]
        out = np.eye(4)
        rot = task_in_tail[:3, :3]
        if self._any_free_pos and self.kind.position not in ("PPP", "PP"):
            rot = self._wrist(c) @ self._wrist(c_task).T @ rot
        for k, axis in enumerate(self._rot_axes):
            if self._free_rot[k]:
                rot = rot @ principal_rotation(axis, float(values[self.n_position + k]))
        out[:3, :3] = rot
        out[:3, 3] = self._position(c, float(task_in_tail[2, 3]))
        return out

    def columns(self, end_in_tail: Array, free: Array | None = None) -> Array:
        """Current screws of the chain joints in the tail frame, 6×λ ``[ω; v_O]``.

        Args:
            end_in_tail: Current end pose in the tail frame (from :meth:`end_pose`).
            free: Free joint values (n_free,); they place the free orientation axes.
        """
        p = end_in_tail[:3, 3]
        cols = np.zeros((6, self.dof))
        kind = self.kind.position
        c = self.coordinates(p)
        z = np.array([0.0, 0.0, 1.0])
        if kind in ("PPP", "PP"):
            for k in range(self.n_position):
                cols[3 + k, k] = 1.0
        elif kind in ("RPP", "RP"):
            phi = c[0]
            cols[:3, 0] = z
            cols[3:, 1] = (math.cos(phi), math.sin(phi), 0.0)
            if kind == "RPP":
                cols[3:, 2] = z
        else:
            phi, psi = c[0], c[1]
            cols[:3, 0] = z
            cols[:3, 1] = (math.sin(phi), -math.cos(phi), 0.0)
            cols[3:, 2] = (math.cos(psi) * math.cos(phi), math.cos(psi) * math.sin(phi),
                           math.sin(psi))
        # Orientation joints: held-frame axes, undoing the free rotations after each.
        rot = end_in_tail[:3, :3].copy()
        values = np.zeros(len(self._rot_axes))
        if free is not None and self._n_free_rot:
            values[self._free_rot] = np.asarray(free)[self._free_count - self._n_free_rot:]
        for k in reversed(range(len(self._rot_axes))):
            if values[k] != 0.0:
                rot = rot @ principal_rotation(self._rot_axes[k], -float(values[k]))
        for k, axis in enumerate(self._rot_axes):
            a = rot[:, axis]
            j = self.n_position + k
            cols[:3, j] = a
            cols[3:, j] = _cross(p, a)
            if values[k] != 0.0:
                rot = rot @ principal_rotation(axis, float(values[k]))
        return cols

    def speeds(self, end_in_tail: Array, twist_in_tail: Array, free: Array | None = None) -> Array:
        """Joint speeds of the chain producing a twist of its end (λ,).

        Args:
            end_in_tail: Current end pose (4×4).
            twist_in_tail: Twist of the end relative to the tail, ``[ω; v_O]`` in the
                tail frame (6,), or planar (3,) for planar chains.
            free: Free joint values.
        """
        cols = self.columns(end_in_tail, free)
        if self.kind.planar:
            cols = cols[list(PLANAR_ROWS)]
            twist = np.asarray(twist_in_tail)
            if twist.size == 6:
                twist = twist[list(PLANAR_ROWS)]
        else:
            twist = np.asarray(twist_in_tail)
        return np.asarray(np.linalg.solve(cols, twist), dtype=float)

    def columns_in_world(self, tail_in_world: Array, end_in_tail: Array,
                         free: Array | None = None) -> Array:
        """Current screws in the world frame, 6×λ."""
        return adjoint(tail_in_world) @ self.columns(end_in_tail, free)
