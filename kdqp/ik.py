"""Inverse kinematics of one robot to a tool pose, within its joint limits.

Levenberg–Marquardt steps solved as box-constrained QPs (daqp), from several seeds:
the given seed, the middle of the joint ranges, then deterministic pseudo-random ones.
:func:`solve_ik` returns the first solution; :func:`ik_solutions` yields every distinct
one, in seed order (the start chooses among them, :mod:`kdqp.start`).
"""

from __future__ import annotations

from collections.abc import Iterator
from dataclasses import dataclass

import numpy as np

from kdqp.errors import UnreachableError
from kdqp.qp.problem import QuadraticProgram
from kdqp.qp.solve import call_backend
from kdqp.robot import Robot
from kdqp.se3 import Array, pose_error

#: Closure error norm accepted as reached.
IK_TOLERANCE = 1e-12
#: Closure error norm of a solution [twist units].
SOLVED = 1e-9
#: Two solutions closer than this (largest joint difference) are the same [rad] or [m].
SAME_SOLUTION = 1e-4


@dataclass
class IKSearch:
    """The state of a search over seeds: the best closure error seen so far."""

    best_error: float = np.inf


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


def ik_solutions(robot: Robot, tool_in_world: Array, *, rows: list[int] | None = None,
                 seed: Array | None = None, attempts: int = 12, iterations: int = 200,
                 search: IKSearch | None = None) -> Iterator[Array]:
    """Every distinct solution reached from the seeds, in seed order.

    Args:
        robot: The robot.
        tool_in_world: Target tool pose (4×4, world frame).
        rows: Twist rows to close (planar: ``PLANAR_ROWS``); all six by default.
        seed: Preferred start configuration (n,) [rad] or [m], tried first.
        attempts: Number of seeds (the seed, the middle of the ranges, random ones).
        iterations: Levenberg–Marquardt steps per seed.
        search: Receives the best closure error seen (to report when nothing converges).

    Yields:
        Joint values (n,) within the limits with closure error ≤ :data:`SOLVED`, each
        differing from the earlier ones by more than :data:`SAME_SOLUTION` in a joint.
    """
    rows = list(range(6)) if rows is None else rows
    search = IKSearch() if search is None else search
    found: list[Array] = []
    for q in _seeds(robot, seed, attempts):
        q, err = _descend(robot, tool_in_world, rows, q, iterations)
        search.best_error = min(search.best_error, err)
        if err >= SOLVED or any(np.max(np.abs(q - f)) < SAME_SOLUTION for f in found):
            continue
        found.append(q)
        yield q


def unreachable(robot: Robot, best_error: float, field: str | None) -> UnreachableError:
    """The error of a robot whose seeds all fail to reach the task pose."""
    return UnreachableError(
        f"no configuration of robot {robot.name!r} within its limits reaches the task pose "
        f"at the start (best closure error {best_error:.3g})", residual=best_error, field=field)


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
        Joint values (n,) with closure error ≤ 1e-9: the first seed's that converges.

    Raises:
        UnreachableError: no seed converges.
    """
    search = IKSearch()
    for q in ik_solutions(robot, tool_in_world, rows=rows, seed=seed, attempts=attempts,
                          iterations=iterations, search=search):
        return q
    raise unreachable(robot, search.best_error, field)
