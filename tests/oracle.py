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
