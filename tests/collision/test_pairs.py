"""The pair set: link–obstacle, arm–arm, self pairs minus adjacent/overlapping, object
pairs, and the editable ``ignore`` list."""

from __future__ import annotations

from typing import Any

import numpy as np
import pytest

from kdqp.collision import build_model
from kdqp.collision.model import CollisionModel
from kdqp.compile import compile_request
from kdqp.errors import KdqpError
from kdqp.scenes import scene_request
from kdqp.schemas import parse_request
from tests.collision.test_native import kernel_path  # noqa: F401
from tests.conftest import scene_of

#: Every test on the numpy path and on the C kernels.
pytestmark = pytest.mark.usefixtures("kernel_path")


def _model(req: dict[str, Any]) -> CollisionModel:
    r = parse_request(req)
    return build_model(*scene_of(r))


def _names(model: CollisionModel) -> set[frozenset[str]]:
    return {frozenset(p) for p in model.names}


@pytest.fixture(scope="module")
def scene() -> dict[str, Any]:
    req = scene_request("qp")
    req["task"]["object_links"] = [{"name": "part", "after_joint": 0,
                                    "shape": {"type": "box", "size": [0.3, 0.08, 0.04]}}]
    req["robots"][0]["links"].append({"name": "plinth", "after_joint": -1, "shape": {
        "type": "box", "size": [0.2, 0.2, 0.1]}, "pose": {"position": [0, 0, -0.3]}})
    return req


def test_pair_kinds(scene: dict[str, Any]) -> None:
    names = _names(_model(scene))
    links = [f"{r}/{n}" for r in ("left", "right")
             for n in ("carriage", "l1", "l2", "l3", "l4", "l5", "l6")]
    # Every moving link meets the obstacle, every left link every right link.
    assert all(frozenset((n, "pillar")) in names for n in links)
    assert all(frozenset((a, b)) in names for a in links[:7] for b in links[7:])
    # Self pairs: never the same or adjacent body.
    assert frozenset(("left/l1", "left/l2")) not in names
    assert frozenset(("left/l2", "left/l3")) not in names
    assert frozenset(("left/l1", "left/l3")) in names
    assert frozenset(("left/carriage", "left/l2")) in names
    # l2 and l4 overlap at q = 0 (0.089 m apart axis to axis, radii 0.04): skipped.
    assert frozenset(("left/l2", "left/l4")) not in names
    # Static pairs are never checked: the base plinth meets the other arm only.
    assert frozenset(("left/plinth", "pillar")) not in names
    assert frozenset(("left/plinth", "right/l2")) in names
    assert frozenset(("left/plinth", "left/l2")) in names  # body 0 vs body 3
    assert frozenset(("left/plinth", "left/carriage")) not in names  # adjacent
    # The held object meets obstacles, not the arms holding it.
    assert frozenset(("object/part", "pillar")) in names
    assert not any("object/part" in p and ("left/" in "".join(p) or "right/" in "".join(p))
                   for p in map(tuple, names))


def test_ignore_entries(scene: dict[str, Any]) -> None:
    full = _names(_model(scene))
    req = dict(scene, collision={"ignore": [["left/l4", "pillar"], ["right", "left/l1"],
                                            ["object", "pillar"]]})
    names = _names(_model(req))
    removed = full - names
    assert frozenset(("left/l4", "pillar")) in removed
    assert frozenset(("object/part", "pillar")) in removed
    assert {frozenset((f"right/{n}", "left/l1")) for n in
            ("carriage", "l1", "l2", "l3", "l4", "l5", "l6")} <= removed
    assert len(removed) == 9
    assert names <= full


def test_whole_robot_self_ignore_keeps_arm_arm(scene: dict[str, Any]) -> None:
    req = dict(scene, collision={"ignore": [["left", "left"], ["right", "right"]]})
    names = _names(_model(req))
    assert not any(all(n.startswith("left/") for n in p) for p in names)
    assert frozenset(("left/l4", "right/l4")) in names


def test_canonical_order_puts_capsules_first(scene: dict[str, Any]) -> None:
    model = _model(scene)
    for (a, b), kind in zip(model.pairs, model.kind, strict=True):
        sa, sb = model.elements[a].shape, model.elements[b].shape
        assert not (sb.is_swept and not sa.is_swept)
        if kind == 1:
            assert sa.is_swept and sb.kind == "box"


def test_broad_phase_is_a_lower_bound(scene: dict[str, Any]) -> None:
    """Pairs skipped by the AABB phase are truly beyond d_i; candidates are a subset."""
    req = dict(scene, collision={"influence_distance": 0.05})
    model = _model(req)
    exact = _model(req)
    exact.d_i = np.inf
    exact._d_i_sq = np.inf
    rng = np.random.default_rng(1)
    r = parse_request(req)
    system = compile_request(r).system
    for _ in range(5):
        q = rng.uniform(-1.0, 1.0, size=14)
        kin = [rb.kinematics_with_bodies(q[7 * i: 7 * i + 7]) for i, rb in enumerate(system.robots)]
        bodies, tools = [k[2] for k in kin], [k[0] for k in kin]
        cand, sq = model.broad_phase(model.place(bodies, tools))
        full = exact.distances(bodies, tools)
        main = full.sub == 0
        d = np.full(len(model.pairs), np.inf)
        d[full.pairs[main]] = full.distance[main]
        assert np.all(np.sqrt(sq) <= np.maximum(d, 0.0) + 1e-12)
        inside = np.flatnonzero(d <= 0.05)
        assert set(inside.tolist()) <= set(cand.tolist())
        assert cand.size < len(model.pairs)


def test_include_adds_pairs_the_rules_skip(scene: dict[str, Any]) -> None:
    """Adjacent, overlapping-at-q=0 and object–holder pairs are checked when stated."""
    full = _names(_model(scene))
    req = dict(scene, collision={"include": [["left/l2", "left/l3"], ["left/l2", "left/l4"],
                                             ["object/part", "left/l2"]]})
    names = _names(_model(req))
    added = names - full
    assert added == {frozenset(("left/l2", "left/l3")), frozenset(("left/l2", "left/l4")),
                     frozenset(("object/part", "left/l2"))}
    assert full <= names


def test_include_of_a_whole_robot_adds_only_moving_pairs(scene: dict[str, Any]) -> None:
    names = _names(_model(dict(scene, collision={"include": [["left", "left"]]})))
    assert frozenset(("left/l1", "left/l2")) in names  # adjacent bodies move
    # The plinth (base) and the carriage's neighbours: no same-body pair ever appears.
    assert all(len(p) == 2 for p in names)
    assert frozenset(("left/plinth", "left/carriage")) in names


def test_ignore_wins_over_include(scene: dict[str, Any]) -> None:
    req = dict(scene, collision={"include": [["left", "left"]],
                                 "ignore": [["left/l1", "left/l2"]]})
    names = _names(_model(req))
    assert frozenset(("left/l1", "left/l2")) not in names
    assert frozenset(("left/l2", "left/l3")) in names


@pytest.mark.parametrize("entry", [["left/plinth", "pillar"],  # both static
                                   ["object/part", "left/l6"],  # the object on the tool body
                                   ["pillar", "pillar"]])
def test_include_of_pairs_that_cannot_move_is_refused(scene: dict[str, Any],
                                                      entry: list[str]) -> None:
    req = dict(scene, collision={"include": [["left/l1", "left/l2"], entry]})
    with pytest.raises(KdqpError, match="never move relative") as info:
        _model(req)
    assert getattr(info.value, "field", None) == "collision.include[1]"


def test_include_of_an_unknown_shape_is_refused(scene: dict[str, Any]) -> None:
    with pytest.raises(KdqpError, match="unknown collision shape 'left/l9'") as info:
        _model(dict(scene, collision={"include": [["left/l9", "left/l1"]]}))
    assert getattr(info.value, "field", None) == "collision.include[0]"
