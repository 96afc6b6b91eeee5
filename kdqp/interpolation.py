"""Pose trajectories from timed waypoints.

Positions are interpolated by a cubic spline (scipy ``CubicSpline``), orientations by a
C² rotation spline (scipy ``RotationSpline``, a cubic spline of rotation vectors that
passes through every waypoint with continuous angular rate). Both give exact
derivatives, returned as world twists ``[ω; v_O]`` (see :mod:`kdqp.se3`).
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Protocol

import numpy as np
from numpy.typing import ArrayLike
from scipy.interpolate import CubicSpline
from scipy.spatial.transform import Rotation, RotationSpline

from kdqp.errors import RequestError
from kdqp.se3 import Array


class PoseTrajectory:
    """A smooth pose trajectory through timed waypoints.

    With ``boundary="clamped"`` the motion starts and stops at rest, orientation included:
    the rotation spline (which has no end conditions of its own) is read through a time
    warp on the first and last segments, ``τ = t_0 + h g((t − t_0)/h)`` with
    ``g(u) = 6u³ − 8u⁴ + 3u⁵`` (``g = g' = g'' = 0`` at the end, ``g = g' = 1``, ``g'' = 0``
    where it meets the next segment), so the angular speed is 0 at both ends and the
    angular rate stays C¹.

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
        self._clamped = boundary == "clamped"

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
        out[:, :3, :3] = self._rotation(self._warp(tt)[0]).as_matrix()
        out[:, :3, 3] = self._position(tt)
        out[:, 3, 3] = 1.0
        return out

    def _warp(self, t: Array) -> tuple[Array, Array]:
        """Rotation time ``τ(t)`` and ``dτ/dt`` (identity unless clamped; class docstring)."""
        if not self._clamped:
            return t, np.ones_like(t)
        tau, rate = t.copy(), np.ones_like(t)
        t0, t1 = self.times[0], self.times[1]
        tn, tm = self.times[-1], self.times[-2]
        first = t < t1
        u = (t[first] - t0) / (t1 - t0)
        tau[first] = t0 + (t1 - t0) * u ** 3 * (6.0 - 8.0 * u + 3.0 * u * u)
        rate[first] = u * u * (18.0 - 32.0 * u + 15.0 * u * u)
        last = t > tm
        u = (tn - t[last]) / (tn - tm)
        tau[last] = tn - (tn - tm) * u ** 3 * (6.0 - 8.0 * u + 3.0 * u * u)
        rate[last] = u * u * (18.0 - 32.0 * u + 15.0 * u * u)
        return tau, rate

    def twists(self, t: ArrayLike) -> Array:
        """Exact world twists ``[ω; v_O]`` of the trajectory at times ``t``: K×6.

        ``ω`` is the angular velocity and ``v_O = ṗ − ω × p`` the velocity of the body
        point at the world origin, in [rad/s] and [m/s].
        """
        tt = np.clip(np.atleast_1d(np.asarray(t, dtype=float)), self.start, self.end)
        tau, rate = self._warp(tt)
        rot = self._rotation(tau).as_matrix()
        omega = np.einsum("kij,kj->ki", rot, self._rotation(tau, 1)) * rate[:, None]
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


def path_parameter(poses: Sequence[Array], field: str) -> Array:
    """Waypoint parameters of untimed poses: their indices ``0, 1, …, N−1`` (N,).

    Only the order of the waypoints matters for a time-optimal plan; even knots keep the
    splines through them smooth where the path slows down or turns back (a length
    parameter would crowd the knots there).

    Raises:
        RequestError: two consecutive waypoints are the same pose (``field[i]``).
    """
    for i in range(1, len(poses)):
        a, b = np.asarray(poses[i - 1]), np.asarray(poses[i])
        if np.abs(b - a).max() <= 1e-12:
            raise RequestError(f"{field}[{i}]", f"repeats the pose of {field}[{i - 1}]: an "
                               "untimed path needs distinct consecutive waypoints")
    return np.arange(len(poses), dtype=float)


class PathTiming:
    """A timing ``s(t)`` of a path parameter: constant path acceleration between grid points.

    Args:
        grid: Path parameter at the grid points (N+1,), increasing [path units].
        speeds: Path speeds ``ṡ`` at the grid points (N+1,), ≥ 0, never two zeros in a row
            [path units/s].
    """

    def __init__(self, grid: ArrayLike, speeds: ArrayLike) -> None:
        self.grid = np.asarray(grid, dtype=float)
        self.speeds = np.maximum(np.asarray(speeds, dtype=float), 0.0)
        ds = np.diff(self.grid)
        mean = self.speeds[:-1] + self.speeds[1:]
        if np.any(mean <= 0.0):
            raise ValueError("the path speed is zero on a whole segment")
        #: Times at the grid points (N+1,) [s].
        self.times = np.concatenate([[0.0], np.cumsum(2.0 * ds / mean)])
        #: Path accelerations on the segments (N,) [path units/s²].
        self.accelerations = (self.speeds[1:] ** 2 - self.speeds[:-1] ** 2) / (2.0 * ds)

    @property
    def duration(self) -> float:
        """Total time [s]."""
        return float(self.times[-1])

    def at(self, t: ArrayLike) -> tuple[Array, Array, Array]:
        """``(s, ṡ, s̈)`` at times ``t`` (K,) within ``[0, duration]``."""
        tt = np.clip(np.atleast_1d(np.asarray(t, dtype=float)), 0.0, self.duration)
        i = np.clip(np.searchsorted(self.times, tt, side="right") - 1, 0, self.grid.size - 2)
        tau = tt - self.times[i]
        acc = self.accelerations[i]
        speed = self.speeds[i] + acc * tau
        s = self.grid[i] + self.speeds[i] * tau + 0.5 * acc * tau * tau
        return np.minimum(s, self.grid[i + 1]), np.maximum(speed, 0.0), acc


class SmoothTiming:
    """A timing ``s(t)`` with continuous path acceleration: a :class:`PathTiming`'s mean
    over a sliding window of ``window`` seconds.

    With ``s(t)`` extended beyond its ends at its end speeds (``s = s_0 + ṡ_0 t`` before
    the start, likewise after the end), the smooth timing is

        ``s̃(t) = (1/τ) ∫_{t−τ/2}^{t+τ/2} s(t') dt'``,  ``τ = window``,

    read from where ``s̃`` leaves ``s_0`` to where it reaches the path's end. So
    ``s̃̇`` and ``s̃̈`` are the window means of ``ṡ`` and ``s̈``: the path speed stays
    within any constant bound of ``ṡ`` (``ṡ ≤ 1``), the path acceleration within
    ``[min s̈, max s̈]``, and it changes continuously, at most by the largest jump of
    ``s̈`` per ``τ`` (path jerk ``|s⃛| ≤ max |Δs̈| / τ``). Away from the switches of
    ``s̈`` (farther than ``τ/2``) speed and acceleration are the base timing's, at a
    shift of ``s`` of at most ``τ² max |s̈| / 24``. From rest to rest the duration is the
    base timing's plus exactly ``τ``; from and to a given pace, plus at most ``τ``.

    Args:
        base: The timing to smooth (e.g. TOPP-RA's, bang-bang).
        window: ``τ`` [s], > 0.
    """

    def __init__(self, base: PathTiming, window: float) -> None:
        from scipy.interpolate import PPoly

        if not window > 0.0:
            raise ValueError("the window must be positive")
        self.base, self.window = base, float(window)
        pad = self.window + 1.0
        breaks = np.concatenate([[-pad], base.times, [base.duration + pad]])
        accel = PPoly(np.concatenate([[0.0], base.accelerations, [0.0]])[None, :], breaks)
        speed = accel.antiderivative()
        speed.c[-1] += base.speeds[0]
        position = speed.antiderivative()
        position.c[-1] += base.grid[0] - base.speeds[0] * pad
        #: ``s̈, ṡ, s`` and ``∫s`` of the extended base timing (scipy ``PPoly``).
        self._pieces = (accel, speed, position, position.antiderivative())
        half = 0.5 * self.window
        # at rest, s̃ leaves s_0 exactly at −τ/2 (and reaches the end at T + τ/2)
        self._start = -half if base.speeds[0] == 0.0 else self._crossing(
            float(base.grid[0]), -half, half)
        self._end = base.duration + half if base.speeds[-1] == 0.0 else self._crossing(
            float(base.grid[-1]), base.duration - half, base.duration + half)

    def _mean(self, order: int, t: Array) -> Array:
        """Window mean of the base's ``s`` (0), ``ṡ`` (1) or ``s̈`` (2) at times ``t``."""
        integral = self._pieces[3 - order]
        half = 0.5 * self.window
        return np.asarray((integral(t + half) - integral(t - half)) / self.window)

    def _crossing(self, s: float, lo: float, hi: float) -> float:
        """The time in ``[lo, hi]`` where ``s̃`` first reaches ``s``."""
        from scipy.optimize import brentq

        def gap(t: float) -> float:
            return float(self._mean(0, np.array([t]))[0]) - s

        if gap(lo) >= 0.0:
            return lo
        if gap(hi) <= 0.0:
            return hi
        return float(brentq(gap, lo, hi, xtol=1e-15, rtol=1e-15, maxiter=200))

    @property
    def duration(self) -> float:
        """Total time [s]."""
        return self._end - self._start

    def at(self, t: ArrayLike) -> tuple[Array, Array, Array]:
        """``(s, ṡ, s̈)`` at times ``t`` (K,) within ``[0, duration]``."""
        tt = np.clip(np.atleast_1d(np.asarray(t, dtype=float)), 0.0, self.duration)
        s = np.clip(self._mean(0, tt + self._start), self.base.grid[0], self.base.grid[-1])
        s[tt == 0.0], s[tt == self.duration] = self.base.grid[0], self.base.grid[-1]
        tt = tt + self._start
        return s, np.maximum(self._mean(1, tt), 0.0), self._mean(2, tt)

    def jerk(self, t: ArrayLike) -> Array:
        """Path jerk ``s⃛`` at times ``t`` (K,): the base's change of ``s̈`` across the
        window, divided by ``τ``."""
        tt = np.clip(np.atleast_1d(np.asarray(t, dtype=float)), 0.0, self.duration)
        tt = tt + self._start
        accel, half = self._pieces[0], 0.5 * self.window
        return np.asarray((accel(tt + half) - accel(tt - half)) / self.window)


class TimeLaw(Protocol):
    """What :class:`RetimedTrajectory` reads of a timing (:class:`PathTiming`,
    :class:`SmoothTiming`, :class:`ArcTiming`)."""

    @property
    def duration(self) -> float:
        """Total time [s]."""
        ...

    def at(self, t: ArrayLike) -> tuple[Array, Array, Array]:
        """``(s, ṡ, s̈)`` at times ``t``."""
        ...


class Reparameterisation(Protocol):
    """A regular path parameter ``σ(s)``, increasing (:class:`ArcTiming`)."""

    def inverse(self, sigma: Array) -> Array:
        """``s(σ)`` (K,)."""
        ...

    def rate(self, s: Array) -> Array:
        """``σ'(s)`` ≥ 0 (K,)."""
        ...

    def rate_slope(self, s: Array) -> Array:
        """``σ''(s)`` (K,)."""
        ...


class ArcTiming:
    """A timing of ``s`` read through a timing of another path parameter ``σ(s)``:
    ``s(t) = s(σ(t))``, ``ṡ = σ̇ / σ'(s)``, ``s̈ = (σ̈ − σ''(s) ṡ²) / σ'(s)`` (0 where
    ``σ' = 0``, a path at rest).

    Args:
        inner: The timing of ``σ`` (e.g. a :class:`SmoothTiming` of TOPP-RA's over ``σ``).
        parameter: The map between ``s`` and ``σ``.
    """

    def __init__(self, inner: TimeLaw, parameter: Reparameterisation) -> None:
        self.inner, self.parameter = inner, parameter

    @property
    def duration(self) -> float:
        """Total time [s]."""
        return self.inner.duration

    def at(self, t: ArrayLike) -> tuple[Array, Array, Array]:
        """``(s, ṡ, s̈)`` at times ``t`` (K,) within ``[0, duration]``."""
        sigma, rate, accel = self.inner.at(t)
        s = self.parameter.inverse(sigma)
        slope = np.asarray(self.parameter.rate(s))
        moving = (slope > 0.0) & (rate > 0.0)
        safe = np.where(moving, slope, 1.0)
        speed = np.where(moving, rate / safe, 0.0)
        curve = np.asarray(self.parameter.rate_slope(s))
        return s, speed, np.where(moving, (accel - curve * speed * speed) / safe, 0.0)


class SlowedTiming:
    """A timing run uniformly slower: ``s(t) = s_inner(k t)`` for ``0 < k ≤ 1``, so path
    speed scales by ``k``, acceleration by ``k²`` and jerk by ``k³``.

    Args:
        inner: The timing to slow down.
        factor: ``k`` in (0, 1].
    """

    def __init__(self, inner: TimeLaw, factor: float) -> None:
        if not 0.0 < factor <= 1.0:
            raise ValueError(f"the slowing factor {factor} is not in (0, 1]")
        self.inner, self.factor = inner, factor

    @property
    def duration(self) -> float:
        """Total time [s]: the inner one over ``k``."""
        return self.inner.duration / self.factor

    def at(self, t: ArrayLike) -> tuple[Array, Array, Array]:
        """``(s, ṡ, s̈)`` at times ``t`` (K,) within ``[0, duration]``."""
        k = self.factor
        inner_t = np.minimum(np.asarray(t, dtype=float) * k, self.inner.duration)
        s, speed, accel = self.inner.at(inner_t)
        return s, k * speed, k * k * accel


class RetimedTrajectory:
    """A pose trajectory moved along at a new pace: ``D(s(t))`` for a :class:`TimeLaw`.

    It reads like :class:`PoseTrajectory` (``start``, ``end``, ``poses``, ``twists``) with
    time running from 0 to the timing's duration.

    Args:
        path: The trajectory whose time is the path parameter.
        timing: ``s(t)``, with ``s`` in ``path``'s time units.
    """

    def __init__(self, path: PoseTrajectory, timing: TimeLaw) -> None:
        self.path = path
        self.timing = timing

    @property
    def start(self) -> float:
        """0 [s]."""
        return 0.0

    @property
    def end(self) -> float:
        """The duration [s]."""
        return self.timing.duration

    def poses(self, t: ArrayLike) -> Array:
        """Poses at times ``t`` (K,): K×4×4, world frame."""
        return self.path.poses(self.timing.at(t)[0])

    def twists(self, t: ArrayLike) -> Array:
        """World twists ``[ω; v_O]`` at times ``t``: the path's times ``ṡ`` (K×6)."""
        s, speed, _ = self.timing.at(t)
        return self.path.twists(s) * speed[:, None]
