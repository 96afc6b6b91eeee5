"""The start configuration of a plan: given joint values refined, or inverse kinematics.

Without a given ``q0``, each robot's start is chosen among the inverse-kinematics
solutions from several seeds (:func:`kdqp.ik.ik_solutions`, steered by
:class:`kdqp.config.IKConfig`). With collision geometry, only a collision-free start
counts: every checked pair at least ``collision.safety_distance`` apart. Robots are
chosen one by one, each against the obstacles, the carried object and the robots chosen
before it. Among the collision-free solutions of a robot the best scores
(:func:`score`): by closeness to the seed, distance to the joint limits or clearance,
the other two criteria and the manipulability breaking near-ties.
"""

from __future__ import annotations

from collections.abc import Iterator, Sequence
from dataclasses import dataclass
from typing import Protocol

import numpy as np

from kdqp.collision import CollisionModel, build_model
from kdqp.collision.pairs import STATIC, CollisionScene
from kdqp.config import CollisionConfig, IKConfig
from kdqp.errors import UnreachableError
from kdqp.ik import IKSearch, ik_solutions, solve_ik, unreachable
from kdqp.robot import Robot
from kdqp.se3 import Array
from kdqp.system import System

__all__ = ["PREFER", "StartProblem", "score", "solve_start", "start_configuration"]

#: What ``robots[i].ik.prefer`` may ask for.
PREFER = ("seed", "center", "clearance")
#: Weight of the secondary criteria of :func:`score` against the preferred one.
SECONDARY = 0.1


class StartProblem(Protocol):
    """What the start needs of a compiled problem (:class:`kdqp.compile.PlanProblem`)."""

    @property
    def system(self) -> System: ...

    @property
    def q0(self) -> tuple[Array | None, ...]: ...

    @property
    def scene(self) -> CollisionScene | None: ...

    @property
    def collision(self) -> CollisionConfig: ...

    @property
    def ik(self) -> tuple[IKConfig, ...]: ...


def solve_start(problem: StartProblem) -> Array:
    """:func:`start_configuration` of a compiled problem (its scene and IK settings)."""
    return start_configuration(problem.system, problem.q0, ik=problem.ik,
                               scene=problem.scene, collision=problem.collision)


def start_configuration(system: System, q0: Sequence[Array | None], *,
                        ik: Sequence[IKConfig] = (), scene: CollisionScene | None = None,
                        collision: CollisionConfig | None = None) -> Array:
    """Joint values of every robot at the first sample, concatenated (n_joints,).

    Args:
        system: The system.
        q0: Per robot, a given start (already checked by :mod:`kdqp.compile`: within the
            limits and closing the task within its tolerance) or ``None``.
        ik: Per robot, how to solve a start that is not given (default
            :class:`~kdqp.config.IKConfig` for every robot when empty).
        scene: The collision scene; with checked pairs, solved starts are collision-free.
        collision: Collision settings (``safety_distance``).

    Returns:
        A given start refined to full precision, or one solved by inverse kinematics
        within the limits (and collision-free with a scene).

    Raises:
        UnreachableError: no start within the limits reaches the task (field
            ``robots[i].q0``), or none is collision-free (the message names the closest
            pair and its distance).
    """
    desired = system.desired_tools(system.start, system.initial_free())
    settings = list(ik) or [IKConfig()] * len(system.robots)
    clearance = _Clearance.of(system, scene, collision)
    out: list[Array] = []
    pending = [_Candidates(robot, desired[i], system.rows, settings[i], f"robots[{i}].q0")
               for i, robot in enumerate(system.robots)]
    for i, (robot, given) in enumerate(zip(system.robots, q0, strict=True)):
        if given is not None:
            pending[i].fixed = solve_ik(robot, desired[i], rows=system.rows, seed=given,
                                        attempts=1, field=f"robots[{i}].q0")
    for i, cand in enumerate(pending):
        out.append(cand.fixed if cand.fixed is not None
                   else _choose(i, cand, pending, clearance))
    return np.concatenate(out)


class _Candidates:
    """One robot's IK solutions, generated lazily in seed order."""

    def __init__(self, robot: Robot, tool: Array, rows: list[int], config: IKConfig,
                 field: str) -> None:
        self.robot, self.config, self.field, self.rows = robot, config, field, rows
        self.seed = None if config.seed is None else np.asarray(config.seed, dtype=float)
        self.search = IKSearch()
        self._gen = ik_solutions(robot, tool, rows=rows, seed=self.seed,
                                 attempts=config.attempts, search=self.search)
        self.found: list[Array] = []
        self.fixed: Array | None = None  # a given (refined) or chosen start

    def __iter__(self) -> Iterator[Array]:
        yield from self.found
        for q in self._gen:
            self.found.append(q)
            yield q

    def first(self) -> Array:
        """The fixed start, else the first solution (a stand-in that places the tool)."""
        if self.fixed is not None:
            return self.fixed
        for q in self:
            return q
        raise unreachable(self.robot, self.search.best_error, self.field)


@dataclass
class _Clearance:
    """Exact distances of the scene's checked pairs, among the robots placed so far."""

    model: CollisionModel
    safety: float
    cap: float
    moving: list[tuple[int, int]]  # per pair: the robots moving its two shapes (−1: none)

    @classmethod
    def of(cls, system: System, scene: CollisionScene | None,
           config: CollisionConfig | None) -> _Clearance | None:
        if scene is None or not scene.pairs or config is None:
            return None
        model = build_model(scene, system, config, influence_distance=float("inf"))

        def mover(e: int) -> int:
            el = scene.elements[e]
            return -1 if el.robot == STATIC or el.is_object else int(el.robot)

        return cls(model, config.safety_distance, config.influence_distance,
                   [(mover(a), mover(b)) for a, b in model.pairs])

    def closest(self, qs: list[Array], placed: set[int], robots: list[Robot]
                ) -> tuple[float, tuple[str, str] | None]:
        """Smallest distance [m] over the pairs whose moving robots are all ``placed``."""
        kin = [r.kinematics_with_bodies(q) for r, q in zip(robots, qs, strict=True)]
        dist = self.model.distances([k[2] for k in kin], [k[0] for k in kin])
        best, pair = np.inf, None
        for p, d in zip(dist.pairs, dist.distance, strict=True):
            a, b = self.moving[int(p)]
            if (a < 0 or a in placed) and (b < 0 or b in placed) and d < best:
                best, pair = float(d), self.model.names[int(p)]
        return best, pair


def score(robot: Robot, q: Array, rows: list[int], prefer: str, *, seed: Array | None,
          clearance: float, cap: float) -> float:
    """How good a start is (larger is better), in [0, 1 + 3 · SECONDARY].

    The preferred criterion counts fully, the others by :data:`SECONDARY`:

    * ``seed``: 1 − (distance to the seed) / (diagonal of the joint ranges);
    * ``center``: the smallest distance to a limit over the joints, as a share of half
      that joint's range (1 at mid-range, 0 at a limit);
    * ``clearance``: the clearance [m] as a share of ``cap`` (capped at 1).

    The manipulability ``√det(J Jᵀ)`` (J: the task rows of the screws) is always a
    secondary criterion, as ``m / (1 + m)``.
    """
    lo = np.where(np.isfinite(robot.lower), robot.lower, -np.pi)
    hi = np.where(np.isfinite(robot.upper), robot.upper, np.pi)
    span = np.maximum(hi - lo, 1e-12)
    ref = 0.5 * (lo + hi) if seed is None else seed
    parts = {
        "seed": 1.0 - float(np.linalg.norm(q - ref) / np.linalg.norm(span)),
        "center": float(np.min(np.minimum(q - lo, hi - q) / (0.5 * span))),
        "clearance": 1.0 if not np.isfinite(clearance) else min(max(clearance / cap, 0.0), 1.0),
    }
    jac = robot.screws_in_world(q)[rows]
    m = float(np.sqrt(max(np.linalg.det(jac @ jac.T), 0.0)))
    return parts[prefer] + SECONDARY * (sum(v for k, v in parts.items() if k != prefer)
                                        + m / (1.0 + m))


def _choose(i: int, cand: _Candidates, pending: list[_Candidates],
            clearance: _Clearance | None) -> Array:
    """Robot ``i``'s start: collision-free against the robots fixed so far, best scored."""
    robot, config = cand.robot, cand.config
    if clearance is None and config.prefer == "seed":
        cand.fixed = cand.first()
        return cand.fixed
    placed = {j for j, c in enumerate(pending) if c.fixed is not None} | {i}
    stand_in = [c.first() for c in pending]
    robots = [c.robot for c in pending]
    best: tuple[float, Array] | None = None
    closest: tuple[float, tuple[str, str] | None] = (np.inf, None)
    for q in cand:
        d, pair = (np.inf, None) if clearance is None else clearance.closest(
            [q if j == i else s for j, s in enumerate(stand_in)], placed, robots)
        if d < closest[0]:
            closest = (d, pair)
        if clearance is not None and d < clearance.safety:
            continue
        if config.prefer == "seed":  # the first collision-free one in seed order
            best = (0.0, q)
            break
        s = score(robot, q, cand.rows, config.prefer, seed=cand.seed, clearance=d,
                  cap=np.inf if clearance is None else clearance.cap)
        if best is None or s > best[0]:
            best = (s, q)
    if best is None:
        if not cand.found:
            raise unreachable(robot, cand.search.best_error, cand.field)
        raise _colliding(robot, len(cand.found), closest, clearance, cand.field)
    cand.fixed = best[1]
    return best[1]


def _colliding(robot: Robot, count: int, closest: tuple[float, tuple[str, str] | None],
               clearance: _Clearance | None, field: str) -> UnreachableError:
    """The error of a robot whose every IK solution collides."""
    d, pair = closest
    safety = 0.0 if clearance is None else clearance.safety
    where = "" if pair is None else f"; closest pair {pair[0]} – {pair[1]} at {d:.4g} m"
    return UnreachableError(
        f"no collision-free start of robot {robot.name!r}: each of its {count} inverse-"
        f"kinematics solutions within the limits brings a checked pair below the safety "
        f"distance {safety:g} m{where}; give robots[i].ik (seed, attempts) or a q0",
        residual=0.0, field=field)
