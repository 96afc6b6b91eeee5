"""An independent oracle for planner tests.

It checks a result against its request without the planner: forward kinematics of the
returned joint values by the product of exponentials of :mod:`kdqp.se3` only (not
:mod:`kdqp.robot`), against the requested trajectory evaluated with scipy directly (not
:mod:`kdqp.interpolation`), at every returned sample. Carry tasks give each tool's
desired pose as ``object(t) · tool_in_object``; track tasks the tool trajectory itself.
"""

from __future__ import annotations

from typing import Any

import numpy as np
from scipy.interpolate import CubicSpline
from scipy.spatial.transform import Rotation, RotationSpline

from kdqp.se3 import pose_from, prismatic_screw, revolute_screw, rotation_angle, screw_displacement

_BC = {"not-a-knot": "not-a-knot", "clamped": "clamped", "natural": "natural"}


def _pose(doc: dict[str, Any] | None) -> np.ndarray:
    doc = doc or {}
    return pose_from(doc.get("position", [0.0, 0.0, 0.0]), doc.get("quat_xyzw", [0, 0, 0, 1]))


def tool_in_world(robot: dict[str, Any], q: np.ndarray) -> np.ndarray:
    """Tool pose of a Table-1 robot entry at joint values ``q`` (n,): ``base · Π exp($_j q_j)
    · tool`` with the screws in the base frame at ``q = 0``."""
    pose = _pose(robot.get("base"))
    for joint, value in zip(robot["joints"], q, strict=True):
        if joint["type"] == "prismatic":
            screw = prismatic_screw(joint["axis"])
        else:
            screw = revolute_screw(joint["axis"], joint.get("point", [0, 0, 0]),
                                   joint.get("pitch", 0.0))
        pose = pose @ screw_displacement(screw, float(value))
    return pose @ _pose(robot.get("tool"))


def _clamp_warp(t: np.ndarray, times: np.ndarray) -> np.ndarray:
    """A clamped trajectory's rotation time: on the first and last waypoint intervals the
    blend ``6u³ − 8u⁴ + 3u⁵`` brings the turn to rest at the ends (README, trajectories)."""
    out = times.copy()
    for a, b, sign in ((t[0], t[1], 1.0), (t[-1], t[-2], -1.0)):
        inside = (times - a) * sign < (b - a) * sign
        u = (times[inside] - a) / (b - a)
        out[inside] = a + (b - a) * (6 * u**3 - 8 * u**4 + 3 * u**5)
    return out


def trajectory_at(spec: dict[str, Any], times: np.ndarray) -> np.ndarray:
    """Poses of a request trajectory at ``times`` (K×4×4), by scipy's splines."""
    t = np.asarray(spec["times"], dtype=float)
    poses = [_pose(p) for p in spec["poses"]]
    positions = CubicSpline(t, [p[:3, 3] for p in poses],
                            bc_type=_BC[spec.get("boundary", "not-a-knot")])(times)
    spline = RotationSpline(t, Rotation.from_matrix([p[:3, :3] for p in poses]))
    rotations = spline(_clamp_warp(t, np.asarray(times, dtype=float))
                       if spec.get("boundary") == "clamped" else times)
    out = np.tile(np.eye(4), (times.size, 1, 1))
    out[:, :3, :3] = rotations.as_matrix()
    out[:, :3, 3] = positions
    return out


def _desired(request: dict[str, Any], times: np.ndarray) -> dict[str, np.ndarray]:
    task = request["task"]
    if task["kind"] == "carry":
        obj = trajectory_at(task["trajectory"], times)
        return {g["robot"]: obj @ _pose(g.get("tool_in_object")) for g in task["grasps"]}
    return {t["robot"]: trajectory_at(t["trajectory"], times) for t in task["tools"]}


def task_errors(request: dict[str, Any], result: Any, *, spin_free: bool = False
                ) -> tuple[float, float]:
    """Largest position [m] and rotation [rad] error of any tool at any returned sample.

    Planar requests compare in-plane components only (``x, y`` and the turn about ``z``).
    ``spin_free``: the tool may turn about its own ``z`` axis (a free ``Rz``): the rotation
    error is the angle between the desired and the actual ``z`` axes.
    """
    times = np.asarray(result.t, dtype=float)
    desired = _desired(request, times)
    planar = request.get("space") == "planar"
    robots = {r["name"]: r for r in request["robots"]}
    worst_m = worst_rad = 0.0
    for traj in result.robots:
        q = np.asarray(traj.q, dtype=float)
        for k in range(times.size):
            actual = tool_in_world(robots[traj.name], q[k])
            goal = desired[traj.name][k]
            rel = goal[:3, :3].T @ actual[:3, :3]
            if planar:
                dist = float(np.linalg.norm(goal[:2, 3] - actual[:2, 3]))
                ang = abs(float(np.arctan2(rel[1, 0], rel[0, 0])))
            else:
                dist = float(np.linalg.norm(goal[:3, 3] - actual[:3, 3]))
                ang = float(np.arccos(np.clip(rel[2, 2], -1.0, 1.0))) if spin_free \
                    else float(rotation_angle(rel))
            worst_m, worst_rad = max(worst_m, dist), max(worst_rad, ang)
    return worst_m, worst_rad


def speeds_integrate(result: Any) -> float:
    """Largest ``|q[k+1] − q[k] − (t[k+1] − t[k]) qd[k]|`` of the returned samples."""
    t = np.asarray(result.t, dtype=float)
    worst = 0.0
    for traj in result.robots:
        q, qd = np.asarray(traj.q, dtype=float), np.asarray(traj.qd, dtype=float)
        if t.size > 1:
            gap = q[1:] - q[:-1] - np.diff(t)[:, None] * qd[:-1]
            worst = max(worst, float(np.abs(gap).max()))
    return worst


def limit_excess(request: dict[str, Any], result: Any, *, at_rest: bool = False
                 ) -> dict[str, float]:
    """Largest relative excess of the returned motion over the request's joint limits.

    Speeds, accelerations and jerks are recomputed from ``q`` and ``t`` alone by finite
    differences: held speeds ``v_k = (q_{k+1} − q_k)/h_k``; accelerations between the
    middles of consecutive steps, ``(v_k − v_{k−1}) / ((h_{k−1} + h_k)/2)`` (from rest:
    ``v_0 / (h_0/2)``); jerks the same difference of those. Returns ``{"position",
    "speed", "acceleration", "jerk"}``: ``max(|x| / limit) − 1`` (≤ 0 within the limits).
    """
    t = np.asarray(result.t, dtype=float)
    h = np.diff(t)
    worst = {"position": -1.0, "speed": -1.0, "acceleration": -1.0, "jerk": -1.0}
    specs = {r["name"]: r for r in request["robots"]}
    for traj in result.robots:
        q = np.asarray(traj.q, dtype=float)
        joints = specs[traj.name]["joints"]
        v = np.diff(q, axis=0) / h[:, None]
        spacing = 0.5 * (h[:-1] + h[1:])[:, None]  # between the middles of steps k−1, k
        a = np.diff(v, axis=0) / spacing
        if at_rest:  # from a point at rest to the middle of the first step
            spacing = np.vstack([[[0.5 * h[0]]], spacing])
            a = np.vstack([v[:1] / spacing[0], a])
        jerk = np.diff(a, axis=0) / spacing[1:]
        for j, joint in enumerate(joints):
            for key, values in (("speed", v), ("acceleration", a), ("jerk", jerk)):
                limit = joint.get({"speed": "max_velocity", "acceleration": "max_acceleration",
                                   "jerk": "max_jerk"}[key])
                if limit is not None and values.size:
                    worst[key] = max(worst[key], float(np.abs(values[:, j]).max()) / limit - 1)
            lo, hi = joint.get("lower"), joint.get("upper")
            if lo is not None:
                worst["position"] = max(worst["position"], float((lo - q[:, j]).max()))
            if hi is not None:
                worst["position"] = max(worst["position"], float((q[:, j] - hi).max()))
    return worst


# -- a controller's interpolation of exported JointTrajectory points ---------------------------
def _hermite_inverse(order: int) -> np.ndarray:
    """Inverse of the map from ascending power coefficients on x ∈ [0, 1] to the values of
    the first ``order`` derivatives (0 included) at x = 0 and x = 1."""
    degree = 2 * order - 1
    rows = []
    for x in (0.0, 1.0):
        for nu in range(order):
            rows.append([float(np.prod(np.arange(i - nu + 1, i + 1))) * x ** (i - nu)
                         if i >= nu else 0.0 for i in range(degree + 1)])
    return np.linalg.inv(np.array(rows))


def _real_roots_in_unit(coeffs: np.ndarray) -> np.ndarray:
    """Real roots in [0, 1] of polynomials with ascending coefficients (M × (d+1)), as an
    M × d array padded with NaN (batched companion-matrix eigenvalues)."""
    m, d = coeffs.shape[0], coeffs.shape[1] - 1
    if d < 1:
        return np.full((m, 0), np.nan)
    lead = coeffs[:, -1].copy()
    scale = np.abs(coeffs).max(axis=1) + 1e-300
    lead = np.where(np.abs(lead) <= 1e-15 * scale, 1e-15 * scale, lead)
    companion = np.zeros((m, d, d))
    companion[:, 1:, :-1] = np.eye(d - 1)
    companion[:, :, -1] = -coeffs[:, :-1] / lead[:, None]
    roots = np.linalg.eigvals(companion)
    real = (np.abs(roots.imag) <= 1e-9) & (roots.real >= 0.0) & (roots.real <= 1.0)
    return np.where(real, roots.real, np.nan)


def interpolation_excess(points: list[dict[str, Any]], joints: list[dict[str, Any]], *,
                         quintic: bool, per_step: int = 20) -> dict[str, float]:
    """Largest relative excess over the joints' limits of the motion a ROS controller runs
    through JointTrajectory points: per interval, the cubic Hermite polynomial on positions
    and velocities, or the quintic one with accelerations, built here from its boundary
    values (power basis, not scipy's splines), evaluated at ``per_step + 1`` evenly spread
    times and at the real roots of its first four derivatives (the analytic extrema of
    position, speed, acceleration and jerk).

    Returns ``{"position", "speed", "acceleration", "jerk"}``: ``max(|x| / limit) − 1``
    (position: distance outside ``[lower, upper]`` over the range); jerk only ``quintic``.
    """
    t = np.array([p["time_from_start"]["sec"] + 1e-9 * p["time_from_start"]["nanosec"]
                  for p in points])
    h = np.diff(t)
    order = 3 if quintic else 2
    inverse = _hermite_inverse(order)
    worst = {"position": -1.0, "speed": -1.0, "acceleration": -1.0, "jerk": -1.0}
    for j, joint in enumerate(joints):
        values = [np.array([p[key][j] for p in points], dtype=float)
                  for key in ("positions", "velocities", "accelerations")[:order]]
        rhs = np.column_stack([values[nu][:-1] * h ** nu for nu in range(order)]
                              + [values[nu][1:] * h ** nu for nu in range(order)])
        coeffs = rhs @ inverse.T  # (intervals, degree + 1), in x = (t − t_k) / h
        derivs = [coeffs]
        for _ in range(4):
            c = derivs[-1]
            derivs.append(c[:, 1:] * np.arange(1, c.shape[1]) if c.shape[1] > 1
                          else np.zeros((c.shape[0], 1)))
        xs = [np.tile(np.linspace(0.0, 1.0, per_step + 1), (coeffs.shape[0], 1))]
        xs += [_real_roots_in_unit(derivs[nu]) for nu in range(1, 5)]
        x = np.nan_to_num(np.hstack(xs), nan=0.0)
        for nu, (key, name) in enumerate((("position", None), ("speed", "max_velocity"),
                                          ("acceleration", "max_acceleration"),
                                          ("jerk", "max_jerk"))):
            if key == "jerk" and not quintic:
                continue
            c = derivs[nu]
            value = sum(c[:, i, None] * x ** i for i in range(c.shape[1])) / h[:, None] ** nu
            if key == "position":
                lo, hi = joint.get("lower"), joint.get("upper")
                if lo is not None and hi is not None:
                    out = np.maximum(lo - value, value - hi).max() / (hi - lo)
                    worst[key] = max(worst[key], float(out))
            elif joint.get(name) is not None:
                worst[key] = max(worst[key], float(np.abs(value).max() / joint[name] - 1.0))
    return worst
