"""Controller-ready export of a plan: ROS 2 ``JointTrajectory`` (plain JSON), CSV, ROS 2 bag.

Sample semantics
================

kdqp's ``qd[k]`` (``k < K−1``) is the speed *held* over ``[t_k, t_{k+1})``, so
``q[k+1] = q[k] + h_k qd[k]`` with ``h_k = t_{k+1} − t_k``: it is the mean speed of the
step, the exact speed at the step's middle for any motion of constant acceleration. A
controller wants the state *at* each sample, so every export carries, per sample ``k``:

* position ``q_k = q[k]``;
* velocity ``v_k = (h_k qd[k−1] + h_{k−1} qd[k]) / (h_{k−1} + h_k)`` (interior samples;
  ``½(qd[k−1] + qd[k])`` on a uniform grid);
* acceleration ``a_k = (qd[k] − qd[k−1]) / (½(h_{k−1} + h_k))`` (interior samples).

The result's ``qdd`` is this acceleration, with its own end rows: ``qdd[0] = qd[0]/(½ h_0)``
when the task starts at rest (else 0) and ``qdd[K−1] = (qd[K−1] − qd[K−2])/(½ h_{K−2})``
from the end's exact speed ``qd[K−1]``. The export takes the accelerations from ``qdd``
and every velocity from ``v_k = qd[k] − ½ h_k a_k`` (``v_{K−1} = qd[K−2] + ½ h_{K−2}
a_{K−1}``): the interior formula above, ``v_0 = 0`` from rest or the first held speed,
and ``v_{K−1} = qd[K−1]``, the end's exact speed (0 when the task ends at rest).

For a result without ``qdd`` (older results, or hand-made ones) the ends are estimated
instead: the velocity of the parabola through the first (last) three samples,
``v_0 = qd[0] − ½ h_0 a_1`` and ``v_{K−1} = qd[K−2] + ½ h_{K−2} a_{K−2}``, limited to lie
between 0 and the adjacent held speed (0 from rest, never more than a speed the plan held),
with the half-step accelerations ``a_0 = (qd[0] − v_0)/(½ h_0)`` and
``a_{K−1} = (v_{K−1} − qd[K−2])/(½ h_{K−2})`` (``a_1`` and ``a_{K−2}`` on a parabola).

With these, ``v_k = qd[k] − ½ h_k a_k`` and ``v_{k+1} = qd[k] + ½ h_k a_{k+1}`` on every
step ``k``, and the samples of a motion of piecewise-constant acceleration lie exactly on its
parabolas: a controller interpolating cubically (positions and velocities) or quintically
(with accelerations) between the samples reproduces a constant-acceleration stretch
exactly, and every exported velocity but the end's exact speed lies between speeds the plan
held. Where the motion's
acceleration switches from ``α`` to ``β`` at a sample, that sample gets the mean
acceleration ``½(α + β)`` and a velocity ``¼ h (β − α)`` off the motion's. Where the
exported acceleration changes (``a_k ≠ a_{k+1}``), the interpolated speed on step ``k``
leaves the straight line from ``v_k`` to ``v_{k+1}`` by at most ``C h_k |a_k − a_{k+1}|``
(``C`` = 3/8 cubic, 7/16 quintic), so it can pass a speed limit by that much: when the held
speeds reach a limit with a last rise ``Δ = qd[k] − qd[k−1]`` and stay there, the cubic
passes the limit by ``Δ/6`` (the quintic by 0.21 ``Δ``); for a plan accelerating at
15 rad/s² with ``h`` = 0.01 s into a 2.5 rad/s limit, 1 %.
The interpolated *acceleration* on step ``k`` spans ``2a_k − a_{k+1}`` to ``2a_{k+1} − a_k``
(cubic) or passes ``a_k``, ``a_{k+1}`` by up to 1.27 ``|a_k − a_{k+1}|`` (quintic): where a
plan's acceleration jumps, a controller's interpolation exceeds it by about the jump (a
time-optimal plan switching between ± the limit: up to about twice the limit).
:func:`check_limits` measures all of this on an export.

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
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray

from kdqp.errors import KdqpError, RequestError

Array = NDArray[np.float64]

#: Message type of the export (ROS 2).
MSGTYPE = "trajectory_msgs/msg/JointTrajectory"


@dataclass(frozen=True)
class RobotSamples:
    """The exported samples of one robot.

    Attributes:
        name: Robot name.
        joint_names: One name per joint (``joint_1…`` when the result has none).
        t: (K,) sample times [s].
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


def sample_derivatives(t: Array, qd: Array, qdd: Array | None = None) -> tuple[Array, Array]:
    """Velocities and accelerations at the samples from the held speeds (module docstring).

    Args:
        t: (K,) sample times [s], increasing.
        qd: (K, n) kdqp speeds, row ``k`` held over ``[t_k, t_{k+1})``, the last row the
            end's exact speed.
        qdd: (K, n) the result's accelerations, or ``None`` to estimate the ends.

    Returns:
        ``(v, a)``, both (K, n).
    """
    t = np.asarray(t, dtype=float)
    qd = np.asarray(qd, dtype=float).reshape(t.size, -1)
    if t.size < 2:
        return np.zeros_like(qd), np.zeros_like(qd)
    u, h = qd[:-1], np.diff(t)[:, None]
    if qdd is not None:
        a = np.array(qdd, dtype=float).reshape(qd.shape)
        return np.vstack([u - 0.5 * h * a[:-1], u[-1:] + 0.5 * h[-1:] * a[-1:]]), a
    v, a = np.zeros_like(qd), np.zeros_like(qd)
    if t.size > 2:
        span = h[:-1] + h[1:]
        v[1:-1] = (h[1:] * u[:-1] + h[:-1] * u[1:]) / span
        a[1:-1] = (u[1:] - u[:-1]) / (0.5 * span)
    first = a[1] if t.size > 2 else np.zeros_like(u[0])
    last = a[-2] if t.size > 2 else np.zeros_like(u[0])
    v[0] = _between_rest_and(u[0] - 0.5 * h[0] * first, u[0])
    v[-1] = _between_rest_and(u[-1] + 0.5 * h[-1] * last, u[-1])
    a[0] = (u[0] - v[0]) / (0.5 * h[0])
    a[-1] = (v[-1] - u[-1]) / (0.5 * h[-1])
    return v, a


def _between_rest_and(value: Array, held: Array) -> Array:
    """``value`` limited to the interval between 0 and ``held`` (per joint)."""
    return np.clip(value, np.minimum(held, 0.0), np.maximum(held, 0.0))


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

    Accelerations are the result's ``qdd`` and velocities follow from them and ``qd``
    (:func:`sample_derivatives`; without ``qdd`` the ends are estimated). Joint names are
    the result's ``joint_names``, else ``joint_1…joint_n``.

    Args:
        result: A :class:`kdqp.schemas.PlanResult` (lists or arrays).
        robot: Robot name or index; ``None`` when the plan has one robot.

    Raises:
        RequestError: (field ``robot``) unknown robot, or none named among several.
    """
    _, traj = _pick(result, robot)
    t = np.asarray(result.t, dtype=float).reshape(-1)
    q = np.asarray(traj.q, dtype=float).reshape(t.size, -1)
    qdd = getattr(traj, "qdd", None)
    if qdd is not None and np.shape(qdd) != q.shape:
        qdd = None
    v, a = sample_derivatives(t, np.asarray(traj.qd, dtype=float).reshape(q.shape), qdd)
    names = getattr(traj, "joint_names", None)
    if not names or len(names) != q.shape[1]:
        names = [f"joint_{j + 1}" for j in range(q.shape[1])]
    return RobotSamples(str(traj.name), [str(n) for n in names], t, q, v, a)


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
    ``qd`` and ``qdd`` are the velocities and accelerations at the samples (module
    docstring), as in :func:`to_joint_trajectory`. Values in shortest round-trip form.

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
    """

    lower: Array
    upper: Array
    max_velocity: Array
    max_acceleration: Array

    @classmethod
    def of(cls, robot: Any) -> JointLimits:
        """The limits of a :class:`kdqp.robot.Robot` (``problem.system.robots[i]``)."""
        n = len(robot.lower)

        def get(name: str, default: float) -> Array:
            value = getattr(robot, name, None)
            return np.full(n, default) if value is None else np.asarray(value, dtype=float)

        return cls(get("lower", -math.inf), get("upper", math.inf),
                   get("max_velocity", math.inf), get("max_acceleration", math.inf))


@dataclass(frozen=True)
class LimitExcess:
    """Largest relative excess of an interpolated trajectory over its limits (0: within).

    Attributes:
        position: ``max(lower − q, q − upper) / (upper − lower)`` (joints with both limits).
        velocity: ``(|q̇| − max_velocity) / max_velocity``.
        acceleration: ``(|q̈| − max_acceleration) / max_acceleration``.
        worst: Per quantity, ``(joint index, time [s])`` of the largest value.
    """

    position: float
    velocity: float
    acceleration: float
    worst: dict[str, tuple[int, float]] = field(default_factory=dict)


def interpolate(points: Sequence[dict[str, Any]], times: Array) -> tuple[Array, Array, Array]:
    """Evaluate the trajectory a ROS controller runs through ``points``.

    Cubic Hermite on positions and velocities, or quintic Hermite when every point has
    accelerations (as ros2_control's ``joint_trajectory_controller`` interpolates).

    Args:
        points: JointTrajectory points (:func:`to_joint_trajectory`'s ``points``), ≥ 2.
        times: (M,) times from start [s] within the points' span.

    Returns:
        ``(q, q̇, q̈)``, each (M, n).
    """
    from scipy.interpolate import BPoly, CubicHermiteSpline

    t = np.array([p["time_from_start"]["sec"] + 1e-9 * p["time_from_start"]["nanosec"]
                  for p in points])
    q = np.array([p["positions"] for p in points], dtype=float)
    v = np.array([p["velocities"] for p in points], dtype=float)
    if all(len(p.get("accelerations") or []) == q.shape[1] for p in points):
        a = np.array([p["accelerations"] for p in points], dtype=float)
        splines = [BPoly.from_derivatives(t, np.stack([q[:, j], v[:, j], a[:, j]], axis=1))
                   for j in range(q.shape[1])]
        cols = [[s(times, nu) for s in splines] for nu in range(3)]
        return tuple(np.column_stack(c) for c in cols)  # type: ignore[return-value]
    cubic = CubicHermiteSpline(t, q, v, axis=0)
    return cubic(times), cubic(times, 1), cubic(times, 2)


def check_limits(points: Sequence[dict[str, Any]], limits: JointLimits, *,
                 per_step: int = 24) -> LimitExcess:
    """Interpolate exported points like a controller, densely, and measure the limits.

    Args:
        points: JointTrajectory points (≥ 2).
        limits: The robot's limits.
        per_step: Evaluations per interval between points (ends included).

    Returns:
        The largest relative excess over position, speed and acceleration limits.
    """
    t = np.array([p["time_from_start"]["sec"] + 1e-9 * p["time_from_start"]["nanosec"]
                  for p in points])
    s = np.linspace(0.0, 1.0, per_step + 1)
    dense = (t[:-1, None] + np.diff(t)[:, None] * s[None, :]).reshape(-1)
    q, qd, qdd = interpolate(points, dense)
    with np.errstate(invalid="ignore", divide="ignore"):
        width = limits.upper - limits.lower
        pos = np.maximum(limits.lower - q, q - limits.upper) / width
        pos = np.where(np.isfinite(width), pos, -np.inf)
        vel = (np.abs(qd) - limits.max_velocity) / limits.max_velocity
        acc = (np.abs(qdd) - limits.max_acceleration) / limits.max_acceleration
    figures, worst = {}, {}
    for name, rel in (("position", pos), ("velocity", vel), ("acceleration", acc)):
        rel = np.nan_to_num(rel, nan=-np.inf)
        k, j = np.unravel_index(int(np.argmax(rel)), rel.shape)
        figures[name] = max(float(rel[k, j]), 0.0)
        worst[name] = (int(j), float(dense[k]))
    return LimitExcess(figures["position"], figures["velocity"], figures["acceleration"], worst)


__all__ = [
    "MSGTYPE", "JointLimits", "LimitExcess", "RobotSamples", "check_limits", "duration",
    "from_ros_message", "interpolate", "robot_samples", "sample_derivatives", "to_csv",
    "to_joint_trajectories", "to_joint_trajectory", "to_ros_message", "topic_name",
    "write_rosbag",
]
