"""Rigid motions and screws: the conventions of kdqp live here.

Conventions (each pinned by a test in ``tests/test_se3.py``):

* **Units** are SI: metres [m], radians [rad], seconds [s].
* **Poses** are 4×4 homogeneous matrices ``a_in_b`` mapping coordinates in frame ``a``
  to frame ``b`` (``p_b = a_in_b @ p_a``).
* **Twists and screws** are 6-vectors ordered as in the seed paper, ``[ω; v_O]``: the
  angular velocity first, then the linear velocity of the point of the body that is
  momentarily at the origin of the frame the twist is expressed in (for world twists,
  the world origin). A body point ``p`` then moves at ``v_O + ω × p``.
* **Planar** systems (λ = 3) use ``[ω_z; v_x; v_y]``, the rows :data:`PLANAR_ROWS` of
  the spatial twist.
* **Quaternions** are ``[x, y, z, w]`` (scalar last), unit norm.

A unit joint screw is ``[s; s_o × s + h s]`` (the paper's eq. 2) for a revolute
(``h = 0``) or helical joint of pitch ``h`` [m/rad], and ``[0; s]`` for a prismatic joint
(eq. 5). Its displacement by ``θ`` is :func:`screw_displacement` (the paper's Rodrigues
matrix, eq. 18).
"""

from __future__ import annotations

import math
from typing import Any

import numpy as np
from numpy.typing import ArrayLike, NDArray

Array = NDArray[np.float64]

#: Rows of a spatial twist ``[ω; v_O]`` that form the planar twist ``[ω_z; v_x; v_y]``.
PLANAR_ROWS: tuple[int, int, int] = (2, 3, 4)


def skew(vector: ArrayLike) -> Array:
    """Cross-product matrix: ``skew(a) @ b == a × b``.

    Args:
        vector: 3-vector.

    Returns:
        3×3 skew-symmetric matrix.
    """
    x, y, z = np.asarray(vector, dtype=float)
    return np.array([[0.0, -z, y], [z, 0.0, -x], [-y, x, 0.0]])


#: Levi-Civita symbol: ``einsum("ijk,j,k->i", LEVI_CIVITA, a, b) == a × b``.
LEVI_CIVITA = np.zeros((3, 3, 3))
LEVI_CIVITA[0, 1, 2] = LEVI_CIVITA[1, 2, 0] = LEVI_CIVITA[2, 0, 1] = 1.0
LEVI_CIVITA[0, 2, 1] = LEVI_CIVITA[2, 1, 0] = LEVI_CIVITA[1, 0, 2] = -1.0


#: Structure constants of se(3) in ``[ω; v_O]`` order:
#: ``einsum("ijk,j,k->i", LIE_BRACKET, a, b) == bracket(a, b)``.
LIE_BRACKET = np.zeros((6, 6, 6))
LIE_BRACKET[:3, :3, :3] = LEVI_CIVITA  # ω_a × ω_b
LIE_BRACKET[3:, :3, 3:] = LEVI_CIVITA  # ω_a × v_b
LIE_BRACKET[3:, 3:, :3] = -LEVI_CIVITA.transpose(0, 2, 1)  # − ω_b × v_a


def cross_columns(a: Array, b: Array) -> Array:
    """Column-wise cross products of two 3×n arrays (faster than ``np.cross`` for small n)."""
    return np.einsum("ijk,j...,k...->i...", LEVI_CIVITA, a, b)


def revolute_screw(axis: ArrayLike, point: ArrayLike, pitch: float = 0.0) -> Array:
    """Unit screw of a revolute (``pitch = 0``) or helical joint, eq. 2 of the paper.

    Args:
        axis: Direction ``s`` of the joint axis (3,), normalised here.
        point: Any point ``s_o`` on the axis (3,) [m].
        pitch: Screw pitch ``h`` [m/rad].

    Returns:
        Screw ``[s; s_o × s + h s]`` (6,).
    """
    s = _unit(axis)
    s_o = np.asarray(point, dtype=float)
    return np.concatenate([s, np.cross(s_o, s) + pitch * s])


def prismatic_screw(axis: ArrayLike) -> Array:
    """Unit screw of a prismatic joint, eq. 5 of the paper: ``[0; s]`` (6,)."""
    return np.concatenate([np.zeros(3), _unit(axis)])


def rotation_about(axis: ArrayLike, angle: float) -> Array:
    """Rodrigues rotation matrix about a unit axis.

    Args:
        axis: Rotation axis (3,), normalised here.
        angle: Rotation angle [rad], right-handed about ``axis``.

    Returns:
        3×3 rotation matrix.
    """
    k = skew(_unit(axis))
    return np.eye(3) + math.sin(angle) * k + (1.0 - math.cos(angle)) * (k @ k)


def exp6(twist: ArrayLike) -> Array:
    """Exponential map of a twist ``[ω; v_O]`` (any magnitude) to a pose.

    ``exp6(ξ θ)`` with a unit joint screw ``ξ`` is the screw displacement of the joint
    by ``θ`` (eq. 18 of the paper).

    Args:
        twist: Twist times time, ``[ω; v_O]`` (6,), in [rad] and [m].

    Returns:
        4×4 pose: the displacement, expressed in the frame of the twist.
    """
    xi = np.asarray(twist, dtype=float)
    w, v = xi[:3], xi[3:]
    theta = math.sqrt(float(w @ w))
    out = np.eye(4)
    k = skew(w)
    k2 = k @ k
    if theta < 1e-6:
        # Taylor series, accurate to O(θ⁴).
        a = 1.0 - theta**2 / 6.0
        b = 0.5 - theta**2 / 24.0
        c = 1.0 / 6.0 - theta**2 / 120.0
    else:
        a = math.sin(theta) / theta
        # (1 − cos θ)/θ² written without cancellation (1 − cos θ loses digits at small θ).
        half = math.sin(0.5 * theta) / theta
        b = 2.0 * half * half
        c = (theta - math.sin(theta)) / theta**3
    out[:3, :3] = np.eye(3) + a * k + b * k2
    out[:3, 3] = (np.eye(3) + b * k + c * k2) @ v
    return out


def screw_displacement(screw: ArrayLike, theta: float) -> Array:
    """Displacement of a unit joint screw by a joint value (the paper's eq. 18).

    Args:
        screw: Unit screw ``[s; s_o × s + h s]`` or ``[0; s]`` (6,).
        theta: Joint value [rad] (revolute, helical) or [m] (prismatic).

    Returns:
        4×4 pose of the moved body relative to its reference placement, in the frame
        the screw is expressed in.
    """
    return exp6(np.asarray(screw, dtype=float) * theta)


def log_so3(rotation: ArrayLike) -> Array:
    """Rotation vector ``θ k`` of a rotation matrix, finite and accurate at every angle.

    Args:
        rotation: 3×3 rotation matrix.

    Returns:
        Rotation vector (3,) [rad], with ``θ ∈ [0, π]``.
    """
    r = np.asarray(rotation, dtype=float)
    cos_theta = min(1.0, max(-1.0, 0.5 * (float(np.trace(r)) - 1.0)))
    vee = 0.5 * np.array([r[2, 1] - r[1, 2], r[0, 2] - r[2, 0], r[1, 0] - r[0, 1]])
    sin_theta = math.sqrt(float(vee @ vee))
    theta = math.atan2(sin_theta, cos_theta)
    if cos_theta > -0.99:
        # Well conditioned: θ/sinθ is bounded (series near zero).
        scale = 1.0 + theta**2 / 6.0 if theta < 1e-6 else theta / sin_theta
        return scale * vee
    # Near π the antisymmetric part vanishes: read the axis off the symmetric part.
    b = 0.5 * (r + r.T) - cos_theta * np.eye(3)  # = (1 - cosθ) k kᵀ
    i = int(np.argmax(np.diag(b)))
    k = b[:, i] / math.sqrt(max(b[i, i], 1e-300))
    k /= np.linalg.norm(k)
    if float(k @ vee) < 0.0:
        k = -k
    return theta * k


def log6(pose: ArrayLike) -> Array:
    """Logarithm of a pose: the twist ``ξ`` with ``exp6(ξ) == pose``.

    Args:
        pose: 4×4 pose (or its top 3×4 block).

    Returns:
        Twist ``[ω; v_O]`` (6,) in [rad] and [m], with ``‖ω‖ ≤ π``.
    """
    t = np.asarray(pose, dtype=float)
    (r00, r01, r02, p0), (r10, r11, r12, p1), (r20, r21, r22, p2) = t[:3].tolist()
    cos_theta = 0.5 * (r00 + r11 + r22 - 1.0)
    if cos_theta > -0.99:
        # Scalar fast path (the common case; small poses on the planner's hot path).
        cos_theta = min(1.0, cos_theta)
        x, y, z = 0.5 * (r21 - r12), 0.5 * (r02 - r20), 0.5 * (r10 - r01)
        sin_theta = math.sqrt(x * x + y * y + z * z)
        theta = math.atan2(sin_theta, cos_theta)
        if theta < 1e-6:
            scale = 1.0 + theta * theta / 6.0
            c = 1.0 / 12.0 + theta * theta / 720.0
        else:
            scale = theta / sin_theta
            half = 0.5 * theta
            c = (1.0 - half * math.cos(half) / math.sin(half)) / (theta * theta)
        x, y, z = scale * x, scale * y, scale * z
        # V⁻¹ p = p − ½ w × p + c w × (w × p)
        cx, cy, cz = y * p2 - z * p1, z * p0 - x * p2, x * p1 - y * p0
        dx, dy, dz = y * cz - z * cy, z * cx - x * cz, x * cy - y * cx
        return np.array([x, y, z, p0 - 0.5 * cx + c * dx, p1 - 0.5 * cy + c * dy,
                         p2 - 0.5 * cz + c * dz])
    w = log_so3(t[:3, :3])
    theta = math.sqrt(float(w @ w))
    k = skew(w)
    if theta < 1e-6:
        c = 1.0 / 12.0 + theta**2 / 720.0
    else:
        half = 0.5 * theta
        c = (1.0 - half * math.cos(half) / math.sin(half)) / theta**2
    v_inv = np.eye(3) - 0.5 * k + c * (k @ k)
    return np.concatenate([w, v_inv @ t[:3, 3]])


def inverse(pose: ArrayLike) -> Array:
    """Inverse of a pose, 4×4 or a stack K×4×4 (exact: uses the transposed rotation)."""
    t = np.asarray(pose, dtype=float)
    if t.ndim == 2:
        out = np.eye(4)
        out[:3, :3] = t[:3, :3].T
        out[:3, 3] = -(t[:3, :3].T @ t[:3, 3])
        return out
    out = np.zeros_like(t)
    rt = np.swapaxes(t[..., :3, :3], -1, -2)
    out[..., :3, :3] = rt
    out[..., :3, 3] = -np.einsum("...ij,...j->...i", rt, t[..., :3, 3])
    out[..., 3, 3] = 1.0
    return out


def adjoint(pose: ArrayLike) -> Array:
    """Adjoint of a pose, mapping twists ``[ω; v_O]`` from frame ``a`` to frame ``b``.

    Args:
        pose: ``a_in_b``, 4×4.

    Returns:
        6×6 matrix ``[[R, 0], [p̂ R, R]]`` with ``twist_in_b = adjoint(a_in_b) @ twist_in_a``.
    """
    t = np.asarray(pose, dtype=float)
    r, p = t[:3, :3], t[:3, 3]
    out = np.zeros((6, 6))
    out[:3, :3] = r
    out[3:, 3:] = r
    out[3:, :3] = skew(p) @ r
    return out


def ad(twist: ArrayLike) -> Array:
    """Lie-algebra adjoint: ``ad(a) @ b`` is the Lie bracket ``[a, b]`` of two twists.

    Args:
        twist: ``[ω; v_O]`` (6,).

    Returns:
        6×6 matrix ``[[ω̂, 0], [v̂, ω̂]]``.
    """
    xi = np.asarray(twist, dtype=float)
    out = np.zeros((6, 6))
    wk = skew(xi[:3])
    out[:3, :3] = wk
    out[3:, 3:] = wk
    out[3:, :3] = skew(xi[3:])
    return out


def bracket(a: ArrayLike, b: ArrayLike) -> Array:
    """Lie bracket of twists ``[ω; v_O]``: ``[ω_a × ω_b; ω_a × v_b − ω_b × v_a]``.

    For the current screws ``$_i, $_j`` of a serial chain, ``∂$_j/∂q_i = [$_i, $_j]``
    when ``i < j`` (and zero otherwise).
    """
    wx, wy, wz, vx, vy, vz = np.asarray(a, dtype=float).tolist()
    ox, oy, oz, ux, uy, uz = np.asarray(b, dtype=float).tolist()
    return np.array([wy * oz - wz * oy, wz * ox - wx * oz, wx * oy - wy * ox,
                     (wy * uz - wz * uy) - (oy * vz - oz * vy),
                     (wz * ux - wx * uz) - (oz * vx - ox * vz),
                     (wx * uy - wy * ux) - (ox * vy - oy * vx)])


def pose_error(desired_in_world: ArrayLike, actual_in_world: ArrayLike) -> Array:
    """World twist that carries an actual pose onto a desired one.

    Args:
        desired_in_world: 4×4 desired pose.
        actual_in_world: 4×4 actual pose.

    Returns:
        ``ε = log6(desired · actual⁻¹)`` (6,), ``[ω; v_O]`` in the world frame, so that
        ``exp6(ε) @ actual == desired``.
    """
    return log6(np.asarray(desired_in_world) @ inverse(actual_in_world))


def pose_distance(a_in_world: ArrayLike, b_in_world: ArrayLike) -> tuple[float, float]:
    """Distance between two poses: origin distance [m] and rotation angle [rad]."""
    a = np.asarray(a_in_world, dtype=float)
    b = np.asarray(b_in_world, dtype=float)
    position = float(np.linalg.norm(a[:3, 3] - b[:3, 3]))
    return position, rotation_angle(a[:3, :3].T @ b[:3, :3])


def rotation_angle(rotation: ArrayLike) -> Any:
    """Angle [rad] of a rotation matrix (3×3: a float) or a stack (…×3×3: an array).

    Accurate near 0 and π: ``atan2(‖vee(R − Rᵀ)‖/2, (tr R − 1)/2)``.
    """
    r = np.asarray(rotation, dtype=float)
    vee = 0.5 * np.stack([r[..., 2, 1] - r[..., 1, 2], r[..., 0, 2] - r[..., 2, 0],
                          r[..., 1, 0] - r[..., 0, 1]], axis=-1)
    trace = r[..., 0, 0] + r[..., 1, 1] + r[..., 2, 2]
    angle = np.arctan2(np.linalg.norm(vee, axis=-1), 0.5 * (trace - 1.0))
    return float(angle) if r.ndim == 2 else angle


def pose_gaps(planar: bool, desired: Array, actual: Array) -> tuple[Array, Array]:
    """Position [m] and rotation [rad] gaps between poses (…×4×4 stacks each).

    Planar (``planar=True``): in-plane components only (``x, y`` and the turn about
    ``z``); out-of-plane components are not constrained there.

    Returns:
        ``(distance, angle)``, arrays of the stacks' leading shape.
    """
    rel = np.swapaxes(desired[..., :3, :3], -1, -2) @ actual[..., :3, :3]
    if planar:
        return (np.linalg.norm(desired[..., :2, 3] - actual[..., :2, 3], axis=-1),
                np.abs(np.arctan2(rel[..., 1, 0], rel[..., 0, 0])))
    return (np.linalg.norm(desired[..., :3, 3] - actual[..., :3, 3], axis=-1),
            np.asarray(rotation_angle(rel)))


def quat_to_matrix(quat_xyzw: ArrayLike) -> Array:
    """Rotation matrix of a unit quaternion ``[x, y, z, w]`` (normalised here)."""
    x, y, z, w = np.asarray(quat_xyzw, dtype=float) / np.linalg.norm(quat_xyzw)
    return np.array(
        [
            [1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
            [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
            [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)],
        ]
    )


def matrix_to_quat(rotation: ArrayLike) -> Array:
    """Unit quaternion ``[x, y, z, w]`` of a rotation matrix, with ``w ≥ 0``."""
    r = np.asarray(rotation, dtype=float)
    tr = float(np.trace(r))
    if tr > 0.0:
        s = 2.0 * math.sqrt(tr + 1.0)
        q = [(r[2, 1] - r[1, 2]) / s, (r[0, 2] - r[2, 0]) / s, (r[1, 0] - r[0, 1]) / s, 0.25 * s]
    else:
        i = int(np.argmax(np.diag(r)))
        j, k = (i + 1) % 3, (i + 2) % 3
        s = 2.0 * math.sqrt(max(1.0 + r[i, i] - r[j, j] - r[k, k], 1e-300))
        q = [0.0, 0.0, 0.0, (r[k, j] - r[j, k]) / s]
        q[i] = 0.25 * s
        q[j] = (r[j, i] + r[i, j]) / s
        q[k] = (r[k, i] + r[i, k]) / s
    out = np.array(q)
    out /= np.linalg.norm(out)
    return -out if out[3] < 0.0 else out


def pose_from(position: ArrayLike, quat_xyzw: ArrayLike) -> Array:
    """4×4 pose from a position [m] (3,) and a quaternion ``[x, y, z, w]`` (4,)."""
    out = np.eye(4)
    out[:3, :3] = quat_to_matrix(quat_xyzw)
    out[:3, 3] = np.asarray(position, dtype=float)
    return out


def _unit(vector: ArrayLike) -> Array:
    v = np.asarray(vector, dtype=float)
    norm = float(np.linalg.norm(v))
    if not norm > 0.0:
        raise ValueError("zero-length axis")
    return v / norm
