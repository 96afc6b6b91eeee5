"""Plain settings records of a compiled problem (filled by :mod:`kdqp.compile`).

They mirror the request's ``solver`` and ``collision`` sections
(:class:`kdqp.schemas.SolverSettings`, :class:`kdqp.schemas.CollisionSettings`, where
every field is documented) as frozen dataclasses, so that the planner and the terms below
the compile layer never depend on the wire schema.
"""

from __future__ import annotations

from dataclasses import dataclass, field


@dataclass(frozen=True)
class SolverConfig:
    """How each step is resolved (units as in :class:`kdqp.schemas.SolverSettings`)."""

    method: str = "qp"
    backend: str = "daqp"
    damping: float = 0.0
    feedback_gain: float = 1.0
    second_order: bool = True
    corrector_iterations: int = 0
    sample_tolerance: float = 1e-7
    position_limit_gain: float = 0.95
    joint_centering_weight: float = 0.0
    manipulability_weight: float = 0.0
    relax: bool = False
    slack_weight: float = 1e6
    equality_tolerance: float = 1e-9


@dataclass(frozen=True)
class CollisionConfig:
    """Collision avoidance settings: distances [m], gain ξ [m/s], weight w [s²/m²]."""

    enabled: bool = True
    safety_distance: float = 0.01
    influence_distance: float = 0.10
    gain: float = 0.5
    repulsion_weight: float = 0.0
    ignore: tuple[tuple[str, str], ...] = field(default_factory=tuple)
    include: tuple[tuple[str, str], ...] = field(default_factory=tuple)


@dataclass(frozen=True)
class TimingConfig:
    """How the task is timed (:mod:`kdqp.timing`).

    Attributes:
        mode: ``given`` (the waypoint times), ``optimal`` (as fast as the limits allow
            along the path) or ``scaled`` (the given times, slowed where limits bind).
        max_linear_speed: Speed limit of the task frame's origin [m/s] (``inf``: none).
        max_angular_speed: Angular speed limit of the task frame [rad/s] (``inf``: none).
    """

    mode: str = "given"
    max_linear_speed: float = float("inf")
    max_angular_speed: float = float("inf")


@dataclass(frozen=True)
class IKConfig:
    """How the start of one robot is solved when its ``q0`` is not given
    (:class:`kdqp.schemas.IKSettings`, :mod:`kdqp.start`).

    Attributes:
        seed: Joint values to start the search from (n,) [rad] or [m]; ``None``: the
            middle of the joint ranges.
        attempts: Number of seeds tried (the seed, the middle of the ranges, then
            deterministic pseudo-random ones).
        prefer: Which collision-free solution wins: ``seed`` (the first in seed order,
            so the seed's own when it is collision-free), ``center`` (farthest from the
            joint limits) or ``clearance`` (largest clearance); see
            :func:`kdqp.start.score`.
    """

    seed: tuple[float, ...] | None = None
    attempts: int = 12
    prefer: str = "seed"
