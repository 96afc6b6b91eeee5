"""The result of a plan, built from the planner's records, and clearance along any plan.

:func:`to_result` turns a :class:`~kdqp.planner.PlanOutput` (arrays and one
:class:`~kdqp.planner.StepRecord` per step) into the wire result
(:class:`~kdqp.schemas.PlanResult`): trajectories, task and closure errors recomputed
from the returned joint values, limit and speed violations, accelerations, residuals,
times and the clearance the collision terms recorded. It reads records only, never the
planner or its terms. A pseudo-inverse plan asks no collision term, so its clearance is
measured here afterwards, exactly (:func:`exact_clearance`).
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any, Literal, cast

import numpy as np

from kdqp.collision import build_model
from kdqp.compile import PlanProblem, compile_request
from kdqp.export import JointLimits, samples_excess, samples_of
from kdqp.planner import PlanOutput, StepRecord
from kdqp.schemas import Diagnostics, PlanRequest, PlanResult, RobotTrajectory
from kdqp.se3 import Array, inverse, pose_gaps
from kdqp.system import System
from kdqp.terms import ClearanceRecord

__all__ = ["Witnesses", "clearance_along", "exact_clearance", "to_result", "witnesses_along"]

#: The statuses of a result (:class:`kdqp.schemas.PlanResult`).
PlanStatus = Literal["ok", "relaxed", "infeasible", "solver_failed"]
#: Stand-in for an infinite clearance in JSON (no pair ever inside the influence distance).
FAR = 1e300


@dataclass(frozen=True)
class Witnesses:
    """The closest pair of a plan at every sample.

    Attributes:
        clearance: Smallest signed distance over every checked pair (K,) [m] (``inf``
            without pairs).
        pairs: Names of the pair attaining it at each sample (``None`` without pairs).
        point_a: Its witness point on the first shape, world frame (K×3) [m].
        point_b: Its witness point on the second shape, world frame (K×3) [m].
    """

    clearance: Array
    pairs: list[tuple[str, str] | None]
    point_a: Array
    point_b: Array


def errors(system: System, out: PlanOutput) -> tuple[Array, Array, Array, Array]:
    """Task error [m], [rad] and closure error [m], [rad] at every sample (K,) each."""
    act, des = out.tools, out.desired
    pos, ang = pose_gaps(system.planar, des, act)
    task_m, task_rad = pos.max(axis=1), ang.max(axis=1)
    if system.kind != "carry" or len(system.robots) < 2:
        return task_m, task_rad, task_m, task_rad
    # Closure: object poses implied by each grasp, relative to the first grasp's.
    grasp_inv = np.stack([inverse(g) for g in system.grasp_in_object])
    obj = act @ grasp_inv[None]
    first = system.circuits[0].robot
    rel_obj = inverse(obj[:, first])[:, None] @ obj
    rel_des = inverse(des[:, first] @ grasp_inv[first])[:, None] @ (des @ grasp_inv[None])
    c_pos, c_ang = pose_gaps(system.planar, rel_des, rel_obj)
    return task_m, task_rad, c_pos.max(axis=1), c_ang.max(axis=1)


def _limit_figures(system: System, out: PlanOutput) -> dict[str, float]:
    """Largest joint-limit and speed violations and joint acceleration of the samples."""
    lower = np.concatenate([r.lower for r in system.robots])
    upper = np.concatenate([r.upper for r in system.robots])
    vmax = np.concatenate([r.max_velocity for r in system.robots])
    with np.errstate(invalid="ignore"):
        limit = float(np.max(np.maximum(np.maximum(lower - out.q, out.q - upper), 0.0),
                             initial=0.0))
        speed = float(np.max(np.maximum(np.abs(out.qd) - vmax, 0.0), initial=0.0))
    accel = 0.0
    if out.times.size > 2:
        dv = np.diff(out.qd[:-1], axis=0) / np.diff(out.times[:-1])[:, None]
        accel = float(np.max(np.linalg.norm(dv, axis=1), initial=0.0))
    return {"max_joint_limit_violation": limit, "max_speed_violation": speed,
            "max_joint_acceleration": accel}


def _step_figures(records: Sequence[StepRecord], out: PlanOutput) -> dict[str, Any]:
    """Residuals, slack, corrections and times of the steps."""
    residual = condition = slack = 0.0
    corrections = 0
    walls: list[float] = []
    for r in records:
        corrections += r.corrections
        if r.solved:
            residual, condition = max(residual, r.residual), max(condition, r.condition)
            slack = max(slack, r.slack)
            walls.append(r.wall_time)
    solve_times = [r.solve_time for r in records]
    return {"max_equality_residual": residual, "max_condition_number": condition,
            "max_task_slack": slack, "steps": len(records), "corrections": corrections,
            "solve_time_s": float(sum(solve_times)), "plan_time_s": out.plan_time,
            "step_status": [r.status for r in records], "step_solve_time_s": solve_times,
            "step_time_s": walls}


def accelerations(times: Array, qd: Array, at_rest: bool) -> tuple[Array, Array]:
    """Accelerations and jerks of the held speeds (K×n each).

    A held speed is the mean over its step, so two consecutive ones stand for the middles
    of their steps: ``qdd[k] = (qd[k] − qd[k−1]) / c_k`` with ``c_k = (h_{k−1} + h_k)/2``
    (``h_k = t_{k+1} − t_k``; the last row, the end's exact speed, counts ``h_{K−1} = 0``).
    From rest, ``qdd[0] = qd[0] / (h_0/2)``, else 0. The jerk is the same difference of
    ``qdd`` over ``c_k``.
    """
    qdd = np.zeros_like(qd)
    jerk = np.zeros_like(qd)
    if times.size < 2:
        return qdd, jerk
    h = np.concatenate([np.diff(times), [0.0]])
    spacing = 0.5 * (np.concatenate([[0.0], h[:-1]]) + h)[:, None]
    qdd[1:] = (qd[1:] - qd[:-1]) / spacing[1:]
    if at_rest:
        qdd[0] = qd[0] / spacing[0]
    jerk[1:] = (qdd[1:] - qdd[:-1]) / spacing[1:]
    if at_rest:
        jerk[0] = qdd[0] / spacing[0]
    return qdd, jerk


def _motion_figures(system: System, out: PlanOutput, qdd: Array, jerk: Array
                    ) -> dict[str, Any]:
    """Peak acceleration and jerk per joint and their ratios to the limits, and the
    duration. The last sample counts only when the task ends at rest there (its exact
    speed is no held one otherwise)."""
    last = out.times.size if out.ends_at_rest else out.times.size - 1
    held = slice(0, max(last, 1))
    peaks_a = np.abs(qdd[held]).max(axis=0) if out.times.size else np.zeros(qdd.shape[1])
    peaks_j = np.abs(jerk[held]).max(axis=0) if out.times.size else np.zeros(qdd.shape[1])
    out_a, out_j, ratio_a, ratio_j = [], [], [], []
    for r, sl in zip(system.robots, system.joint_slices, strict=True):
        out_a.append(peaks_a[sl].tolist())
        out_j.append(peaks_j[sl].tolist())
        ratio_a.append([float(p / m) if np.isfinite(m) else None
                        for p, m in zip(peaks_a[sl], r.max_acceleration, strict=True)])
        ratio_j.append([float(p / m) if np.isfinite(m) else None
                        for p, m in zip(peaks_j[sl], r.max_jerk, strict=True)])
    duration = float(out.times[-1] - out.times[0]) if out.times.size else 0.0
    return {"peak_joint_acceleration": out_a, "peak_joint_jerk": out_j,
            "peak_acceleration_ratio": ratio_a, "peak_jerk_ratio": ratio_j,
            "duration_s": duration}


def _clearance_figures(clearances: Sequence[ClearanceRecord], active: int) -> dict[str, Any]:
    """Clearance per sample and over the plan, the closest pair, active rows."""
    if not clearances:
        return {}
    values = [c.clearance if np.isfinite(c.clearance) else FAR for c in clearances]
    k = int(np.argmin(values))
    pair = clearances[k].pair
    return {"min_clearance_m": float(values[k]), "closest_pair": list(pair) if pair else None,
            "active_collision_rows": active, "step_min_clearance_m": values}


def _recorded_clearance(records: Sequence[StepRecord], out: PlanOutput) -> dict[str, Any]:
    """The collision terms' records: one per returned sample."""
    clearances = [r.clearance for r in records if r.clearance is not None]
    if out.final_clearance is not None:
        clearances.append(out.final_clearance)
    return _clearance_figures(clearances, sum(c.held for c in clearances))


def _hull_error(request: PlanRequest) -> float | None:
    """Largest ``hull_error_m`` of the request's mesh shapes [m] (``None``: none given)."""
    shapes = [link.shape for r in request.robots for link in r.links]
    shapes += [o.shape for o in request.obstacles]
    shapes += [link.shape for link in getattr(request.task, "object_links", [])]
    errors = [s.hull_error_m for s in shapes if s.type == "mesh" and s.hull_error_m is not None]
    return max(errors) if errors else None


def to_result(problem: PlanProblem, out: PlanOutput, task_time: Array | None = None,
              delay: float | None = None) -> PlanResult:
    """The result document of a planner run on ``problem``.

    Args:
        problem: The problem planned.
        out: The planner's output.
        task_time: Where on the requested trajectory each sample is (K,) [s]; default the
            sample times (timing ``given``).
        delay: Timing ``scaled``: the delay against the given times [s].
    """
    system = problem.system
    task_m, task_rad, clo_m, clo_rad = errors(system, out)
    qdd, jerk = accelerations(out.times, out.qd, out.at_rest)
    figures: dict[str, Any] = {
        "max_task_error_m": float(task_m.max()), "max_task_error_rad": float(task_rad.max()),
        "max_closure_error_m": float(clo_m.max()),
        "max_closure_error_rad": float(clo_rad.max()),
        "sample_task_error_m": task_m.tolist(), "sample_closure_error_m": clo_m.tolist(),
        "delay_s": delay, **_limit_figures(system, out), **_step_figures(out.records, out),
        **_motion_figures(system, out, qdd, jerk), "setup_time_s": problem.setup_time,
        "export_excess": _export_excess(system, out, qdd),
        "max_hull_error_m": _hull_error(problem.request)}
    if problem.solver.method == "qp":
        figures.update(_recorded_clearance(out.records, out))
    elif problem.scene is not None and problem.scene.pairs:
        figures.update(_pinv_clearance(problem, out.q))
    robots = []
    for robot, sl in zip(system.robots, system.joint_slices, strict=True):
        # Built from the planner's own arrays: no validation needed (nor paid for).
        robots.append(RobotTrajectory.model_construct(
            name=robot.name, joint_names=robot.joint_names, q=out.q[:, sl].tolist(),
            qd=out.qd[:, sl].tolist(), qdd=qdd[:, sl].tolist()))
    relaxed = figures["step_status"].count("relaxed")
    status, message = out.status, out.message
    if relaxed and status == "ok":
        status = "relaxed"
        message = (f"relaxed at {relaxed} of {len(out.records)} steps: the task is missed by "
                   f"up to {figures['max_task_error_m']:.3g} m and "
                   f"{figures['max_task_error_rad']:.3g} rad")
    task = out.times if task_time is None else task_time
    # Built from records and arrays of the planner: constructed without re-validation.
    return PlanResult.model_construct(
        status=cast(PlanStatus, status), message=message, t=out.times.tolist(), robots=robots,
        task_time=task.tolist(), failed_step=out.failed_step,
        diagnostics=Diagnostics.model_construct(**figures))


def _export_excess(system: System, out: PlanOutput, qdd: Array) -> dict[str, float]:
    """``diagnostics.export_excess``: the largest relative excess of each kind over the
    robots' limits of the plan's export interpolated as a controller does
    (:func:`kdqp.export.samples_excess` of :func:`kdqp.export.samples_of` the arrays,
    the same samples :func:`kdqp.export.robot_samples` reads from the result)."""
    samples = [samples_of(robot.name, robot.joint_names, out.times, out.q[:, sl],
                          out.qd[:, sl], qdd[:, sl])
               for robot, sl in zip(system.robots, system.joint_slices, strict=True)]
    return samples_excess(samples, [JointLimits.of(r) for r in system.robots]).figures()


def _pinv_clearance(problem: PlanProblem, q: Array) -> dict[str, Any]:
    """Exact clearance of the samples of a plan that never asked the collision terms."""
    found = exact_clearance(problem, q)
    records = [ClearanceRecord(float(c), p, 0) for c, p in zip(found.clearance, found.pairs,
                                                               strict=True)]
    figures = _clearance_figures(records, 0)
    figures.pop("active_collision_rows", None)
    return figures


def exact_clearance(problem: PlanProblem, q: Array) -> Witnesses:
    """Exact clearance and closest pair of joint values ``q`` (K × n_joints) of a problem.

    Every checked pair gets an exact distance (no influence cut-off).
    """
    k_total = q.shape[0]
    out = Witnesses(np.full(k_total, np.inf), [None] * k_total, np.full((k_total, 3), np.nan),
                    np.full((k_total, 3), np.nan))
    scene, system = problem.scene, problem.system
    if scene is None or not scene.pairs:
        return out
    model = build_model(scene, system, problem.collision, influence_distance=np.inf)
    slices = system.joint_slices
    for k in range(k_total):
        kin = [r.kinematics_with_bodies(q[k, sl]) for r, sl in zip(system.robots, slices,
                                                                    strict=True)]
        dist = model.distances([x[2] for x in kin], [x[0] for x in kin])
        if dist.pairs.size:
            i = int(np.argmin(dist.distance))
            out.clearance[k] = dist.distance[i]
            out.pairs[k] = model.names[int(dist.pairs[i])]
            out.point_a[k], out.point_b[k] = dist.point_a[i], dist.point_b[i]
    return out


def witnesses_along(request: PlanRequest | dict[str, Any], result: PlanResult) -> Witnesses:
    """Exact clearance, closest pair and witness points of a planned trajectory.

    Args:
        request: The request that was planned.
        result: Its result (any method).
    """
    problem = compile_request(request)
    qs = [np.asarray(r.q, dtype=float).reshape(len(r.q), -1) for r in result.robots]
    return exact_clearance(problem, np.hstack(qs) if qs else np.zeros((0, 0)))


def clearance_along(request: PlanRequest | dict[str, Any], result: PlanResult
                    ) -> tuple[Array, list[tuple[str, str] | None]]:
    """Exact clearance of a planned trajectory at every sample.

    Returns:
        ``(clearance, pairs)``: the smallest signed distance over every checked pair at
        each sample (K,) [m], and the pair attaining it (``None`` without pairs).
    """
    found = witnesses_along(request, result)
    return found.clearance, found.pairs
