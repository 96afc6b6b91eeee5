"""Work-cell layout study: where should a robot's base go so that a task plans well?

For every candidate placement of the studied robots' bases (a grid, a random or a Sobol
sample of a region per robot), the study builds a copy of the task request with those
bases, plans all of them through :func:`kdqp.batch`, scores each plan and returns the
candidates ranked best first::

    table = base_placement(request, [Region("right", x=(1.45, 1.85), y=(-0.5, -0.1))],
                           grid=20)

Score of a plan (``status == "ok"``; anything else is infeasible and ranks last with a
NaN score): the weighted mean of three terms, each saturated to ``[0, 1]``:

* **clearance**: the plan's smallest clearance ``diagnostics.min_clearance_m`` [m] over
  :attr:`Score.clearance_scale` (skipped for a request without collision geometry);
* **manipulability**: the smallest Yoshikawa measure ``√det(J Jᵀ)`` of the studied
  robots over the returned samples (at most :data:`MANIPULABILITY_SAMPLES` per plan),
  ``J`` the 6×n spatial Jacobian (the current joint screws of
  :class:`kdqp.robot.Robot`; units mix [m] and [rad]), over
  :attr:`Score.manipulability_scale`;
* **joint limits**: the smallest distance of a studied robot's joint to its nearest
  limit, as a share of the joint's range, over 0.5 (1: every joint stays mid-range).

The measures are computed in the workers (:func:`plan_measures` as the batch's
``reduce``): a few numbers come back per plan, not the 0.6 MB result.

The time-optimal duration of the path is not part of the score yet: kdqp has no time
scaling today; it joins the score once the time-scaling work lands.
"""

from __future__ import annotations

import copy
import functools
import itertools
import math
from collections.abc import Iterable, Iterator, Mapping, Sequence
from dataclasses import dataclass
from typing import Any, Literal

import numpy as np

from kdqp.batch import batch
from kdqp.compile import build_system
from kdqp.errors import KdqpError
from kdqp.robot import Robot
from kdqp.schemas import PlanRequest, PlanResult, parse_request

#: Largest number of candidate placements of one study.
MAX_CANDIDATES = 1_000_000
#: Most samples per robot at which the manipulability is evaluated (evenly spread).
MANIPULABILITY_SAMPLES = 100


@dataclass(frozen=True)
class Region:
    """Where one robot's base may go.

    Attributes:
        robot: Name of the robot (``robots[i].name`` of the request).
        x: Range of the base position x in the world frame [m].
        y: Range of the base position y in the world frame [m].
        yaw: Range of a turn of the base about the world z axis [rad], applied on top of
            the request's base orientation; ``(0, 0)`` keeps it.
    """

    robot: str
    x: tuple[float, float]
    y: tuple[float, float]
    yaw: tuple[float, float] = (0.0, 0.0)

    def ranges(self) -> list[tuple[str, float, float]]:
        """``(column, low, high)`` of every swept coordinate (yaw only if it varies)."""
        out = [(f"{self.robot}.x", *self.x), (f"{self.robot}.y", *self.y)]
        if self.yaw[0] != self.yaw[1]:
            out.append((f"{self.robot}.yaw", *self.yaw))
        return out


@dataclass(frozen=True)
class Score:
    """Weights and scales of the plan score (see the module docstring).

    Attributes:
        clearance_weight: Weight of the clearance term.
        clearance_scale: Clearance that earns the full term [m].
        manipulability_weight: Weight of the manipulability term.
        manipulability_scale: Yoshikawa measure that earns the full term.
        limit_weight: Weight of the joint-limit term.
    """

    clearance_weight: float = 1.0
    clearance_scale: float = 0.05
    manipulability_weight: float = 1.0
    manipulability_scale: float = 0.25
    limit_weight: float = 1.0


def candidates(regions: Sequence[Region], *, sampling: Literal["grid", "random", "sobol"]
               = "grid", grid: int | Sequence[int] = 10, samples: int = 64,
               seed: int = 0) -> list[dict[str, float]]:
    """Candidate placements: one dict ``{"<robot>.x": .., "<robot>.y": .., ...}`` each.

    Args:
        regions: One region per studied robot.
        sampling: ``"grid"`` (every combination of ``grid`` points per coordinate),
            ``"random"`` (uniform) or ``"sobol"`` (scrambled Sobol points,
            :mod:`scipy.stats.qmc`; a power of two of them is best balanced).
        grid: Points per coordinate (one number, or one per coordinate).
        samples: Number of random or Sobol candidates.
        seed: Seed of the random and Sobol samples.
    """
    ranges = [r for region in regions for r in region.ranges()]
    if not ranges:
        raise KdqpError("a study needs at least one region", field="regions")
    lows = np.array([lo for _, lo, _ in ranges])
    highs = np.array([hi for _, _, hi in ranges])
    if sampling == "grid":
        counts = [grid] * len(ranges) if isinstance(grid, int) else list(grid)
        if len(counts) != len(ranges) or min(counts) < 1:
            raise KdqpError(f"grid needs {len(ranges)} positive counts", field="grid")
        if math.prod(counts) > MAX_CANDIDATES:
            raise KdqpError(f"{math.prod(counts)} candidates exceed {MAX_CANDIDATES}",
                            field="grid")
        axes = [np.linspace(lo, hi, n) if n > 1 else np.array([(lo + hi) / 2])
                for (_, lo, hi), n in zip(ranges, counts, strict=True)]
        points = np.array(list(itertools.product(*axes)))
    else:
        if not 1 <= samples <= MAX_CANDIDATES:
            raise KdqpError(f"samples must be within 1..{MAX_CANDIDATES}", field="samples")
        points = lows + (highs - lows) * _unit_points(sampling, samples, len(ranges), seed)
    names = [name for name, _, _ in ranges]
    return [dict(zip(names, (float(v) for v in row), strict=True)) for row in points]


def _unit_points(sampling: str, count: int, dim: int, seed: int) -> np.ndarray:
    if sampling == "random":
        return np.random.default_rng(seed).random((count, dim))
    if sampling == "sobol":
        from scipy.stats import qmc

        return np.asarray(qmc.Sobol(d=dim, scramble=True, seed=seed).random(count))
    raise KdqpError(f"sampling must be 'grid', 'random' or 'sobol', not {sampling[:20]!r}",
                    field="sampling")


def placement_request(request: PlanRequest | dict[str, Any],
                      placement: dict[str, Any]) -> dict[str, Any]:
    """A copy of ``request`` with the bases of ``placement`` (a candidate or a table row).

    Keys ``"<robot>.x"``, ``"<robot>.y"`` [m] set the base position; ``"<robot>.yaw"``
    [rad] turns the base about the world z axis. Other keys are ignored.
    """
    doc = (request.model_dump(mode="json", exclude_unset=True)
           if isinstance(request, PlanRequest) else copy.deepcopy(request))
    doc.pop("id", None)
    for robot in doc.get("robots", []):
        name = robot.get("name")
        if f"{name}.x" not in placement and f"{name}.y" not in placement:
            continue
        base = robot.setdefault("base", {})
        pos = list(base.get("position", [0.0, 0.0, 0.0]))
        pos[0] = float(placement.get(f"{name}.x", pos[0]))
        pos[1] = float(placement.get(f"{name}.y", pos[1]))
        base["position"] = pos
        yaw = float(placement.get(f"{name}.yaw", 0.0))
        if yaw:
            base["quat_xyzw"] = _turn_z(base.get("quat_xyzw", [0.0, 0.0, 0.0, 1.0]), yaw)
    return doc


def _turn_z(quat: Sequence[float], yaw: float) -> list[float]:
    """``Rz(yaw) · quat`` as ``[x, y, z, w]``."""
    x, y, z, w = quat
    s, c = math.sin(yaw / 2), math.cos(yaw / 2)  # rotation [0, 0, s, c]
    return [c * x - s * y, c * y + s * x, c * z + s * w, c * w - s * z]


def _robots(request: PlanRequest) -> list[Robot]:
    """The request's robots (kinematics in the base pose of the request)."""
    return list(build_system(request).robots)


def manipulability(robot: Robot, q: np.ndarray) -> np.ndarray:
    """Yoshikawa measure of the 6×n spatial Jacobian ``J`` at each row of ``q``.

    The product of the ``min(6, n)`` singular values of ``J``: ``√det(J Jᵀ)`` for
    ``n ≥ 6``, ``√det(Jᵀ J)`` for fewer joints.

    Args:
        robot: The robot.
        q: Joint values, K×n [rad] or [m].

    Returns:
        (K,) measures (0 at a singularity; invariant to the base pose, since the
        adjoint carrying ``J`` between frames has determinant 1).
    """
    out = np.empty(len(q))
    for k, row in enumerate(q):
        sing = np.linalg.svd(robot.screws_in_world(row), compute_uv=False)
        out[k] = float(np.prod(sing[:min(6, robot.dof)]))
    return out


def limit_margin(robot: Robot, q: np.ndarray) -> float:
    """Smallest distance of a joint to its nearest limit over ``q`` (K×n), as a share of
    the joint's range (joints without two finite limits are left out; 0.5 if none)."""
    finite = np.isfinite(robot.lower) & np.isfinite(robot.upper) & (robot.upper > robot.lower)
    if not finite.any() or not len(q):
        return 0.5
    lo, hi = robot.lower[finite], robot.upper[finite]
    share = np.minimum(q[:, finite] - lo, hi - q[:, finite]) / (hi - lo)
    return float(share.min())


def measures(robots: Sequence[Robot], studied: Iterable[str],
             result: PlanResult) -> dict[str, float | None]:
    """Clearance, manipulability and limit margin of a plan (studied robots only)."""
    res = result.arrays()
    names = set(studied)
    manip, margin = math.inf, math.inf
    for robot, traj in zip(robots, res.robots, strict=True):
        if robot.name not in names:
            continue
        q = np.atleast_2d(traj.q)
        stride = max(1, math.ceil(len(q) / MANIPULABILITY_SAMPLES))
        manip = min(manip, float(manipulability(robot, q[::stride]).min(initial=math.inf)))
        margin = min(margin, limit_margin(robot, q))
    return {"min_clearance_m": result.diagnostics.min_clearance_m,
            "min_manipulability": manip if math.isfinite(manip) else None,
            "min_limit_margin": margin if math.isfinite(margin) else None}


def plan_measures(request: Any, result: PlanResult,
                  studied: tuple[str, ...]) -> dict[str, float | None]:
    """:func:`measures` of a plan from its request: what the study's workers send back
    (the ``reduce`` of :func:`kdqp.batch`; a few numbers instead of the 0.6 MB result)."""
    return measures(_robots(parse_request(request)), studied, result)


def score_of(values: Mapping[str, float | None], score: Score) -> float:
    """The weighted mean of the saturated terms (see the module docstring)."""
    terms = [(score.clearance_weight, values["min_clearance_m"], score.clearance_scale),
             (score.manipulability_weight, values["min_manipulability"],
              score.manipulability_scale),
             (score.limit_weight, values["min_limit_margin"], 0.5)]
    used = [(w, min(max(v / s, 0.0), 1.0)) for w, v, s in terms if v is not None and w > 0]
    total = sum(w for w, _ in used)
    return sum(w * t for w, t in used) / total if total > 0 else 0.0


def _row(placement: dict[str, float], rec: Any, score: Score) -> dict[str, Any]:
    row: dict[str, Any] = {"index": rec.index, **placement, "status": rec.status,
                           "feasible": rec.status == "ok", "score": math.nan,
                           "min_clearance_m": None, "min_manipulability": None,
                           "min_limit_margin": None, "error": None}
    if rec.error is not None:
        row["error"] = f"{rec.error.get('type')}: {rec.error.get('message')}"[:200]
    if rec.body is not None:
        values = rec.value()
        row.update(values)
        if rec.status == "ok":
            row["score"] = score_of(values, score)
    return row


def base_placement(request: PlanRequest | dict[str, Any], regions: Sequence[Region], *,
                   sampling: Literal["grid", "random", "sobol"] = "grid",
                   grid: int | Sequence[int] = 10, samples: int = 64, seed: int = 0,
                   score: Score | None = None, as_frame: bool | None = None,
                   **batch_options: Any) -> Any:
    """Rank candidate base placements of the studied robots for a task.

    Args:
        request: The task request (its own bases are the starting layout).
        regions: One :class:`Region` per studied robot.
        sampling, grid, samples, seed: The candidates (see :func:`candidates`).
        score: Weights and scales of the score (default :class:`Score`).
        as_frame: Return a pandas DataFrame (``None``: when pandas is installed).
        **batch_options: Passed to :func:`kdqp.batch` (``executor``, ``max_workers``,
            ``deadline_s``, ``progress``, ``address``, ...).

    Returns:
        One row per candidate, best first: ``rank``, ``index``, the placement columns
        (``"<robot>.x"``, ...), ``status``, ``feasible``, ``score`` (NaN unless
        feasible), ``min_clearance_m``, ``min_manipulability``, ``min_limit_margin``,
        ``error``. A DataFrame, or a list of dicts.

    Raises:
        RequestError: the request is invalid or a region names an unknown robot.
    """
    base = parse_request(request)
    names = [r.name for r in base.robots]
    for i, region in enumerate(regions):
        if region.robot not in names:
            raise KdqpError(f"regions[{i}] names robot {region.robot[:40]!r}; the request "
                            f"has {names}", field=f"regions[{i}].robot")
    placements = candidates(regions, sampling=sampling, grid=grid, samples=samples, seed=seed)
    studied = [r.robot for r in regions]
    score = score or Score()
    doc = request if isinstance(request, dict) else base
    reduce = functools.partial(plan_measures, studied=tuple(studied))
    rows = [_row(placements[rec.index], rec, score)
            for rec in batch(_Requests(doc, placements), reduce=reduce, **batch_options)]
    rows.sort(key=lambda r: (not r["feasible"], -r["score"] if r["feasible"] else 0.0,
                             r["index"]))
    for rank, row in enumerate(rows):
        row["rank"] = rank
    return _table(rows, as_frame)


class _Requests:
    """The candidates' requests, built one at a time as the batch reads them (sized, so
    the progress bar knows the total)."""

    def __init__(self, request: PlanRequest | dict[str, Any],
                 placements: list[dict[str, float]]) -> None:
        self.request = request
        self.placements = placements

    def __len__(self) -> int:
        return len(self.placements)

    def __iter__(self) -> Iterator[dict[str, Any]]:
        return (placement_request(self.request, p) for p in self.placements)


def _table(rows: list[dict[str, Any]], as_frame: bool | None) -> Any:
    if as_frame is False:
        return rows
    try:
        import pandas as pd
    except ImportError:
        if as_frame:
            raise KdqpError("as_frame=True needs pandas: pip install pandas",
                            field="as_frame") from None
        return rows
    return pd.DataFrame(rows).set_index("rank")
