"""Pose trajectories from timed waypoints.

Positions are interpolated by a cubic spline (scipy ``CubicSpline``), orientations by a
C² rotation spline (scipy ``RotationSpline``, a cubic spline of rotation vectors that
passes through every waypoint with continuous angular rate). Both give exact
derivatives, returned as world twists ``[ω; v_O]`` (see :mod:`kdqp.se3`).
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np
from numpy.typing import ArrayLike
from scipy.interpolate import CubicSpline
from scipy.spatial.transform import Rotation, RotationSpline

from kdqp.se3 import Array


class PoseTrajectory:
    """A smooth pose trajectory through timed waypoints.

    Args:
        times: Strictly increasing waypoint times (N,) [s], N ≥ 2.
        poses: Waypoint poses in the world (N×4×4).
        boundary: End condition of the position spline: ``"not-a-knot"``, ``"clamped"``
            (zero velocity at both ends) or ``"natural"``.
    """

    def __init__(self, times: ArrayLike, poses: Sequence[Array] | Array,
                 boundary: str = "not-a-knot") -> None:
        self.times = np.asarray(times, dtype=float)
        stack = np.asarray(poses, dtype=float)
        if self.times.ndim != 1 or self.times.size < 2 or stack.shape != (self.times.size, 4, 4):
            raise ValueError("need N ≥ 2 times and N×4×4 poses")
        if np.any(np.diff(self.times) <= 0.0):
            raise ValueError("times must increase strictly")
        bc = boundary if self.times.size > 2 or boundary == "clamped" else "not-a-knot"
        if self.times.size == 2 and bc == "not-a-knot":
            bc = "natural"  # a straight line between two waypoints
        self._position = CubicSpline(self.times, stack[:, :3, 3], bc_type=bc)
        self._rotation = RotationSpline(self.times, Rotation.from_matrix(stack[:, :3, :3]))

    @property
    def start(self) -> float:
        """First waypoint time [s]."""
        return float(self.times[0])

    @property
    def end(self) -> float:
        """Last waypoint time [s]."""
        return float(self.times[-1])

    def poses(self, t: ArrayLike) -> Array:
        """Poses at times ``t`` (K,) within ``[start, end]``: K×4×4, world frame."""
        tt = np.clip(np.atleast_1d(np.asarray(t, dtype=float)), self.start, self.end)
        out = np.zeros((tt.size, 4, 4))
        out[:, :3, :3] = self._rotation(tt).as_matrix()
        out[:, :3, 3] = self._position(tt)
        out[:, 3, 3] = 1.0
        return out

    def twists(self, t: ArrayLike) -> Array:
        """Exact world twists ``[ω; v_O]`` of the trajectory at times ``t``: K×6.

        ``ω`` is the angular velocity and ``v_O = ṗ − ω × p`` the velocity of the body
        point at the world origin, in [rad/s] and [m/s].
        """
        tt = np.clip(np.atleast_1d(np.asarray(t, dtype=float)), self.start, self.end)
        rot = self._rotation(tt).as_matrix()
        omega = np.einsum("kij,kj->ki", rot, self._rotation(tt, 1))  # body → world
        p = self._position(tt)
        pdot = self._position(tt, 1)
        return np.concatenate([omega, pdot - np.cross(omega, p)], axis=1)


def sample_count(start: float, end: float, dt: float) -> int:
    """Number of samples of :func:`sample_times` from ``start`` to ``end`` every ``dt`` [s]
    (the only place kdqp counts them; a huge ratio is returned as is, not built)."""
    ratio = (end - start) / dt
    if not np.isfinite(ratio) or ratio > 1e15:
        return 10**15
    count = int(np.floor(ratio + 1e-9)) + 1
    if end - (start + dt * (count - 1)) > 1e-9 * dt:
        count += 1
    return count


def sample_times(start: float, end: float, dt: float) -> Array:
    """Sample times from ``start`` to ``end`` every ``dt`` [s], ending exactly at ``end``.

    The last interval is shorter than ``dt`` when ``dt`` does not divide the duration
    (e.g. 6.28 → 6.283185 for a 2π s task at ``dt = 0.01``).
    """
    count = int(np.floor((end - start) / dt + 1e-9)) + 1
    times = start + dt * np.arange(count)
    if end - times[-1] > 1e-9 * dt:
        times = np.append(times, end)
    else:
        times[-1] = end
    return np.asarray(times, dtype=float)
