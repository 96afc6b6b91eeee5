"""``kdqp.studies.base_placement``: candidates, requests, measures and the ranked table."""

from __future__ import annotations

import math

import numpy as np
import pandas as pd
import pytest

from kdqp.compile import build_system
from kdqp.errors import KdqpError
from kdqp.paper import paper_request
from kdqp.schemas import parse_request
from kdqp.se3 import pose_from
from kdqp.studies import Region, Score, base_placement, candidates
from kdqp.studies.base_placement import (
    limit_margin,
    manipulability,
    placement_request,
    score_of,
)

RIGHT = Region("right", x=(1.5, 1.8), y=(-0.4, -0.2))


def test_grid_candidates_cover_the_region() -> None:
    points = candidates([RIGHT], grid=(3, 2))
    assert len(points) == 6
    assert sorted({p["right.x"] for p in points}) == pytest.approx([1.5, 1.65, 1.8])
    assert sorted({p["right.y"] for p in points}) == pytest.approx([-0.4, -0.2])
    assert set(points[0]) == {"right.x", "right.y"}  # yaw fixed: not a column


@pytest.mark.parametrize("sampling", ["random", "sobol"])
def test_sampled_candidates_stay_in_the_region(sampling: str) -> None:
    region = Region("right", x=(1.5, 1.8), y=(-0.4, -0.2), yaw=(-0.3, 0.3))
    points = candidates([region], sampling=sampling, samples=32, seed=3)  # type: ignore[arg-type]
    assert len(points) == 32
    xs = np.array([[p["right.x"], p["right.y"], p["right.yaw"]] for p in points])
    assert (xs.min(axis=0) >= [1.5, -0.4, -0.3]).all()
    assert (xs.max(axis=0) <= [1.8, -0.2, 0.3]).all()
    assert len({tuple(row) for row in xs}) == 32
    again = candidates([region], sampling=sampling, samples=32, seed=3)  # type: ignore[arg-type]
    assert again == points


def test_bad_study_arguments_name_the_field() -> None:
    with pytest.raises(KdqpError, match="grid"):
        candidates([RIGHT], grid=(3,))
    with pytest.raises(KdqpError, match="sampling"):
        candidates([RIGHT], sampling="halton")  # type: ignore[arg-type]
    with pytest.raises(KdqpError) as err:
        base_placement(paper_request(), [Region("middle", x=(0, 1), y=(0, 1))])
    assert err.value.field == "regions[0].robot"


def test_placement_request_moves_and_turns_the_base() -> None:
    req = paper_request()
    moved = placement_request(req, {"right.x": 1.7, "right.y": -0.35, "right.yaw": 0.2,
                                    "score": 0.5})
    base = parse_request(moved).robots[1].base
    assert base.position == pytest.approx([1.7, -0.35, 0.0])
    turned = pose_from([0, 0, 0], [0.0, 0.0, 1.0, 0.0])[:3, :3]  # the paper's π about z
    rz = pose_from([0, 0, 0], [0.0, 0.0, math.sin(0.1), math.cos(0.1)])[:3, :3]
    assert base.matrix()[:3, :3] == pytest.approx(rz @ turned, abs=1e-12)
    assert moved["robots"][0] == req["robots"][0]  # the other robot is untouched
    assert req["robots"][1]["base"]["position"] == [1.65, -0.3, 0.0]  # a copy


def test_manipulability_is_zero_at_a_singularity_and_base_invariant() -> None:
    robot = build_system(parse_request(paper_request())).robots[0]
    moved = build_system(parse_request(placement_request(
        paper_request(), {"left.x": 0.1, "left.y": 0.4, "left.yaw": 1.0}))).robots[0]
    q = np.array([np.zeros(7), [0.5, 0.1, 0.9, 0.2, 0.1, -1.1, 0.0]])
    w = manipulability(robot, q)
    assert w[0] < 1e-12 < 1e-3 < w[1]  # q = 0: the arm is stretched out
    assert manipulability(moved, q) == pytest.approx(w, rel=1e-9, abs=1e-14)
    sing = np.linalg.svd(robot.screws_in_world(q[1]), compute_uv=False)
    assert w[1] == pytest.approx(math.sqrt(np.linalg.det(
        robot.screws_in_world(q[1]) @ robot.screws_in_world(q[1]).T)))
    assert w[1] == pytest.approx(float(np.prod(sing)))


def test_limit_margin_is_the_smallest_share_of_range() -> None:
    robot = build_system(parse_request(paper_request())).robots[0]
    mid = (robot.lower + robot.upper) / 2
    assert limit_margin(robot, mid[None]) == pytest.approx(0.5)
    near = mid.copy()
    near[2] = robot.lower[2] + 0.1 * (robot.upper[2] - robot.lower[2])
    assert limit_margin(robot, np.array([mid, near])) == pytest.approx(0.1)


def test_score_is_a_weighted_mean_of_saturated_terms() -> None:
    values = {"min_clearance_m": 0.1, "min_manipulability": 0.125, "min_limit_margin": 0.25}
    assert score_of(values, Score()) == pytest.approx((1.0 + 0.5 + 0.5) / 3)
    assert score_of(values, Score(clearance_weight=0.0)) == pytest.approx(0.5)
    no_geometry = dict(values, min_clearance_m=None)
    assert score_of(no_geometry, Score()) == pytest.approx(0.5)


def test_study_ranks_feasible_placements_first() -> None:
    request = paper_request(dt=0.1)
    region = Region("right", x=(1.5, 2.5), y=(-0.3, -0.3))  # beyond ≈ 1.9 m: out of reach
    table = base_placement(request, [region], grid=(5, 1), max_workers=2, progress=False)
    assert isinstance(table, pd.DataFrame) and list(table.index) == [0, 1, 2, 3, 4]
    assert sorted(table["right.x"].iloc[:2]) == pytest.approx([1.5, 1.75])
    assert list(table["feasible"]) == [True, True, False, False, False]
    assert table["score"].iloc[0] >= table["score"].iloc[1] > 0
    assert table["score"].iloc[2:].isna().all()
    far = table[table["right.x"] > 2.4].iloc[0]
    assert far["status"] == "error" and "UnreachableError" in far["error"]
    rows = base_placement(request, [region], grid=(5, 1), max_workers=2, progress=False,
                          as_frame=False)
    assert [r["index"] for r in rows] == list(table["index"])
    assert rows[0]["score"] == pytest.approx(table["score"].iloc[0])
    assert rows[0]["min_manipulability"] > 0 and 0 < rows[0]["min_limit_margin"] <= 0.5
