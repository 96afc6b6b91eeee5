"""Inverse kinematics of one robot to a tool pose, within its joint limits.

Levenberg–Marquardt steps solved as box-constrained QPs (daqp), from several seeds:
the middle of the joint ranges, the given seed, then deterministic pseudo-random ones.
"""

from __future__ import annotations

import numpy as np

from kdqp.errors import UnreachableError
from kdqp.qp.problem import QuadraticProgram
from kdqp.qp.solve import call_backend
from kdqp.robot import Robot
from kdqp.se3 import Array, pose_error

#: Closure error norm accepted as reached.
IK_TOLERANCE = 1e-12


def _ranges(robot: Robot) -> tuple[Array, Array]:
    lo = np.where(np.isfinite(robot.lower), robot.lower, -np.pi)
    hi = np.where(np.isfinite(robot.upper), robot.upper, np.pi)
    return lo, hi


def _seeds(robot: Robot, seed: Array | None, attempts: int) -> list[Array]:
    """Start configurations: the given seed, the middle of the ranges, then random ones."""
    lo, hi = _ranges(robot)
    rng = np.random.default_rng(7)
    seeds = [np.clip(0.5 * (lo + hi), robot.lower, robot.upper)]
    if seed is not None:
        seeds.insert(0, np.clip(np.asarray(seed, dtype=float), robot.lower, robot.upper))
    while len(seeds) < attempts:
        seeds.append(rng.uniform(lo, hi))
    return seeds


def _descend(robot: Robot, tool_in_world: Array, rows: list[int], q: Array,
             iterations: int) -> tuple[Array, float]:
    """Levenberg–Marquardt steps from ``q`` within the limits: the best ``(q, error)``."""
    q = q.copy()
    best, best_err = q.copy(), np.inf
    n = robot.dof
    damping = 1e-3
    for _ in range(iterations):
        tool, screws = robot.kinematics(q)
        err = pose_error(tool_in_world, tool)[rows]
        norm = float(np.linalg.norm(err))
        if norm < best_err:
            best, best_err = q.copy(), norm
        if norm < IK_TOLERANCE:
            break
        jac = screws[rows]
        step_qp = QuadraticProgram(jac.T @ jac + damping * np.eye(n), -jac.T @ err,
                                   np.zeros((0, n)), np.zeros(0), robot.lower - q,
                                   robot.upper - q)
        dq, _ = call_backend(step_qp, "daqp")
        if dq is None or not np.all(np.isfinite(dq)):
            break
        trial = q + dq
        trial_err = float(np.linalg.norm(pose_error(tool_in_world,
                                                    robot.tool_in_world(trial))[rows]))
        if trial_err < norm:
            q = np.clip(trial, robot.lower, robot.upper)
            damping = max(damping * 0.3, 1e-12)
        else:
            damping *= 10.0
            if damping > 1e6:
                break
    return best, best_err


def solve_ik(robot: Robot, tool_in_world: Array, *, rows: list[int] | None = None,
             seed: Array | None = None, attempts: int = 12, iterations: int = 200,
             field: str | None = None) -> Array:
    """Joint values placing the tool at ``tool_in_world``, within the limits.

    Args:
        robot: The robot.
        tool_in_world: Target tool pose (4×4).
        rows: Twist rows to close (planar: ``PLANAR_ROWS``); all six by default.
        seed: Preferred start configuration (n,).
        attempts: Number of seeds to try.
        iterations: Steps per seed.
        field: Request field to name in the error.

    Returns:
        Joint values (n,) with closure error ≤ 1e-9.

    Raises:
        UnreachableError: no seed converges.
    """
    rows = list(range(6)) if rows is None else rows
    best, best_err = np.zeros(robot.dof), np.inf
    for q in _seeds(robot, seed, attempts):
        q, err = _descend(robot, tool_in_world, rows, q, iterations)
        if err < best_err:
            best, best_err = q, err
        if best_err < 1e-9:
            return best
    raise UnreachableError(
        f"no configuration of robot {robot.name!r} within its limits reaches the task pose "
        f"at the start (best closure error {best_err:.3g})", residual=best_err, field=field)
