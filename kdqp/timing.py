"""Timing of a task along its path: ``given``, ``optimal`` and ``scaled`` (TOPP-RA).

``given`` keeps the waypoint times (its export is checked too: where it passes a limit the
plan is made again with that limit lowered by the excess, :func:`tightened`). The two
others keep the *path* of the task and choose
its timing ``s(t)`` (``s``: the task trajectory's own time, or its length for untimed
waypoints):

1. **Path.** The Kirchhoff–Davies QP resolves the joint path ``q(s)`` of every robot
   over the path parameter (one plan over ``s`` with the position limits and collision
   avoidance, without speed, acceleration and jerk limits, which depend on the timing).
   All robots' joints form one path, so the closure holds wherever it is sampled.
2. **Timing.** TOPP-RA (the ``toppra`` package) finds the fastest ``s(t)`` along that
   path within a share of every joint's speed and acceleration limits (the first of
   :data:`LIMIT_SHARES`; the rest is the discrete step's room), and within
   ``max_object_speed`` (the speeds of the task frame's origin and of its turn, as two
   more path coordinates). ``scaled`` adds ``ṡ ≤ 1``: the given pace where the limits
   allow it, slower only where they bind. ``optimal`` starts and ends at rest.
   TOPP-RA's path acceleration is bang-bang: it jumps between the limits' extremes, and
   positions sampled across such a jump can be interpolated by no motion within the
   limits. So the timing planned is :func:`fitted_timing`: TOPP-RA's path acceleration
   averaged over :data:`WINDOW_STEPS` samples (:class:`~kdqp.interpolation.SmoothTiming`:
   continuous path acceleration, path jerk ≤ its largest jump / the window, duration
   longer by at most the window), rerun with a lower share where the averaging itself
   takes the continuous motion past the share (:func:`peak_ratio`).
3. **Plan.** The task trajectory retimed by ``s(t)``
   (:class:`~kdqp.interpolation.RetimedTrajectory`) is planned as usual at ``dt``, with
   every limit (jerk included) as a hard bound, so the accuracy promise holds at every
   returned sample, and the path's redundancy resolution is followed
   (:class:`~kdqp.objectives.PathReference`). Should a step not fit the limits, the path
   is retimed with the next share.
   Before planning, ``optimal`` predicts the export of that motion: the joint path
   sampled at ``dt`` along ``s(t)`` and splined as the export is (:func:`predicted_excess`);
   where the spline through those samples would pass a speed, acceleration or jerk limit
   (where TOPP-RA's path acceleration turns quickly, the spline rings past it), the
   timing is run uniformly slower by just enough (:func:`slowed_to_export`,
   :class:`~kdqp.interpolation.SlowedTiming`), which spares a second timing in step 4.
4. **Export check.** The plan's export (:mod:`kdqp.export`: the C² spline through the
   returned positions, which a controller's cubic and quintic interpolation both run) is
   measured against every limit at its peaks, in closed form (:func:`export_ratio` of
   ``diagnostics.export_excess``, :func:`kdqp.export.spline_excess`); while it passes
   one, the path is retimed with the share lowered by the excess (:func:`next_share`; at
   most :data:`MAX_TIMINGS` timings, never below :data:`MIN_SHARE`). So a returned
   ``ok`` plan's export keeps every limit when interpolated, unless no share gets there
   (then the last ``ok`` plan is returned, its message naming the excess:
   :func:`export_note`).
"""

from __future__ import annotations

import dataclasses
import functools
from collections.abc import Callable
from typing import Any

import numpy as np

from kdqp.collision import collision_terms
from kdqp.compile import PlanProblem
from kdqp.errors import KdqpError, LimitError
from kdqp.export import (
    JointLimits,
    LimitExcess,
    export_times,
    robot_samples,
    sample_derivatives,
    samples_excess,
    spline_excess,
    worst_excess,
)
from kdqp.interpolation import (
    ArcTiming,
    PathTiming,
    PoseTrajectory,
    RetimedTrajectory,
    SlowedTiming,
    SmoothTiming,
    TimeLaw,
    sample_count,
    sample_times,
)
from kdqp.planner import Planner, PlanOutput
from kdqp.robot import Robot
from kdqp.se3 import Array, rotation_angle
from kdqp.system import System

__all__ = ["LIMIT_SHARES", "MAX_TIMINGS", "WINDOW_STEPS", "ArcLength", "PathSamples", "Timed",
           "TimingError", "export_excess", "export_note", "export_ratio", "fitted_timing",
           "next_share", "path_of", "predicted_excess", "retime", "slowed_to_export",
           "smooth", "tightened"]

#: Shares of each speed and acceleration limit TOPP-RA may use, tried in turn; the rest is
#: the discrete step's room (held speeds differ from the continuous profile by O(dt)). A
#: plan that the next share would make feasible is retimed with it.
LIMIT_SHARES = (0.995, 0.98, 0.95, 0.9)
#: Arc length of the joint path: quadrature nodes per path interval, and the inverse's
#: Newton steps and tolerance (share of the path's span).
GAUSS_NODES, INVERSE_STEPS, INVERSE_TOL = 8, 60, 1e-14
#: Points per path interval of the table the inverse starts from.
TABLE_POINTS = 8
#: An end of the joint path is at rest below this share of its mean rate ``|q'|``.
REST_RATE = 0.01
#: Width of the window TOPP-RA's path acceleration is averaged over, in samples of ``dt``
#: (:class:`~kdqp.interpolation.SmoothTiming`): the duration grows by this many ``dt``.
WINDOW_STEPS = 3
#: The continuous check of a smooth timing: evaluations per ``dt``, rounds of lowering
#: TOPP-RA's share, and the relative excess over the share it accepts.
CHECKS_PER_STEP, FIT_ROUNDS, FIT_SLACK = 4, 4, 2e-3
#: Margin of a share lowered because the export ran past a limit (:func:`next_share`), the
#: smallest share it goes to, and how many timings a plan tries at most.
RATIO_MARGIN, MIN_SHARE, MAX_TIMINGS = 0.995, 0.5, 8
#: Stand-in for "no limit" in TOPP-RA's constraint arrays.
UNLIMITED = 1e9
#: Path grid: one point per this many samples of ``dt`` and at least this many points per
#: waypoint interval (reversals and tight turns of the path need them), within the bounds.
SAMPLES_PER_POINT = 4
POINTS_PER_WAYPOINT = 4
MIN_POINTS, MAX_POINTS = 50, 400
#: TOPP-RA's grid is this many times finer than the path's (it keeps the limits at its grid
#: points; between them the joint path's curvature may ask a little more).
TOPPRA_REFINE = 2


class TimingError(KdqpError):
    """No timing of the path satisfies the limits (TOPP-RA found no parameterisation).

    Attributes:
        path_time: Where on the task trajectory it fails [s].
    """

    def __init__(self, message: str, *, path_time: float) -> None:
        super().__init__(message)
        self.path_time = path_time


@dataclasses.dataclass(frozen=True)
class PathSamples:
    """The joint path over the path parameter.

    Attributes:
        grid: Path parameter of the points (N+1,) [s of the task trajectory].
        q: Joint values of every robot at the points ((N+1) × n_joints).
        output: The planner's run over the path (its status tells whether the path holds).
    """

    grid: Array
    q: Array
    output: PlanOutput

    @functools.cached_property
    def spline(self) -> Any:
        """The cubic spline of the joint path TOPP-RA times (scipy ``CubicSpline`` over
        :attr:`grid`, made once)."""
        from scipy.interpolate import CubicSpline

        return CubicSpline(self.grid, self.q, axis=0)

    def joints(self, s: Array) -> Array:
        """Joint values at path parameters ``s`` (K,), by :attr:`spline` (K × n_joints)."""
        return np.asarray(self.spline(np.asarray(s)))

    def along(self, timing: TimeLaw) -> Callable[[Array], Array]:
        """``q(s(t))``: the joint path as a function of time under ``timing``."""
        return lambda t: self.joints(timing.at(t)[0])


class ArcLength:
    """A path parameter ``σ(s)`` regular where a task comes to rest: the joint path's arc
    length on the first and last waypoint intervals of an end at rest, ``s`` itself
    (scaled) elsewhere.

    ``σ'(s) = b(s) |q'(s)| + (1 − b(s)) m`` [rad or m per path unit, all joints in one
    Euclidean norm], ``m`` the mean ``|q'|`` of the path, ``b`` a C² blend
    (``1 − 10u³ + 15u⁴ − 6u⁵``) from 1 at an end of the path at rest (``|q'|`` below
    :data:`REST_RATE` of ``m``) to 0 at the next waypoint; 0 everywhere else. Where a
    ``clamped`` task comes to rest, ``q' → 0`` and ``q(s)`` is degenerate
    (``q − q_end ∝ (s − s_end)²``): TOPP-RA drives ``ṡ`` up and down there, and a timing
    of ``s`` averaged in time moves the joints unevenly. Over the arc length the joint
    path is regular there, so a timing of ``σ`` moves the joints as smoothly as it moves
    ``σ`` (:class:`~kdqp.interpolation.ArcTiming`). Inside the path ``s`` stays the
    parameter: where the joint path nearly stops and turns (a reversal of the task), the
    bare arc length has a corner.

    ``σ`` at the path's points by :data:`GAUSS_NODES`-point Gauss–Legendre quadrature per
    interval; ``s(σ)`` by safeguarded Newton steps.

    Args:
        path: The joint path.
        waypoints: The task's waypoint parameters (the blend's widths) [path units].
    """

    def __init__(self, path: PathSamples, waypoints: Array) -> None:
        spline = path.spline
        self.grid = path.grid
        self._d1, self._d2 = spline.derivative(1), spline.derivative(2)
        self._nodes, self._weights = np.polynomial.legendre.leggauss(GAUSS_NODES)
        start, end = float(self.grid[0]), float(self.grid[-1])
        inner = np.asarray(waypoints, dtype=float)
        inner = inner[(inner > start) & (inner < end)]
        self._widths = ((inner[0] if inner.size else end) - start,
                        end - (inner[-1] if inner.size else start))
        self._mean = 1.0
        bare = self._integral(self.grid[:-1], self.grid[1:], bare=True)
        self._mean = float(bare.sum() / (end - start)) or 1.0
        ends = np.linalg.norm(self._d1(self.grid[[0, -1]]), axis=1)
        #: Whether each end is at rest (its blend is on).
        self.rest = tuple(bool(r <= REST_RATE * self._mean) for r in ends)
        parts = self._integral(self.grid[:-1], self.grid[1:])
        #: ``σ`` at the path's points (N+1,).
        self.knots = np.concatenate([[0.0], np.cumsum(parts)])
        # a finer table of (σ, s): the inverse's first guesses
        self._table_s = np.linspace(start, end, TABLE_POINTS * (self.grid.size - 1) + 1)
        self._table_sigma = np.maximum.accumulate(self.value(self._table_s))

    def _blend(self, s: Array) -> tuple[Array, Array]:
        """``b(s)`` and ``b'(s)``."""
        b, slope = np.zeros_like(s), np.zeros_like(s)
        for origin, width, sign, rest in ((self.grid[0], self._widths[0], 1.0, self.rest[0]),
                                          (self.grid[-1], self._widths[1], -1.0,
                                           self.rest[1])):
            if not rest:
                continue
            u = sign * (s - origin) / width
            near = (u >= 0.0) & (u < 1.0)
            x = u[near]
            b[near] += 1.0 - x**3 * (10.0 - 15.0 * x + 6.0 * x * x)
            slope[near] -= sign / width * 30.0 * x * x * (1.0 - x) ** 2
        return np.minimum(b, 1.0), slope

    def _integral(self, a: Array, b: Array, bare: bool = False) -> Array:
        """``∫_a^b σ'(s) ds`` elementwise (``bare``: of ``|q'|``)."""
        half = 0.5 * (b - a)
        x = (0.5 * (a + b))[:, None] + half[:, None] * self._nodes[None, :]
        flat = x.reshape(-1)
        speed = (np.linalg.norm(self._d1(flat), axis=1) if bare else self.rate(flat))
        return np.asarray(half * (speed.reshape(x.shape) @ self._weights))

    def rate(self, s: Array) -> Array:
        """``σ'(s)`` (K,)."""
        s = np.asarray(s, dtype=float)
        blend, _ = self._blend(s)
        return np.asarray(blend * np.linalg.norm(self._d1(s), axis=1)
                          + (1.0 - blend) * self._mean)

    def rate_slope(self, s: Array) -> Array:
        """``σ''(s) = b' (|q'| − m) + b q'·q'' / |q'|`` (K,)."""
        s = np.asarray(s, dtype=float)
        blend, slope = self._blend(s)
        d1, d2 = self._d1(s), self._d2(s)
        norm = np.linalg.norm(d1, axis=1)
        turn = np.sum(d1 * d2, axis=1) / np.where(norm > 0.0, norm, 1.0)
        return np.asarray(slope * (norm - self._mean) + blend * turn)

    def value(self, s: Array) -> Array:
        """``σ(s)`` (K,)."""
        s = np.clip(np.asarray(s, dtype=float), self.grid[0], self.grid[-1])
        i = np.clip(np.searchsorted(self.grid, s, side="right") - 1, 0, self.grid.size - 2)
        return np.asarray(self.knots[i] + self._integral(self.grid[i], s))

    def inverse(self, sigma: Array) -> Array:
        """``s(σ)`` (K,), to :data:`INVERSE_TOL` of the path's span."""
        sigma = np.clip(np.atleast_1d(np.asarray(sigma, dtype=float)), 0.0, self.knots[-1])
        table, values = self._table_s, self._table_sigma
        i = np.clip(np.searchsorted(values, sigma, side="right") - 1, 0, table.size - 2)
        lo, hi = table[i].copy(), table[i + 1].copy()
        span = np.maximum(values[i + 1] - values[i], 1e-300)
        s = lo + (hi - lo) * np.clip((sigma - values[i]) / span, 0.0, 1.0)
        tol = INVERSE_TOL * float(self.grid[-1] - self.grid[0])
        for _ in range(INVERSE_STEPS):
            gap = self.value(s) - sigma
            lo, hi = np.where(gap < 0.0, s, lo), np.where(gap > 0.0, s, hi)
            rate = self.rate(s)
            step = s - gap / np.where(rate > 0.0, rate, 1.0)
            inside = (rate > 0.0) & (step >= lo) & (step <= hi)
            new = np.where(inside, step, 0.5 * (lo + hi))
            done = np.abs(new - s) <= tol
            s = new
            if done.all():
                break
        s[sigma <= 0.0], s[sigma >= self.knots[-1]] = self.grid[0], self.grid[-1]
        return s


@dataclasses.dataclass(frozen=True)
class Timed:
    """A problem retimed along its path.

    Attributes:
        problem: The retimed problem (times from 0 to the new duration).
        task_time: Where on the requested trajectory each sample is (K,) [s].
        delay: ``scaled``: duration minus the given duration [s]; else ``None``.
        timing: ``s(t)``.
    """

    problem: PlanProblem
    task_time: Array
    delay: float | None
    timing: TimeLaw


def _unlimited(robot: Robot) -> Robot:
    """The robot without speed, acceleration and jerk limits (the path is timeless)."""
    joints = [dataclasses.replace(j, max_velocity=np.inf, max_acceleration=np.inf,
                                  max_jerk=np.inf) for j in robot.joints]
    return Robot(robot.name, joints, robot.tool_in_base, robot.base_in_world)


def path_of(problem: PlanProblem, q0: Array) -> PathSamples:
    """The joint path ``q(s)`` of a problem (step 1 of the module docstring)."""
    system = problem.system
    path_system = dataclasses.replace(system, robots=[_unlimited(r) for r in system.robots])
    waypoints = max(c.trajectory.times.size for c in system.chains
                    if isinstance(c.trajectory, PoseTrajectory))
    points = int(np.clip(max(problem.sample_count // SAMPLES_PER_POINT,
                             POINTS_PER_WAYPOINT * (waypoints - 1)), MIN_POINTS, MAX_POINTS))
    grid = np.linspace(system.start, system.end, points + 1)
    constraints, objectives = collision_terms(problem.scene, path_system, problem.collision)
    planner = Planner(path_system, problem.solver, grid, problem.weights, constraints,
                      objectives)
    out = planner.run(q0)
    return PathSamples(grid[: out.times.size], out.q, out)


def _waypoints(system: System) -> Array:
    """Waypoint parameters of the first task chain's trajectory [path units]."""
    chain = next(c for c in system.chains if c.trajectory is not None)
    return np.asarray(_as_path(chain.trajectory).times)


def _task_lengths(system: System, grid: Array) -> tuple[Array, Array]:
    """Cumulated distance [m] and turn [rad] of the first task chain's frame over the grid."""
    chain = next(c for c in system.chains if c.trajectory is not None)
    assert chain.trajectory is not None
    poses = chain.trajectory.poses(grid)
    step = np.linalg.norm(np.diff(poses[:, :3, 3], axis=0), axis=1)
    rel = np.swapaxes(poses[:-1, :3, :3], 1, 2) @ poses[1:, :3, :3]
    turn = np.asarray(rotation_angle(rel))
    return np.concatenate([[0.0], np.cumsum(step)]), np.concatenate([[0.0], np.cumsum(turn)])


def _coordinates(problem: PlanProblem, path: PathSamples, share: float
                 ) -> tuple[Array, Array, Array]:
    """TOPP-RA's path coordinates with their speed and acceleration limits: the joints,
    then ``s`` itself (``scaled``) and the task frame's distance and turn (object speed)."""
    robots = problem.system.robots
    vmax = np.concatenate([r.max_velocity for r in robots]) * share
    amax = np.concatenate([r.max_acceleration for r in robots]) * share
    columns, speeds, accels = [path.q], [vmax], [amax]
    timing = problem.timing
    extra: list[tuple[Array, float]] = []
    if timing.mode == "scaled":
        extra.append((path.grid, 1.0))
    if np.isfinite(timing.max_linear_speed) or np.isfinite(timing.max_angular_speed):
        distance, turn = _task_lengths(problem.system, path.grid)
        extra += [(distance, timing.max_linear_speed * share),
                  (turn, timing.max_angular_speed * share)]
    for values, limit in extra:
        columns.append(values[:, None])
        speeds.append(np.array([limit]))
        accels.append(np.array([np.inf]))
    q = np.hstack(columns)
    v = np.minimum(np.concatenate(speeds), UNLIMITED)
    a = np.minimum(np.concatenate(accels), UNLIMITED)
    return q, v, a


def time_path(problem: PlanProblem, path: PathSamples, share: float = LIMIT_SHARES[0],
              arc: ArcLength | None = None) -> PathTiming:
    """The fastest timing ``s(t)`` of a joint path within ``share`` of the limits (step 2);
    with ``arc``, the timing of the arc length ``σ`` instead (a :class:`PathTiming` in
    ``σ``; read it through :class:`~kdqp.interpolation.ArcTiming`).

    Raises:
        TimingError: TOPP-RA finds no parameterisation; the place on the path is named.
    """
    import toppra
    import toppra.algorithm as algo
    import toppra.constraint as constraint

    q, vmax, amax = _coordinates(problem, path, share)
    knots = path.grid if arc is None else arc.knots
    # TOPP-RA over u = (s − s_0)/L ∈ [0, 1] (its solver is sensitive to the scale of s).
    length = float(knots[-1] - knots[0])
    spline = toppra.SplineInterpolator((knots - knots[0]) / length, q)
    limits = [constraint.JointVelocityConstraint(np.column_stack([-vmax, vmax])),
              constraint.JointAccelerationConstraint(np.column_stack([-amax, amax]))]
    grid = np.linspace(0.0, 1.0, TOPPRA_REFINE * (path.grid.size - 1) + 1)
    solver = algo.TOPPRA(limits, spline, gridpoints=grid, solver_wrapper="seidel")
    ends = (1.0, 1.0) if arc is None else tuple(arc.rate(path.grid[[0, -1]]))
    sd = None
    for start, end in _boundary_speeds(problem):
        _sdd, sd, _v, sets = solver.compute_parameterization(
            start * ends[0] / length, end * ends[1] / length, return_data=True)
        if sd is not None and np.all(np.isfinite(sd)):
            return PathTiming(knots[0] + length * grid, length * np.asarray(sd))
    bad = np.flatnonzero(~np.all(np.isfinite(np.asarray(sets, dtype=float)), axis=1))
    place = float(knots[0] + length * grid[bad[0] if bad.size else 0])
    if arc is not None:
        place = float(arc.inverse(np.array([place]))[0])
    raise TimingError(f"no timing of the path keeps the joint speed and acceleration "
                      f"limits near task time {place:.6g} s (TOPP-RA)", path_time=place)


def _boundary_speeds(problem: PlanProblem) -> list[tuple[float, float]]:
    """Path speeds ``ṡ`` at the start and the end to try, in turn: rest for ``optimal``;
    for ``scaled`` the given pace 1, then rest at the end, then at both ends (where the
    given pace cannot be kept at an end, the path stops there)."""
    if problem.timing.mode != "scaled":
        return [(0.0, 0.0)]
    return [(1.0, 1.0), (1.0, 0.0), (0.0, 0.0)]


def keeps_pace(timing: PathTiming) -> bool:
    """Whether a ``scaled`` timing is the given one (no limit slowed it down)."""
    inner = timing.speeds[1:-1]
    return bool(inner.size == 0 or np.abs(inner - 1.0).max() <= 1e-6)


def smooth(timing: PathTiming, dt: float) -> SmoothTiming:
    """TOPP-RA's timing with its path acceleration averaged over :data:`WINDOW_STEPS`
    samples (step 2 of the module docstring): continuous, so the planned positions can be
    interpolated within the limits."""
    return SmoothTiming(timing, WINDOW_STEPS * dt)


def peak_ratio(problem: PlanProblem, path: PathSamples, timing: TimeLaw) -> float:
    """Largest speed or acceleration of TOPP-RA's coordinates (every joint, and the object
    speeds) along the continuous timed path, relative to its full limit: first and second
    differences of the path spline at ``s(t)``, :data:`CHECKS_PER_STEP` times per ``dt``."""
    from scipy.interpolate import CubicSpline

    coords, vmax, amax = _coordinates(problem, path, 1.0)
    spline = CubicSpline(path.grid, coords, axis=0)
    count = CHECKS_PER_STEP * sample_count(0.0, timing.duration, problem.dt)
    t = np.linspace(0.0, timing.duration, count)
    values = spline(timing.at(t)[0])
    step = t[1] - t[0]
    speed = np.abs(np.diff(values, axis=0)) / step / vmax
    accel = np.abs(np.diff(values, 2, axis=0)) / step**2 / amax
    return float(max(speed.max(), accel.max()))


def fitted_timing(problem: PlanProblem, path: PathSamples, share: float,
                  first: PathTiming | None = None) -> TimeLaw:
    """The smooth timing (:func:`smooth`) whose continuous motion keeps ``share`` of the
    limits (:func:`peak_ratio`): TOPP-RA is rerun with its share lowered by the excess the
    averaging adds (at most :data:`FIT_ROUNDS` times; the last one is returned).
    ``optimal`` times and smooths the joint path's arc length (:class:`ArcLength`), which
    stays regular where the task itself comes to rest; ``scaled`` times ``s`` (its pace).

    Args:
        first: TOPP-RA's timing of ``s`` at ``share``, when already found.

    Raises:
        TimingError: TOPP-RA finds no parameterisation.
    """
    arc = (ArcLength(path, _waypoints(problem.system))
           if problem.timing.mode == "optimal" else None)
    if arc is not None and not any(arc.rest):
        arc = None  # σ ∝ s: the timing of s is the same

    def timed(used: float) -> TimeLaw:
        if arc is None:
            base = (first if first is not None and used == share
                    else time_path(problem, path, used))
            return smooth(base, problem.dt)
        return ArcTiming(smooth(time_path(problem, path, used, arc), problem.dt), arc)

    used = share
    timing = timed(used)
    for _ in range(FIT_ROUNDS):
        peak = peak_ratio(problem, path, timing)
        if peak <= share * (1.0 + FIT_SLACK):
            break
        used = used * share / peak
        timing = timed(used)
    return timing


def export_excess(problem: PlanProblem, result: Any) -> LimitExcess:
    """How far past its limits the export of a plan runs when a controller interpolates it
    (step 4): the largest relative excess of position, speed, acceleration and jerk over
    every robot's joints (:func:`kdqp.export.check_limits`' figures, computed in closed
    form by :func:`kdqp.export.spline_excess`: the quintic and the cubic interpolants run
    the same spline): the result's ``diagnostics.export_excess`` where it has it
    (measured from the planner's arrays), else measured from the result."""
    figures = getattr(getattr(result, "diagnostics", None), "export_excess", None)
    if isinstance(figures, dict):
        return LimitExcess.from_figures(figures)
    robots = problem.system.robots
    return samples_excess([robot_samples(result, i) for i in range(len(robots))],
                          [JointLimits.of(r) for r in robots])


def export_ratio(problem: PlanProblem, result: Any) -> float:
    """``1 +`` the largest figure of :func:`export_excess`."""
    return export_excess(problem, result).ratio


def tightened(problem: PlanProblem, excess: LimitExcess) -> PlanProblem | None:
    """``problem`` with every joint's speed, acceleration and jerk limit lowered by the
    export's excess of that kind (``RATIO_MARGIN / (1 + excess)``), for a ``given`` plan
    whose export passes them (where a controller's spline rings past a sudden change of
    acceleration, lower limits change it less suddenly); ``None`` when no such excess is
    left (a position excess is not the limits' to mend)."""
    shares = [RATIO_MARGIN / (1.0 + e) if e > 0.0 else 1.0
              for e in (excess.velocity, excess.acceleration, excess.jerk)]
    if min(shares) == 1.0:
        return None
    robots = []
    for robot in problem.system.robots:
        joints = [dataclasses.replace(
            j, max_velocity=j.max_velocity * shares[0],
            max_acceleration=j.max_acceleration * shares[1],
            max_jerk=j.max_jerk * shares[2]) for j in robot.joints]
        robots.append(Robot(robot.name, joints, robot.tool_in_base, robot.base_in_world))
    return dataclasses.replace(problem, system=dataclasses.replace(problem.system,
                                                                   robots=robots))


def predicted_excess(problem: PlanProblem, path: PathSamples, timing: TimeLaw
                     ) -> LimitExcess:
    """The excess of the export of ``timing``'s motion before it is planned: the joint
    path at ``s(t)`` on the samples of ``dt``, splined as the export is (at rest at both
    ends, as ``optimal`` timing is) and measured by :func:`kdqp.export.spline_excess`;
    the largest figure of each kind over every robot."""
    t = sample_times(0.0, timing.duration, problem.dt)
    if t.size < 2:
        return LimitExcess(0.0, 0.0, 0.0)
    q = path.joints(timing.at(t)[0])
    exported = export_times(t)
    found = []
    for robot, cols in zip(problem.system.robots, problem.system.joint_slices, strict=True):
        rest = np.zeros(cols.stop - cols.start)
        v, _ = sample_derivatives(exported, q[:, cols], rest, rest)
        found.append(spline_excess(exported, q[:, cols], v, JointLimits.of(robot)))
    return worst_excess(found)


def slowed_to_export(problem: PlanProblem, path: PathSamples, timing: TimeLaw) -> TimeLaw:
    """``timing`` run uniformly slower by the least factor ``k`` (with
    :data:`RATIO_MARGIN`) under which its predicted export (:func:`predicted_excess`)
    keeps the speed (``∝ k``), acceleration (``∝ k²``) and jerk (``∝ k³``) limits, or
    ``timing`` itself when it keeps them (the plan's own export is checked after it)."""
    e = predicted_excess(problem, path, timing)
    if max(e.velocity, e.acceleration, e.jerk) <= 0.0:
        return timing
    factor = RATIO_MARGIN * min(1.0 / (1.0 + e.velocity), (1.0 + e.acceleration) ** -0.5,
                                (1.0 + e.jerk) ** (-1.0 / 3.0))
    return SlowedTiming(timing, factor)


def export_note(ratio: float) -> str:
    """The message of an ``ok`` plan whose export still passes a limit by ``ratio``."""
    return (f"the plan keeps every limit at its samples, but its export interpolated as a "
            f"controller does passes one by {100.0 * (ratio - 1.0):.3g} % (kdqp.export."
            f"check_limits tells where)")


def next_share(share: float, status: str, ratio: float) -> float | None:
    """The share of the limits to retime with after a plan at ``share`` (step 4), or
    ``None`` to keep that plan.

    An ``infeasible`` plan takes the next of :data:`LIMIT_SHARES`; an ``ok`` plan whose
    export runs past a limit by ``ratio`` (> 1) takes ``share / ratio`` with a margin of
    :data:`RATIO_MARGIN` (joint speeds scale with the share, accelerations and jerks
    faster), at least one step down the list while it lasts; never below
    :data:`MIN_SHARE`.
    """
    below = [s for s in LIMIT_SHARES if s < share * (1.0 - 1e-12)]
    if status == "infeasible":
        return below[0] if below else None
    if status != "ok" or ratio <= 1.0:
        return None
    lower = share * RATIO_MARGIN / ratio
    if below:
        lower = min(lower, below[0])
    return lower if lower >= MIN_SHARE else None


def retime(problem: PlanProblem, timing: TimeLaw, max_samples: int | None) -> Timed:
    """The problem moved along its path by ``timing`` (step 3's input).

    Raises:
        LimitError: the retimed task needs more samples than ``max_samples``.
    """
    chains = [c if c.trajectory is None else dataclasses.replace(
        c, trajectory=RetimedTrajectory(_as_path(c.trajectory), timing))
        for c in problem.system.chains]
    system = dataclasses.replace(problem.system, chains=chains, start=0.0,
                                 end=timing.duration)
    count = sample_count(0.0, timing.duration, problem.dt)
    if max_samples is not None and count > max_samples:
        raise LimitError("dt", f"samples of the retimed task ({timing.duration:.6g} s)",
                         count, "max_samples", max_samples)
    times = sample_times(0.0, timing.duration, problem.dt)
    delay = None
    if problem.timing.mode == "scaled":
        delay = timing.duration - (problem.system.end - problem.system.start)
    return Timed(dataclasses.replace(problem, system=system, times=times),
                 timing.at(times)[0], delay, timing)


def _as_path(trajectory: Any) -> PoseTrajectory:
    """The task trajectory as a function of the path parameter."""
    if isinstance(trajectory, RetimedTrajectory):
        return trajectory.path
    assert isinstance(trajectory, PoseTrajectory)
    return trajectory

