"""``kdqp.plan``: a planning request in, a plan result out."""

from __future__ import annotations

from typing import Any

import numpy as np

from kdqp.errors import JointLimitError, RequestError
from kdqp.ik import solve_ik
from kdqp.planner import Planner, PlanOutput, ProgressCallback
from kdqp.qp.solve import available_backends
from kdqp.schemas import Diagnostics, PlanRequest, PlanResult, RobotTrajectory, parse_request
from kdqp.se3 import Array, inverse, rotation_angle
from kdqp.system import System, build_system, resolve_urdf

#: Largest number of samples a request may ask for (memory guard of the library).
MAX_SAMPLES = 2_000_000
#: How far a given ``q0`` may leave the task start before it is rejected [m] / [rad].
START_TOLERANCE = 1e-6


def plan(request: PlanRequest | dict[str, Any], *,
         progress: ProgressCallback | None = None) -> PlanResult:
    """Plan joint trajectories for a request.

    Args:
        request: A :class:`~kdqp.schemas.PlanRequest` or its JSON-compatible dict.
        progress: Optional callback ``(done_samples, total_samples)``.

    Returns:
        The :class:`~kdqp.schemas.PlanResult`: ``status`` ``"ok"``, or ``"infeasible"`` /
        ``"solver_failed"`` with ``failed_step`` and the partial trajectory.

    Raises:
        RequestError: invalid input, naming the field (``JointLimitError`` for a ``q0``
            outside the limits).
        UnreachableError: no start configuration reaches the task at its first sample.
    """
    req = parse_request(request)
    if any(r.urdf is not None for r in req.robots):
        req = req.model_copy(update={"robots": [resolve_urdf(r, f"robots[{i}]")
                                                for i, r in enumerate(req.robots)]})
    if req.solver.method == "qp" and req.solver.backend not in available_backends():
        raise RequestError("solver.backend", f"unknown QP backend {req.solver.backend!r}; "
                           f"installed: {available_backends()}")
    system = build_system(req)
    count = (system.end - system.start) / req.dt + 1.0
    if count > MAX_SAMPLES:
        raise RequestError("dt", f"{count:.3g} samples exceed the limit of {MAX_SAMPLES}")
    constraints, objectives = _collision_terms(req, system)
    weights = [np.ones(r.dof) if spec.weights is None else np.asarray(spec.weights)
               for r, spec in zip(system.robots, req.robots, strict=True)]
    planner = Planner(system, req.solver, req.dt, weights, constraints, objectives)
    q0 = start_configuration(req, system)
    out = planner.run(q0, progress)
    result = to_result(system, out, planner, constraints)
    if req.solver.method == "pinv" and constraints:
        # The pseudo-inverse never asks the collision terms: measure its clearance after.
        from kdqp.collision import clearance_along

        clearance, pairs = clearance_along(req, result)
        if clearance.size:
            k = int(np.argmin(clearance))
            pair = pairs[k]
            result.diagnostics = result.diagnostics.model_copy(update={
                "min_clearance_m": float(clearance[k]),
                "closest_pair": list(pair) if pair is not None else None,
                "step_min_clearance_m": clearance.tolist()})
    return result


def start_configuration(req: PlanRequest, system: System) -> Array:
    """Joint values of every robot at the first sample (concatenated).

    A given ``q0`` must lie within the limits and close its circuit within
    :data:`START_TOLERANCE`; it is then refined to full precision. A missing ``q0`` is
    solved by inverse kinematics within the limits.
    """
    desired = system.desired_tools(system.start, system.initial_free())
    out = []
    for i, (robot, spec) in enumerate(zip(system.robots, req.robots, strict=True)):
        field = f"robots[{i}].q0"
        if spec.q0 is not None:
            q = np.asarray(spec.q0, dtype=float)
            if q.size != robot.dof:
                raise RequestError(field, f"has {q.size} values for {robot.dof} joints")
            for j in range(robot.dof):
                if q[j] < robot.lower[j]:
                    raise JointLimitError(f"{field}[{j}]", j, float(q[j]), float(robot.lower[j]))
                if q[j] > robot.upper[j]:
                    raise JointLimitError(f"{field}[{j}]", j, float(q[j]), float(robot.upper[j]))
            dist, ang = (float(x) for x in _gaps(system.planar, desired[i],
                                                 robot.tool_in_world(q)))
            if dist > START_TOLERANCE or ang > START_TOLERANCE:
                raise RequestError(field, f"puts the tool {dist:.3g} m and {ang:.3g} rad from "
                                   "the task start; give a closing q0 or null to solve it")
            q = solve_ik(robot, desired[i], rows=system.rows, seed=q, attempts=1, field=field)
        else:
            q = solve_ik(robot, desired[i], rows=system.rows, field=field)
        out.append(q)
    return np.concatenate(out)


def _gaps(planar: bool, desired: Array, actual: Array) -> tuple[Array, Array]:
    """Position [m] and rotation [rad] gaps between poses (…×4×4 stacks; in-plane if planar:
    out-of-plane components are not constrained there)."""
    rel = np.swapaxes(desired[..., :3, :3], -1, -2) @ actual[..., :3, :3]
    if planar:
        return (np.linalg.norm(desired[..., :2, 3] - actual[..., :2, 3], axis=-1),
                np.abs(np.arctan2(rel[..., 1, 0], rel[..., 0, 0])))
    return (np.linalg.norm(desired[..., :3, 3] - actual[..., :3, 3], axis=-1),
            np.asarray(rotation_angle(rel)))


def _collision_terms(req: PlanRequest, system: System) -> tuple[list[Any], list[Any]]:
    """Collision constraint and cost terms of the request (none without geometry)."""
    has_geometry = any(r.links for r in req.robots) or bool(req.obstacles)
    if not has_geometry or not req.collision.enabled:
        return [], []
    from kdqp.collision import collision_terms

    return collision_terms(req, system)


def _errors(system: System, out: PlanOutput) -> tuple[Array, Array, Array, Array]:
    """Task error [m], [rad] and closure error [m], [rad] at every sample (K,) each."""
    act, des = out.tools, out.desired
    pos, ang = _gaps(system.planar, des, act)
    task_m, task_rad = pos.max(axis=1), ang.max(axis=1)
    if system.kind != "carry" or len(system.robots) < 2:
        return task_m, task_rad, task_m, task_rad
    # Closure: object poses implied by each grasp, relative to the first grasp's.
    grasp_inv = np.stack([inverse(g) for g in system.grasp_in_object])
    obj = act @ grasp_inv[None]
    first = system.circuits[0].robot
    rel_obj = inverse(obj[:, first])[:, None] @ obj
    rel_des = inverse(des[:, first] @ grasp_inv[first])[:, None] @ (des @ grasp_inv[None])
    c_pos, c_ang = _gaps(system.planar, rel_des, rel_obj)
    return task_m, task_rad, c_pos.max(axis=1), c_ang.max(axis=1)


def to_result(system: System, out: PlanOutput, planner: Planner,
              constraints: list[Any]) -> PlanResult:
    """Assemble the result document of a planner run."""
    lower = np.concatenate([r.lower for r in system.robots])
    upper = np.concatenate([r.upper for r in system.robots])
    vmax = np.concatenate([r.max_velocity for r in system.robots])
    with np.errstate(invalid="ignore"):
        limit = float(np.max(np.maximum(np.maximum(lower - out.q, out.q - upper), 0.0),
                             initial=0.0))
        speed = float(np.max(np.maximum(np.abs(out.qd) - vmax, 0.0), initial=0.0))
    task_m, task_rad, clo_m, clo_rad = _errors(system, out)
    accel = 0.0
    if out.times.size > 2:
        dv = np.diff(out.qd[:-1], axis=0) / np.diff(out.times[:-1])[:, None]
        accel = float(np.max(np.linalg.norm(dv, axis=1), initial=0.0))
    diag = Diagnostics(
        max_task_error_m=float(task_m.max()), max_task_error_rad=float(task_rad.max()),
        max_closure_error_m=float(clo_m.max()), max_closure_error_rad=float(clo_rad.max()),
        sample_task_error_m=task_m.tolist(), sample_closure_error_m=clo_m.tolist(),
        max_joint_limit_violation=limit, max_speed_violation=speed,
        max_equality_residual=out.max_residual, max_condition_number=out.max_condition,
        max_task_slack=out.max_slack, max_joint_acceleration=accel,
        steps=len(out.step_status), solve_time_s=out.solve_time,
        corrections=int(out.extra.get("corrections", 0)),  # type: ignore[call-overload]
        plan_time_s=float(out.extra.get("plan_time", 0.0)),  # type: ignore[arg-type]
        step_status=out.step_status, step_solve_time_s=out.step_time,
        step_time_s=list(out.extra.get("step_wall", [])))  # type: ignore[call-overload]
    for con in constraints:
        summary = getattr(con, "summary", None)
        if summary is not None:
            diag = diag.model_copy(update=summary())
    robots = []
    for robot, sl in zip(system.robots, planner.slices, strict=True):
        robots.append(RobotTrajectory(name=robot.name, q=out.q[:, sl].tolist(),
                                      qd=out.qd[:, sl].tolist()))
    message = out.message or ("relaxed at some steps" if "relaxed" in out.step_status else "")
    return PlanResult(status=out.status, message=message,
                      t=out.times.tolist(), robots=robots, failed_step=out.failed_step,
                      diagnostics=diag)
