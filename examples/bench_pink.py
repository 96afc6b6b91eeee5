"""Single-arm benchmark: kdqp against pink on one 7-DOF Franka Panda.

The Panda's hand TCP tracks a tool trajectory (a 0.1 m circle in the y–z plane with a
±0.3 rad swing about the tool z axis, period 4 s) from Franka's "ready" pose, with
joint position and speed limits, at the same step ``dt`` and number of steps, solved

(a) by kdqp's QP (daqp backend) through :func:`kdqp.plan` (shipped ``panda`` model);
(b) by pink with daqp: ``FrameTask`` on ``panda_hand_tcp`` + ``ConfigurationLimit`` +
    ``VelocityLimit`` on Franka's URDF (example-robot-data; fingers locked), target =
    the same interpolated trajectory at the next sample, per step ``solve_ik`` followed by
    ``Configuration.integrate_inplace`` (which also updates the kinematics);
(c) by kdqp's damped pseudo-inverse (``method: "pinv"``).

Per-step figures are medians over the steps (after a warm-up run of each solver):
kdqp's full step (kinematics, equality, QP and update) is timed by the planner
(``Planner.run`` records it; :func:`kdqp.plan` exposes the QP part as
``diagnostics.step_solve_time_s`` and the whole as ``diagnostics.plan_time_s``, whose
per-step mean is reported too). pink's step is ``solve_ik`` (task error and Jacobian
from the current kinematics, QP assembly, daqp) plus ``integrate_inplace`` (configuration
update, forward kinematics, Jacobians); its solve part is ``solve_ik``. kdqp's solve part
(``step_solve_time_s``) is its QP assembly, solve and checks. ``ratio`` compares whole
steps, ``ratio_solve`` the solve parts (target ≤ 0.6). The joint limits are in both QPs
but this trajectory does not reach them; both solvers take the least-norm joint speeds,
so their joint paths agree (to ≈2e-5 rad over 400 steps).

Run ``python examples/bench_pink.py [--steps N] [--dt S]``; the main benchmark imports
:func:`run`. Needs the ``bench`` extra (``pin-pink``) and ``example-robot-data``.
"""

from __future__ import annotations

import argparse
import math
import statistics
import sys
import time
from pathlib import Path
from typing import Any

import numpy as np

import kdqp
from kdqp.interpolation import PoseTrajectory
from kdqp.models.panda import Q_READY, panda
from kdqp.schemas import Pose
from kdqp.se3 import Array, pose_distance, rotation_about

sys.path.insert(0, str(Path(__file__).resolve().parent))
from _peers import TOOL_FRAME, panda_urdf


def trajectory_waypoints(duration: float, start: Array, count: int = 41
                         ) -> tuple[list[float], list[Array]]:
    """Waypoints of the tool trajectory: times [s] and 4×4 poses (base frame)."""
    times = list(np.linspace(0.0, duration, count))
    poses = []
    for t in times:
        phase = 2.0 * math.pi * t / 4.0
        pose = start.copy()
        pose[:3, 3] += [0.0, 0.1 * math.sin(phase), 0.1 * (1.0 - math.cos(phase))]
        pose[:3, :3] = start[:3, :3] @ rotation_about([0.0, 0.0, 1.0], 0.3 * math.sin(phase))
        poses.append(pose)
    return times, poses


def request(times: list[float], poses: list[Array], dt: float, method: str) -> dict[str, Any]:
    """The kdqp track request of the benchmark."""
    # No collision shapes: pink gets no collision terms either.
    robot = panda("panda", collision=False).model_dump(exclude_defaults=True) | {
        "q0": list(Q_READY)}
    return {
        "robots": [robot],
        "task": {"kind": "track", "tools": [{
            "robot": "panda",
            "trajectory": {"times": times,
                           "poses": [Pose.from_matrix(p).model_dump() for p in poses]},
            "virtual_chain": {"type": "3P3R", "free": []}}]},
        "dt": dt,
        "solver": {"method": method, "backend": "daqp", "damping": 1e-6 if method == "pinv"
                   else 0.0},
    }


def run_kdqp(req: dict[str, Any]) -> dict[str, Any]:
    """kdqp through :func:`kdqp.plan`, and its planner's per-step wall times."""
    result = kdqp.plan(req)
    diag = result.diagnostics
    steps = max(diag.steps, 1)
    return {
        "status": result.status,
        "steps": diag.steps,
        "step_median_s": statistics.median(diag.step_time_s),
        "solve_median_s": statistics.median(diag.step_solve_time_s),
        "plan_time_per_step_s": diag.plan_time_s / steps,
        "max_task_error_m": diag.max_task_error_m,
        "max_task_error_rad": diag.max_task_error_rad,
        "max_speed_violation": diag.max_speed_violation,
        "max_joint_limit_violation": diag.max_joint_limit_violation,
        "q": np.asarray(result.robots[0].q),
    }


def run_pink(targets: Array, dt: float, q0: Array) -> dict[str, Any]:
    """pink with daqp: FrameTask + ConfigurationLimit + VelocityLimit, same steps."""
    import pink
    import pinocchio as pin
    from pink.limits import ConfigurationLimit, VelocityLimit
    from pink.tasks import FrameTask

    full = pin.buildModelFromUrdf(str(panda_urdf()))
    fingers = [full.getJointId(n) for n in ("panda_finger_joint1", "panda_finger_joint2")]
    model = pin.buildReducedModel(full, fingers, pin.neutral(full))
    data = model.createData()
    configuration = pink.Configuration(model, data, np.array(q0, dtype=float))
    task = FrameTask(TOOL_FRAME, position_cost=1.0, orientation_cost=1.0)
    limits = [ConfigurationLimit(model), VelocityLimit(model)]
    wall: list[float] = []
    solve_wall: list[float] = []
    errors_m, errors_rad = [], []
    qs = [configuration.q.copy()]
    for k in range(targets.shape[0] - 1):
        task.set_target(pin.SE3(targets[k + 1][:3, :3], targets[k + 1][:3, 3]))
        tic = time.perf_counter()
        velocity = pink.solve_ik(configuration, [task], dt, solver="daqp", limits=limits)
        mid = time.perf_counter()
        configuration.integrate_inplace(velocity, dt)
        wall.append(time.perf_counter() - tic)
        solve_wall.append(mid - tic)
        reached = configuration.get_transform_frame_to_world(TOOL_FRAME).homogeneous
        m, rad = pose_distance(reached, targets[k + 1])
        errors_m.append(m)
        errors_rad.append(rad)
        qs.append(configuration.q.copy())
    q = np.asarray(qs)
    vmax = model.velocityLimit
    speed = float(np.max(np.abs(np.diff(q, axis=0)) / dt - vmax, initial=0.0))
    return {"steps": len(wall), "step_median_s": statistics.median(wall),
            "solve_median_s": statistics.median(solve_wall),
            "max_task_error_m": max(errors_m), "max_task_error_rad": max(errors_rad),
            "max_speed_violation": max(speed, 0.0), "q": q}


def run(steps: int = 400, dt: float = 0.01, *, repeat: int = 3, verbose: bool = True
        ) -> dict[str, Any]:
    """Run the three solvers on the same task and return the figures.

    Args:
        steps: Number of steps.
        dt: Step [s].
        repeat: Timed runs per solver after one warm-up (the fastest median is kept).
        verbose: Print the table.

    Returns:
        ``{"steps", "dt", "kdqp_qp", "pink", "kdqp_pinv", "ratio", "ratio_solve"}``: per
        solver the per-step medians [s] (``step_median_s``: the whole step;
        ``solve_median_s``: kdqp's QP assembly and solve / pink's ``solve_ik``) and max
        tracking errors; ``ratio`` = kdqp QP whole-step median / pink whole-step median,
        ``ratio_solve`` = the same for the solve parts.
    """
    robot = kdqp.compile.robot_from_spec(panda("panda"), "robots[0]")
    start = robot.tool_in_world(np.array(Q_READY))
    duration = steps * dt
    times, poses = trajectory_waypoints(duration, start)
    samples = PoseTrajectory(times, poses).poses(np.linspace(0.0, duration, steps + 1))

    def best(fn: Any, *args: Any) -> dict[str, Any]:
        fn(*args)  # warm-up
        runs = [fn(*args) for _ in range(max(repeat, 1))]
        return min(runs, key=lambda r: r["step_median_s"])

    qp = best(run_kdqp, request(times, poses, dt, "qp"))
    pk = best(run_pink, samples, dt, np.array(Q_READY))
    pinv = best(run_kdqp, request(times, poses, dt, "pinv"))
    ratio = qp["step_median_s"] / pk["step_median_s"]
    ratio_solve = qp["solve_median_s"] / pk["solve_median_s"]
    out = {"steps": steps, "dt": dt, "ratio": ratio, "ratio_solve": ratio_solve,
           "kdqp_qp": {k: v for k, v in qp.items() if k != "q"},
           "pink": {k: v for k, v in pk.items() if k != "q"},
           "kdqp_pinv": {k: v for k, v in pinv.items() if k != "q"}}
    if verbose:
        print(f"Panda, {steps} steps of {dt} s, hand TCP tracking, position + speed limits")
        print(f"{'solver':<18}{'step median':>14}{'solve median':>14}{'max err':>12}"
              f"{'max err':>10}")
        print(f"{'':<18}{'[µs]':>14}{'[µs]':>14}{'[m]':>12}{'[rad]':>10}")
        for label, r in (("kdqp QP (daqp)", qp), ("pink (daqp)", pk), ("kdqp pinv", pinv)):
            print(f"{label:<18}{r['step_median_s'] * 1e6:>14.1f}"
                  f"{r['solve_median_s'] * 1e6:>14.1f}"
                  f"{r['max_task_error_m']:>12.2e}{r['max_task_error_rad']:>10.2e}")
        print(f"ratio kdqp QP / pink, whole step: {ratio:.3f}, solve part: {ratio_solve:.3f}"
              "  (target ≤ 0.6)")
        print(f"kdqp.plan per-step mean (plan_time_s / steps): "
              f"{qp['plan_time_per_step_s'] * 1e6:.1f} µs")
    return out


def main() -> None:
    """Command line entry point."""
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--steps", type=int, default=400)
    parser.add_argument("--dt", type=float, default=0.01)
    parser.add_argument("--repeat", type=int, default=3)
    args = parser.parse_args()
    run(args.steps, args.dt, repeat=args.repeat)


if __name__ == "__main__":
    main()
