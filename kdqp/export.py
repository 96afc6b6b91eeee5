"""Controller-ready export of a plan: ROS 2 ``JointTrajectory`` (plain JSON), CSV, ROS 2 bag.

Sample semantics
================

kdqp's ``qd[k]`` (``k < K−1``) is the speed *held* over ``[t_k, t_{k+1})``, so
``q[k+1] = q[k] + h_k qd[k]``: the plan is exact at its samples, and between them a
controller interpolates. A controller wants positions, velocities and accelerations *at*
each sample, and interpolates between consecutive points by cubic Hermite polynomials (on
positions and velocities) or quintic ones (with accelerations), as ros2_control's
``joint_trajectory_controller`` does. The export gives, per sample ``k``:

* position ``q_k = q[k]`` (the plan's, exact at its sample);
* velocity ``v_k = c'(τ_k)`` and acceleration ``a_k = c''(τ_k)`` of the **C² cubic
  spline** ``c`` through the positions at the exported times ``τ_k`` (``t_0`` plus
  ``time_from_start`` rounded to the nanosecond, what a controller reads), scipy's
  ``CubicSpline``. Its ends: ``v_0 = 0`` when the plan starts at rest (its ``qdd[0]`` is
  the rest start's ``qd[0] / (½ h_0)``), ``v_{K−1} = 0`` when the end's exact speed
  ``qd[K−1]`` is below :data:`REST_SPEED` on every joint; else not-a-knot.

Between two samples, the cubic Hermite polynomial through ``(q_k, v_k)``, ``(q_{k+1},
v_{k+1})`` *is* the spline's piece (a cubic is fixed by those four values), and so is the
quintic through ``(q, v, a)`` at both ends (the piece meets all six). Both interpolants
therefore run the same C² motion: the spline, with acceleration linear and jerk constant
on each interval. Its peak acceleration is at the samples (``max |a_k|``), its speed peaks
at the samples or where the acceleration crosses zero: the limits of what a controller
runs are the limits of these numbers, which :func:`check_limits` measures (densely and at
every interval's analytic extrema) and the planner keeps (:mod:`kdqp.timing`).

The spline passes through the plan's positions, so no interpolation can keep a limit the
positions themselves rule out: positions whose second differences jump from ``−A`` to
``+A`` (a bang-bang switch between two samples) are passed by no motion within ``±A``, and
the spline's acceleration then rings past the limit by up to about a quarter of it. The
timing modes ``optimal`` and ``scaled`` therefore plan along a timing whose path
acceleration changes continuously (:class:`kdqp.interpolation.SmoothTiming`) and check
the export (:func:`kdqp.timing.export_ratio`). A ``given`` plan whose acceleration runs at
its limit with a sudden change of acceleration can still pass a limit when interpolated:
:func:`check_limits` tells by how much.

Everything here reads the result by attribute (``t``; ``robots[i].name``, ``q``, ``qd``
and, when present, ``qdd`` and ``joint_names``), so it works on a
:class:`kdqp.schemas.PlanResult` with lists or numpy arrays and imports no wire schema.
"""

from __future__ import annotations

import csv
import io
import math
import re
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray

from kdqp.errors import KdqpError, RequestError

Array = NDArray[np.float64]

#: The kinds of limit an export is measured against (:class:`LimitExcess`).
EXCESS_KINDS = ("position", "velocity", "acceleration", "jerk")

#: Message type of the export (ROS 2).
MSGTYPE = "trajectory_msgs/msg/JointTrajectory"


@dataclass(frozen=True)
class RobotSamples:
    """The exported samples of one robot.

    Attributes:
        name: Robot name.
        joint_names: One name per joint (``joint_1…`` when the result has none).
        t: (K,) sample times as exported [s] (:func:`export_times`).
        positions: (K, n) joint positions [rad] or [m].
        velocities: (K, n) velocities at the samples [rad/s] or [m/s].
        accelerations: (K, n) accelerations at the samples [rad/s²] or [m/s²].
    """

    name: str
    joint_names: list[str]
    t: Array
    positions: Array
    velocities: Array
    accelerations: Array


def export_times(t: Array) -> Array:
    """The sample times a controller reads: ``t_0`` plus each ``time_from_start`` rounded
    to the nanosecond (:func:`duration`), read back as ``nanoseconds · 1e-9`` [s] (K,)."""
    t = np.asarray(t, dtype=float).reshape(-1)
    if t.size == 0:
        return t
    return np.asarray(t[0] + np.round((t - t[0]) * 1e9) * 1e-9, dtype=float)


def sample_derivatives(t: Array, q: Array, start_speed: Array | None = None,
                       end_speed: Array | None = None) -> tuple[Array, Array]:
    """Velocities and accelerations at the samples of the C² cubic spline through ``q``.

    Args:
        t: (K,) sample times [s], increasing.
        q: (K, n) positions [rad] or [m].
        start_speed: (n,) velocity at the first sample, or ``None`` (not-a-knot).
        end_speed: (n,) velocity at the last sample, or ``None`` (not-a-knot).

    Returns:
        ``(v, a)``, both (K, n): the spline's first and second derivatives at ``t``.
    """
    from scipy.interpolate import CubicSpline

    t = np.asarray(t, dtype=float).reshape(-1)
    q = np.asarray(q, dtype=float).reshape(t.size, -1)
    if t.size < 2:
        return np.zeros_like(q), np.zeros_like(q)
    if t.size == 2 and (start_speed is None) != (end_speed is None):
        start_speed = end_speed = None  # a line: two points fix no spline end
    ends = tuple("not-a-knot" if v is None else (1, np.asarray(v, dtype=float).reshape(-1))
                 for v in (start_speed, end_speed))
    spline = CubicSpline(t, q, axis=0, bc_type=ends)
    v = np.asarray(spline(t, 1))
    for row, speed in ((0, start_speed), (-1, end_speed)):
        if speed is not None:  # exactly the end condition (the spline rounds it)
            v[row] = speed
    return v, np.asarray(spline(t, 2))


#: An end whose exact speed is below this on every joint is at rest [rad/s] or [m/s] (the
#: planner's rest ends hold about 1e-6, the closure feedback): its exported velocity is 0.
REST_SPEED = 1e-5


def _end_speeds(t: Array, qd: Array, qdd: Any) -> tuple[Array | None, Array | None]:
    """Spline end velocities of a result (module docstring): 0 at a rest end, else
    ``None`` (not-a-knot). Without ``qdd`` both ends are not-a-knot."""
    if qdd is None or t.size < 2:
        return None, None
    first = np.asarray(qdd, dtype=float).reshape(qd.shape)[0]
    h0 = float(t[1] - t[0])
    start_rest = bool(np.all(np.abs(qd[0] - 0.5 * h0 * first)
                             <= 1e-12 * (1.0 + np.abs(qd[0]))))
    end_rest = bool(np.all(np.abs(qd[-1]) <= REST_SPEED))
    zero = np.zeros(qd.shape[1])
    return (zero if start_rest else None), (zero if end_rest else None)


def _pick(result: Any, robot: str | int | None) -> tuple[int, Any]:
    robots = list(result.robots)
    names = [r.name for r in robots]
    if robot is None:
        if len(robots) != 1:
            raise RequestError("robot", f"the plan has {len(robots)} robots; name one of "
                               f"{_listing(names)}")
        return 0, robots[0]
    if isinstance(robot, int) and not isinstance(robot, bool):
        if not 0 <= robot < len(robots):
            raise RequestError("robot", f"index {robot} outside 0..{len(robots) - 1}")
        return robot, robots[robot]
    if robot not in names:
        raise RequestError("robot", f"unknown robot {str(robot)[:60]!r}; the plan has "
                           f"{_listing(names)}")
    return names.index(robot), robots[names.index(robot)]


def _listing(names: Sequence[str]) -> str:
    text = ", ".join(repr(n) for n in names)
    return text if len(text) <= 100 else text[:99] + "…"


def robot_samples(result: Any, robot: str | int | None = None) -> RobotSamples:
    """The exported samples of one robot of a plan.

    Velocities and accelerations are the C² spline's at the exported times
    (:func:`sample_derivatives`, ends from :func:`_end_speeds`). Joint names are the
    result's ``joint_names``, else ``joint_1…joint_n``.

    Args:
        result: A :class:`kdqp.schemas.PlanResult` (lists or arrays).
        robot: Robot name or index; ``None`` when the plan has one robot.

    Raises:
        RequestError: (field ``robot``) unknown robot, or none named among several.
    """
    _, traj = _pick(result, robot)
    t = np.asarray(result.t, dtype=float).reshape(-1)
    q = np.asarray(traj.q, dtype=float).reshape(t.size, -1)
    qd = np.asarray(traj.qd, dtype=float).reshape(q.shape)
    qdd = getattr(traj, "qdd", None)
    if qdd is not None and np.shape(qdd) != q.shape:
        qdd = None
    return samples_of(str(traj.name), getattr(traj, "joint_names", None), t, q, qd, qdd)


def samples_of(name: str, joint_names: Sequence[str] | None, t: Array, q: Array, qd: Array,
               qdd: Any) -> RobotSamples:
    """The exported samples of one robot's trajectory (:func:`robot_samples` of a result).

    Args:
        name: Robot name. joint_names: One per joint, or ``None`` (``joint_1…``).
        t: (K,) sample times [s]. q, qd: (K, n) positions and held speeds.
        qdd: (K, n) accelerations of the held speeds, or ``None`` (both ends then
            not-a-knot).
    """
    v, a = sample_derivatives(export_times(t), q, *_end_speeds(t, qd, qdd))
    names = list(joint_names) if joint_names else []
    if len(names) != q.shape[1]:
        names = [f"joint_{j + 1}" for j in range(q.shape[1])]
    return RobotSamples(name, [str(n) for n in names], export_times(t), q, v, a)


def duration(seconds: float) -> dict[str, int]:
    """``builtin_interfaces/Duration`` of ``seconds`` [s]: ``{"sec", "nanosec"}`` (rounded
    to the nanosecond, ``0 ≤ nanosec < 10⁹``)."""
    sec, nanosec = divmod(round(seconds * 1e9), 1_000_000_000)
    return {"sec": int(sec), "nanosec": int(nanosec)}


def to_joint_trajectory(result: Any, robot: str | int | None = None, *,
                        frame_id: str = "") -> dict[str, Any]:
    """One robot's plan as a ROS 2 ``trajectory_msgs/JointTrajectory`` (plain JSON).

    ``header.stamp`` is zero (a controller starts the trajectory when it receives it);
    ``time_from_start`` counts from the first sample; ``effort`` is empty.

    Args:
        result: A :class:`kdqp.schemas.PlanResult`.
        robot: Robot name or index; ``None`` when the plan has one robot.
        frame_id: ``header.frame_id``.

    Returns:
        ``{"header", "joint_names", "points": [{"positions", "velocities",
        "accelerations", "effort", "time_from_start": {"sec", "nanosec"}}]}``.
    """
    s = robot_samples(result, robot)
    t0 = float(s.t[0]) if s.t.size else 0.0
    points = [{"positions": s.positions[k].tolist(), "velocities": s.velocities[k].tolist(),
               "accelerations": s.accelerations[k].tolist(), "effort": [],
               "time_from_start": duration(float(s.t[k]) - t0)} for k in range(s.t.size)]
    return {"header": {"stamp": {"sec": 0, "nanosec": 0}, "frame_id": frame_id},
            "joint_names": s.joint_names, "points": points}


def to_joint_trajectories(result: Any) -> dict[str, dict[str, Any]]:
    """Every robot's :func:`to_joint_trajectory`, keyed by robot name."""
    return {r.name: to_joint_trajectory(result, i) for i, r in enumerate(result.robots)}


def to_csv(result: Any, robot: str | int | None = None) -> str:
    """One robot's exported samples as CSV.

    Columns ``t, <joint>.q…, <joint>.qd…, <joint>.qdd…`` (the header names the joints);
    ``t`` is the result's first time plus each ``time_from_start`` of
    :func:`to_joint_trajectory` (the times rounded to the nanosecond, :func:`export_times`,
    where the spline's derivatives are taken); ``qd`` and ``qdd`` are the velocities and
    accelerations at the samples (module docstring). Values in shortest round-trip form.

    Args:
        result: A :class:`kdqp.schemas.PlanResult`.
        robot: Robot name or index; ``None`` when the plan has one robot.
    """
    s = robot_samples(result, robot)
    head = io.StringIO()
    csv.writer(head, lineterminator="\n").writerow(
        ["t", *(f"{n}.{col}" for col in ("q", "qd", "qdd") for n in s.joint_names)])
    table = np.column_stack([s.t, s.positions, s.velocities, s.accelerations]).tolist()
    return head.getvalue() + "".join(",".join(map(repr, row)) + "\n" for row in table)


def topic_name(robot: str) -> str:
    """``/<robot>/joint_trajectory``, the robot name made a valid ROS name token
    (characters other than letters, digits and ``_`` become ``_``; a leading digit gets
    a ``_`` in front)."""
    token = re.sub(r"[^A-Za-z0-9_]", "_", robot) or "_"
    if token[0].isdigit():
        token = "_" + token
    return f"/{token}/joint_trajectory"


def _typestore() -> Any:
    try:
        from rosbags.typesys import Stores, get_typestore
    except ImportError:
        raise KdqpError("ROS 2 bags need the rosbags package: pip install 'kdqp[ros]'") from None
    return get_typestore(Stores.ROS2_JAZZY)


def to_ros_message(trajectory: dict[str, Any], typestore: Any | None = None) -> Any:
    """A :func:`to_joint_trajectory` dict as a rosbags ``JointTrajectory`` message object.

    Args:
        trajectory: The plain-JSON trajectory.
        typestore: A rosbags typestore (default: ROS 2 Jazzy's).
    """
    store = _typestore() if typestore is None else typestore
    types = store.types
    Time, Duration = types["builtin_interfaces/msg/Time"], types["builtin_interfaces/msg/Duration"]
    Point = types["trajectory_msgs/msg/JointTrajectoryPoint"]
    head = trajectory["header"]
    header = types["std_msgs/msg/Header"](stamp=Time(**head["stamp"]), frame_id=head["frame_id"])

    def floats(values: Sequence[float]) -> Array:
        return np.asarray(values, dtype=np.float64).reshape(-1)

    points = [Point(positions=floats(p["positions"]), velocities=floats(p["velocities"]),
                    accelerations=floats(p["accelerations"]), effort=floats(p["effort"]),
                    time_from_start=Duration(**p["time_from_start"]))
              for p in trajectory["points"]]
    return types[MSGTYPE](header=header, joint_names=list(trajectory["joint_names"]),
                          points=points)


def from_ros_message(message: Any) -> dict[str, Any]:
    """The plain-JSON trajectory of a rosbags ``JointTrajectory`` message object."""
    head = message.header
    return {"header": {"stamp": {"sec": int(head.stamp.sec), "nanosec": int(head.stamp.nanosec)},
                       "frame_id": str(head.frame_id)},
            "joint_names": [str(n) for n in message.joint_names],
            "points": [{"positions": np.asarray(p.positions).tolist(),
                        "velocities": np.asarray(p.velocities).tolist(),
                        "accelerations": np.asarray(p.accelerations).tolist(),
                        "effort": np.asarray(p.effort).tolist(),
                        "time_from_start": {"sec": int(p.time_from_start.sec),
                                            "nanosec": int(p.time_from_start.nanosec)}}
                       for p in message.points]}


def write_rosbag(result: Any, path: str | Path, *, stamp_ns: int | None = None) -> list[str]:
    """Write a ROS 2 bag with one ``JointTrajectory`` message per robot.

    Topic ``/<robot>/joint_trajectory`` (:func:`topic_name`), CDR, rosbag2 version 8 with
    the sqlite3 storage, ROS 2 Jazzy message definitions; ``ros2 bag play PATH`` sends
    each robot's trajectory once (remap the topic to the controller's, e.g.
    ``--remap /arm/joint_trajectory:=/joint_trajectory_controller/joint_trajectory``).

    Args:
        result: A :class:`kdqp.schemas.PlanResult`.
        path: The bag directory to create (must not exist).
        stamp_ns: Record time of the messages [ns since the epoch] (default: now).

    Returns:
        The topics written, in robot order.

    Raises:
        KdqpError: ``rosbags`` is not installed, or ``path`` exists or cannot be written.
    """
    store = _typestore()
    from rosbags.rosbag2 import Writer

    target = Path(path)
    if target.exists():
        raise KdqpError(f"{str(target)[:100]} exists (a bag is written to a new directory)")
    stamp = time.time_ns() if stamp_ns is None else int(stamp_ns)
    topics = _unique_topics([r.name for r in result.robots])
    try:
        with Writer(target, version=8) as writer:
            for index, topic in enumerate(topics):
                message = to_ros_message(to_joint_trajectory(result, index), store)
                conn = writer.add_connection(topic, MSGTYPE, typestore=store)
                writer.write(conn, stamp, bytes(store.serialize_cdr(message, MSGTYPE)))
    except OSError as exc:
        raise KdqpError(f"cannot write the bag {str(target)[:100]}: "
                        f"{exc.strerror or exc}") from None
    return topics


def _unique_topics(names: Sequence[str]) -> list[str]:
    topics: list[str] = []
    for name in names:
        topic = topic_name(name)
        base, n = topic, 2
        while topic in topics:
            topic = base.replace("/joint_trajectory", f"_{n}/joint_trajectory")
            n += 1
        topics.append(topic)
    return topics


# -- checking an export the way a controller runs it ---------------------------------------


@dataclass(frozen=True)
class JointLimits:
    """Per-joint limits of one robot; ``±inf`` where a joint has none.

    Attributes:
        lower, upper: (n,) position limits [rad] or [m].
        max_velocity: (n,) speed limits [rad/s] or [m/s].
        max_acceleration: (n,) acceleration limits [rad/s²] or [m/s²].
        max_jerk: (n,) jerk limits [rad/s³] or [m/s³]; ``None``: none.
    """

    lower: Array
    upper: Array
    max_velocity: Array
    max_acceleration: Array
    max_jerk: Array | None = None

    @classmethod
    def of(cls, robot: Any) -> JointLimits:
        """The limits of a :class:`kdqp.robot.Robot` (``problem.system.robots[i]``)."""
        n = len(robot.lower)

        def get(name: str, default: float) -> Array:
            value = getattr(robot, name, None)
            return np.full(n, default) if value is None else np.asarray(value, dtype=float)

        return cls(get("lower", -math.inf), get("upper", math.inf),
                   get("max_velocity", math.inf), get("max_acceleration", math.inf),
                   get("max_jerk", math.inf))


@dataclass(frozen=True)
class LimitExcess:
    """Largest relative excess of an interpolated trajectory over its limits (0: within).

    Attributes:
        position: ``max(lower − q, q − upper) / (upper − lower)`` (joints with both limits).
        velocity: ``(|q̇| − max_velocity) / max_velocity``.
        acceleration: ``(|q̈| − max_acceleration) / max_acceleration``.
        jerk: ``(|q⃛| − max_jerk) / max_jerk`` inside the intervals (0 without limits).
        worst: Per quantity, ``(joint index, time [s])`` of the largest value.
    """

    position: float
    velocity: float
    acceleration: float
    jerk: float = 0.0
    worst: dict[str, tuple[int, float]] = field(default_factory=dict)

    @property
    def ratio(self) -> float:
        """The largest of ``1 +`` each excess: how far past its limits the motion runs."""
        return 1.0 + max(self.position, self.velocity, self.acceleration, self.jerk)

    def figures(self) -> dict[str, float]:
        """The four excesses by kind (``diagnostics.export_excess``)."""
        return {kind: float(getattr(self, kind)) for kind in EXCESS_KINDS}

    @classmethod
    def from_figures(cls, figures: dict[str, float]) -> LimitExcess:
        """The excess of :meth:`figures` (without ``worst``)."""
        position, velocity, acceleration, jerk = (float(figures[k]) for k in EXCESS_KINDS)
        return cls(position, velocity, acceleration, jerk)


def _point_times(points: Sequence[dict[str, Any]]) -> Array:
    """``time_from_start`` of the points as a controller reads it [s] (K,)."""
    ns = [p["time_from_start"]["sec"] * 1_000_000_000 + p["time_from_start"]["nanosec"]
          for p in points]
    return np.asarray(ns, dtype=float) * 1e-9


def interpolants(points: Sequence[dict[str, Any]]) -> list[Any]:
    """The piecewise polynomials a ROS controller runs through ``points``, one per joint.

    Cubic Hermite on positions and velocities, or quintic Hermite when every point has
    accelerations (as ros2_control's ``joint_trajectory_controller`` interpolates).

    Args:
        points: JointTrajectory points (:func:`to_joint_trajectory`'s ``points``), ≥ 2.

    Returns:
        scipy ``PPoly`` per joint, over the points' ``time_from_start`` [s].
    """
    from scipy.interpolate import CubicHermiteSpline, PPoly

    t = _point_times(points)
    q = np.array([p["positions"] for p in points], dtype=float)
    v = np.array([p["velocities"] for p in points], dtype=float)
    if all(len(p.get("accelerations") or []) == q.shape[1] for p in points):
        a = np.array([p["accelerations"] for p in points], dtype=float)
        return [PPoly(_quintic_coefficients(np.diff(t), q[:, j], v[:, j], a[:, j]), t)
                for j in range(q.shape[1])]
    return [CubicHermiteSpline(t, q[:, j], v[:, j]) for j in range(q.shape[1])]


def _quintic_coefficients(h: Array, q: Array, v: Array, a: Array) -> Array:
    """scipy ``PPoly`` coefficients (6 × intervals, highest power first, in ``t − t_k``)
    of the quintic Hermite pieces through ``q, v, a`` at both ends of each interval."""
    q0, q1, v0, v1, a0, a1 = q[:-1], q[1:], v[:-1] * h, v[1:] * h, a[:-1] * h * h, a[1:] * h * h
    gap = q1 - q0
    # the pieces in x = (t − t_k) / h: q0 + v0 x + a0/2 x² + c3 x³ + c4 x⁴ + c5 x⁵
    c3 = 10.0 * gap - 6.0 * v0 - 4.0 * v1 - 1.5 * a0 + 0.5 * a1
    c4 = -15.0 * gap + 8.0 * v0 + 7.0 * v1 + 1.5 * a0 - a1
    c5 = 6.0 * gap - 3.0 * v0 - 3.0 * v1 - 0.5 * a0 + 0.5 * a1
    powers = [c5 / h**5, c4 / h**4, c3 / h**3, 0.5 * a0 / (h * h), v0 / h, q0]
    return np.vstack(powers)


def interpolate(points: Sequence[dict[str, Any]], times: Array) -> tuple[Array, Array, Array]:
    """Evaluate the trajectory a ROS controller runs through ``points``
    (:func:`interpolants`) at ``times`` (M,) within the points' span [s].

    Returns:
        ``(q, q̇, q̈)``, each (M, n).
    """
    pieces = interpolants(points)
    cols = [np.column_stack([p(times, nu) for p in pieces]) for nu in range(3)]
    return cols[0], cols[1], cols[2]


def _extrema(poly: Any, dense: Array) -> Array:
    """``dense`` and every interior critical point of ``poly`` and its first three
    derivatives (the extrema of position, speed, acceleration and jerk) [s]."""
    found = [dense]
    for nu in range(1, 5):
        deriv = poly.derivative(nu)
        if deriv.c.shape[0] == 0 or not np.any(deriv.c):
            continue
        roots = np.asarray(deriv.roots(discontinuity=False, extrapolate=False))
        found.append(roots[np.isfinite(roots)])
    return np.concatenate(found)


def _values(poly: Any, nu: int, times: Array) -> Array:
    """Derivative ``nu`` of ``poly`` at ``times``, whose last ``m`` entries are the knots
    ``x[1:]`` read as *left* limits (each piece at its own right end, where the
    interpolant's higher derivatives may jump)."""
    deriv = poly.derivative(nu) if nu else poly
    m = poly.x.size - 1
    h = np.diff(poly.x)
    powers = h[None, :] ** np.arange(deriv.c.shape[0] - 1, -1, -1)[:, None]
    left = np.sum(deriv.c * powers, axis=0) if deriv.c.shape[0] else np.zeros(m)
    return np.concatenate([np.asarray(deriv(times[:-m])), left])


def check_limits(points: Sequence[dict[str, Any]], limits: JointLimits, *,
                 per_step: int = 24) -> LimitExcess:
    """Interpolate exported points like a controller and measure the limits, at
    ``per_step + 1`` evenly spread times per interval and at every interval's analytic
    extrema of position, speed, acceleration and jerk (so the figures are the peaks).

    Args:
        points: JointTrajectory points (≥ 2).
        limits: The robot's limits.
        per_step: Evaluations per interval between points (ends included).

    Returns:
        The largest relative excess over position, speed, acceleration and jerk limits
        (jerk inside the intervals, where the interpolant has one).
    """
    t = _point_times(points)
    u = np.linspace(0.0, 1.0, per_step + 1)
    dense = (t[:-1, None] + np.diff(t)[:, None] * u[None, :]).reshape(-1)
    jerk_limit = (np.full(len(limits.lower), math.inf) if limits.max_jerk is None
                  else limits.max_jerk)
    figures = {"position": 0.0, "velocity": 0.0, "acceleration": 0.0, "jerk": 0.0}
    worst = {name: (0, float(t[0])) for name in figures}
    for j, poly in enumerate(interpolants(points)):
        times = np.concatenate([np.clip(_extrema(poly, dense), t[0], t[-1]), t[1:]])
        width = limits.upper[j] - limits.lower[j]
        bounds = [width, limits.max_velocity[j], limits.max_acceleration[j], jerk_limit[j]]
        for nu, name in enumerate(figures):
            if not np.isfinite(bounds[nu]):
                continue
            values = _values(poly, nu, times)
            if nu == 0:
                rel = np.maximum(limits.lower[j] - values, values - limits.upper[j]) / width
            else:
                rel = (np.abs(values) - bounds[nu]) / bounds[nu]
            k = int(np.argmax(rel))
            if rel[k] > figures[name]:
                figures[name], worst[name] = float(rel[k]), (j, float(times[k]))
    return LimitExcess(figures["position"], figures["velocity"], figures["acceleration"],
                       figures["jerk"], worst)


def _hermite_pieces(t: Array, q: Array, v: Array) -> tuple[Array, Array, Array]:
    """Interval lengths (K−1, 1) and the coefficients ``c2, c3`` (K−1, n) of the cubic
    Hermite pieces ``q_k + v_k τ + c2 τ² + c3 τ³`` through ``(q, v)`` at times ``t``."""
    h = np.diff(t)[:, None]
    slope = np.diff(q, axis=0) / h
    c2 = (3.0 * slope - 2.0 * v[:-1] - v[1:]) / h
    c3 = (v[:-1] + v[1:] - 2.0 * slope) / (h * h)
    return h, c2, c3


def _inside(tau: Array, h: Array) -> NDArray[np.bool_]:
    """Where a piece's critical point ``τ`` lies strictly inside its interval (0, h)."""
    return np.isfinite(tau) & (tau > 0.0) & (tau < h)


def _piece_peaks(h: Array, q: Array, v: Array, c2: Array, c3: Array
                 ) -> tuple[list[Array], list[Array], list[Array], Array]:
    """Candidate positions and speeds of the pieces (each (K−1, n); the piece's start
    value where a piece has no such critical point), the accelerations at both ends and
    the jerk of each piece."""
    q0, v0 = q[:-1], v[:-1]
    with np.errstate(divide="ignore", invalid="ignore"):
        tau_v = -c2 / (3.0 * c3)  # speed extremum (acceleration zero)
        disc = np.sqrt(c2 * c2 - 3.0 * c3 * v0)
        roots = [(-c2 + disc) / (3.0 * c3), (-c2 - disc) / (3.0 * c3),
                 np.where(c3 == 0.0, -v0 / (2.0 * c2), np.nan)]
        # (evaluated everywhere, kept inside the pieces only)
        speeds = [np.where(_inside(tau_v, h), v0 + tau_v * (2.0 * c2 + 3.0 * c3 * tau_v),
                           v0)]
        positions = [np.where(_inside(r, h), q0 + r * (v0 + r * (c2 + r * c3)), q0)
                     for r in roots]
    accels = [2.0 * c2, 2.0 * c2 + 6.0 * c3 * h]
    return positions, speeds, accels, 6.0 * c3


def _largest(arrays: list[Array], relative: Callable[[Array], Array], t: Array
             ) -> tuple[float, tuple[int, float]]:
    """The largest of ``relative(x)`` over the arrays (0 if none is positive), and its
    ``(joint, time)``: a sample's, or the start of an interval's."""
    best, place = 0.0, (0, float(t[0]))
    for values in arrays:
        rel = relative(values)
        if rel.size == 0:
            continue
        k = np.unravel_index(int(np.argmax(rel)), rel.shape)
        if rel[k] > best:
            best, place = float(rel[k]), (int(k[-1]), float(t[k[0]]))
    return best, place


def worst_excess(excesses: Sequence[LimitExcess]) -> LimitExcess:
    """The largest figure of each kind among ``excesses`` (zeros for none)."""
    return LimitExcess.from_figures({kind: max((float(getattr(e, kind)) for e in excesses),
                                               default=0.0) for kind in EXCESS_KINDS})


def samples_excess(samples: Sequence[RobotSamples], limits: Sequence[JointLimits]
                   ) -> LimitExcess:
    """The largest excess of each kind of the robots' exports (:func:`spline_excess` of
    each robot's samples against its limits; robots with fewer than 2 samples count 0)."""
    return worst_excess([spline_excess(s.t, s.positions, s.velocities, lim)
                         for s, lim in zip(samples, limits, strict=True) if s.t.size >= 2])


def spline_excess(t: Array, q: Array, v: Array, limits: JointLimits) -> LimitExcess:
    """The excess of :func:`check_limits` computed in closed form for samples whose
    interpolation is the cubic through positions and velocities (the exported C² spline:
    :func:`robot_samples`, whose quintic is the same cubic): a piece's acceleration is
    linear (peaks at its ends), its jerk constant, its speed peaks at the ends or where the
    acceleration is zero, its position where the speed is zero.

    Args:
        t: (K,) sample times [s] (≥ 2), e.g. :attr:`RobotSamples.t`.
        q, v: (K, n) positions and velocities at them.
        limits: The robot's limits.

    Returns:
        The figures of :func:`check_limits` (to rounding); ``worst`` gives the sample, or
        the start of the interval, where each peaks.
    """
    h, c2, c3 = _hermite_pieces(t, q, v)
    positions, speeds, accels, jerk = _piece_peaks(h, q, v, c2, c3)
    bounded = np.isfinite(limits.upper - limits.lower)
    lower, upper = limits.lower[bounded], limits.upper[bounded]
    jerk_limit = (np.full(q.shape[1], math.inf) if limits.max_jerk is None
                  else limits.max_jerk)

    def position(x: Array) -> Array:
        x = x[:, bounded]
        return np.maximum(lower - x, x - upper) / (upper - lower)

    def over(limit: Array) -> Callable[[Array], Array]:
        cols = np.isfinite(limit)
        scale = 1.0 / limit[cols]
        return lambda x: np.abs(x[:, cols]) * scale - 1.0

    figures = {"position": _largest([q, *positions], position, t),
               "velocity": _largest([v, *speeds], over(limits.max_velocity), t),
               "acceleration": _largest(accels, over(limits.max_acceleration), t),
               "jerk": _largest([jerk], over(jerk_limit), t)}
    return LimitExcess(figures["position"][0], figures["velocity"][0],
                       figures["acceleration"][0], figures["jerk"][0],
                       {name: place for name, (_, place) in figures.items()})


__all__ = [
    "MSGTYPE", "REST_SPEED", "JointLimits", "LimitExcess", "RobotSamples", "check_limits",
    "duration", "export_times", "from_ros_message", "interpolants", "interpolate",
    "robot_samples", "sample_derivatives", "samples_excess", "samples_of", "spline_excess",
    "to_csv",
    "to_joint_trajectories", "to_joint_trajectory", "to_ros_message", "topic_name",
    "worst_excess", "write_rosbag",
]
