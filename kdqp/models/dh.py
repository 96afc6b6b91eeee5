"""Denavit–Hartenberg import: standard and modified DH tables to the paper's joint screws.

Both conventions build the frame of link ``i`` from that of link ``i − 1``:

* **standard** (Denavit–Hartenberg 1955, as in Spong or Siciliano): row ``i`` holds
  ``(a_i, α_i, d_i, θ_i)`` and ``T_i = Rz(θ_i) Tz(d_i) Tx(a_i) Rx(α_i)``; joint ``i``
  moves about / along the ``z`` axis of frame ``i − 1``;
* **modified** (Craig 1986, used by Franka Emika): row ``i`` holds
  ``(a_{i−1}, α_{i−1}, d_i, θ_i)`` and ``T_i = Rx(α_{i−1}) Tx(a_{i−1}) Rz(θ_i) Tz(d_i)``;
  joint ``i`` moves about / along the ``z`` axis of frame ``i``.

The joint value ``q_i`` is ``θ_i − θ_offset`` (revolute) or ``d_i − d_offset``
(prismatic), so ``q = 0`` is the configuration with the tabulated offsets. At ``q = 0``
the frames are composed once; each joint's axis ``s`` (the relevant ``z`` axis) and
point ``s_o`` (that frame's origin) in the base frame, and the tool frame, make the
:class:`~kdqp.schemas.RobotSpec` (the paper's Table 1 form). Lengths in [m], angles in
[rad].
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from typing import Any, Literal, cast

import numpy as np

from kdqp.errors import RequestError
from kdqp.schemas import JointSpec, LinkShape, Pose, RobotSpec
from kdqp.se3 import Array

Convention = Literal["standard", "modified"]


@dataclass(frozen=True)
class DHRow:
    """One row of a DH table (see the module docstring for the two conventions).

    Attributes:
        a: Link length [m] (``a_i`` standard, ``a_{i−1}`` modified).
        alpha: Link twist [rad] (``α_i`` standard, ``α_{i−1}`` modified).
        d: Link offset [m] at ``q = 0``.
        theta: Joint angle offset [rad] at ``q = 0``.
        type: ``"revolute"`` (θ varies) or ``"prismatic"`` (d varies).
        lower: Lower position limit [rad] or [m], or ``None``.
        upper: Upper position limit [rad] or [m], or ``None``.
        max_velocity: Speed limit [rad/s] or [m/s], or ``None``.
        name: Joint name.
    """

    a: float
    alpha: float
    d: float
    theta: float = 0.0
    type: Literal["revolute", "prismatic"] = "revolute"
    lower: float | None = None
    upper: float | None = None
    max_velocity: float | None = None
    name: str = ""


def _rot_x(angle: float) -> Array:
    c, s = math.cos(angle), math.sin(angle)
    out = np.eye(4)
    out[1:3, 1:3] = [[c, -s], [s, c]]
    return out


def _rot_z(angle: float) -> Array:
    c, s = math.cos(angle), math.sin(angle)
    out = np.eye(4)
    out[0:2, 0:2] = [[c, -s], [s, c]]
    return out


def _trans(x: float = 0.0, z: float = 0.0) -> Array:
    out = np.eye(4)
    out[0, 3], out[2, 3] = x, z
    return out


def dh_transform(row: DHRow, q: float = 0.0, convention: Convention = "standard") -> Array:
    """Frame of link ``i`` in frame ``i − 1`` for joint value ``q`` (4×4).

    Args:
        row: The DH row of joint ``i``.
        q: Joint value [rad] or [m], added to ``theta`` (revolute) or ``d`` (prismatic).
        convention: ``"standard"`` or ``"modified"``.
    """
    theta = row.theta + (q if row.type == "revolute" else 0.0)
    d = row.d + (q if row.type == "prismatic" else 0.0)
    if convention == "standard":
        return _rot_z(theta) @ _trans(z=d) @ _trans(x=row.a) @ _rot_x(row.alpha)
    if convention == "modified":
        return _rot_x(row.alpha) @ _trans(x=row.a) @ _rot_z(theta) @ _trans(z=d)
    raise RequestError("convention", f"unknown DH convention {convention!r}; use 'standard' "
                       "or 'modified'")


def dh_forward(rows: Sequence[DHRow], q: Sequence[float] | Array,
               convention: Convention = "standard") -> Array:
    """Frame of the last link in the base frame by chaining the DH transforms (4×4)."""
    out = np.eye(4)
    for row, value in zip(rows, q, strict=True):
        out = out @ dh_transform(row, float(value), convention)
    return out


def dh_frames(rows: Sequence[DHRow], convention: Convention = "standard") -> list[Array]:
    """Frames ``0..n`` of the links at ``q = 0`` in the base frame (n+1 4×4 matrices)."""
    frames = [np.eye(4)]
    for row in rows:
        frames.append(frames[-1] @ dh_transform(row, 0.0, convention))
    return frames


def _row(value: DHRow | Mapping[str, Any] | Sequence[Any], i: int) -> DHRow:
    if isinstance(value, DHRow):
        return value
    try:
        if isinstance(value, Mapping):
            return DHRow(**value)
        return DHRow(*cast(Any, value))
    except TypeError as exc:
        raise RequestError(f"dh[{i}]", f"is not a DH row ({exc})") from None


def from_dh(rows: Sequence[DHRow | Mapping[str, Any] | Sequence[Any]],
            convention: Convention = "standard", *, name: str = "robot",
            base: Pose | None = None, tool: Array | Pose | None = None,
            links: Sequence[LinkShape] = ()) -> RobotSpec:
    """Convert a DH table to a robot model.

    Args:
        rows: One row per joint, base to tool: :class:`DHRow`, a dict of its fields or
            a tuple ``(a, alpha, d, theta[, type, lower, upper, max_velocity, name])``.
        convention: ``"standard"`` or ``"modified"``.
        name: Robot name.
        base: Base frame in the world (identity by default).
        tool: Tool frame in the frame of the last link (4×4 or :class:`Pose`; the
            identity by default), e.g. a flange or TCP offset.
        links: Collision shapes (already in the base frame at ``q = 0``).

    Returns:
        The :class:`~kdqp.schemas.RobotSpec`; ``q = 0`` is the tabulated configuration.

    Raises:
        RequestError: an invalid row (``dh[i]``) or convention.
    """
    table = [_row(r, i) for i, r in enumerate(rows)]
    if not table:
        raise RequestError("dh", "a DH table needs at least one row")
    for i, r in enumerate(table):
        values = (r.a, r.alpha, r.d, r.theta)
        if not all(math.isfinite(float(v)) for v in values):
            raise RequestError(f"dh[{i}]", "has a non-finite value")
        if r.type not in ("revolute", "prismatic"):
            raise RequestError(f"dh[{i}].type", f"unknown joint type {r.type!r}")
    frames = dh_frames(table, convention)
    joints = []
    for i, r in enumerate(table):
        axis_frame = frames[i] if convention == "standard" else frames[i + 1]
        joints.append(JointSpec(type=r.type, axis=[float(x) for x in axis_frame[:3, 2]],
                                point=[float(x) for x in axis_frame[:3, 3]],
                                pitch=0.0, lower=r.lower, upper=r.upper,
                                max_velocity=r.max_velocity,
                                name=r.name or f"joint{i + 1}"))
    offset = np.eye(4) if tool is None else (tool.matrix() if isinstance(tool, Pose)
                                             else np.asarray(tool, dtype=float))
    return RobotSpec(name=name, base=base or Pose(), joints=joints,
                     tool=Pose.from_matrix(frames[-1] @ offset), links=list(links))


__all__ = ["Convention", "DHRow", "dh_forward", "dh_frames", "dh_transform", "from_dh"]
