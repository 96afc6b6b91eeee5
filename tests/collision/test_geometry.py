"""Collision geometry: request validation naming the field, shape construction, guards."""

from __future__ import annotations

import copy
import math
from typing import Any

import numpy as np
import pytest

import kdqp
from kdqp.bounds import MAX_SIZE, MIN_SIZE
from kdqp.collision.distance import shape_distance
from kdqp.collision.geometry import CollisionError, box_polytope, check_pose, make_shape
from kdqp.errors import KdqpError, RequestError
from kdqp.scenes import scene_request


@pytest.fixture(scope="module")
def base() -> dict[str, Any]:
    return scene_request("qp")


def _field(base: dict[str, Any], mutate: Any) -> str | None:
    req = copy.deepcopy(base)
    mutate(req)
    with pytest.raises(KdqpError) as info:
        kdqp.plan(req)
    return info.value.field


@pytest.mark.parametrize(("mutate", "field"), [
    (lambda r: r["robots"][0]["links"][1]["shape"].update(radius=0.0),
     "robots[0].links[1].shape.radius"),
    (lambda r: r["robots"][1]["links"][2]["shape"].update(length=-0.1),
     "robots[1].links[2].shape.length"),
    (lambda r: r["obstacles"][0]["shape"].update(size=[0.1, 0.0, 0.1]),
     "obstacles[0].shape.size[1]"),
    (lambda r: r["obstacles"][0]["shape"].update(size=[0.1, -1.0, 0.1]),
     "obstacles[0].shape.size[1]"),
    (lambda r: r["obstacles"][0]["pose"].update(position=[math.nan, 0.0, 0.0]),
     "obstacles[0].pose.position[0]"),
    (lambda r: r["robots"][0]["links"][1]["pose"].update(quat_xyzw=[0, 0, 0, math.inf]),
     "robots[0].links[1].pose.quat_xyzw[3]"),
    (lambda r: r["obstacles"].append({"name": "m", "shape": {
        "type": "mesh", "vertices": [[0, 0, 0], [1, 0, 0], [0, 1, 0]]}}),
     "obstacles[1].shape.vertices"),
    (lambda r: r["obstacles"].append({"name": "m", "shape": {
        "type": "mesh", "vertices": [[0, 0, 0], [1, 0, 0], [0, 1, 0], [1, 1, 0]]}}),
     "obstacles[1].shape.vertices"),
    (lambda r: r["obstacles"].append({"name": "m", "shape": {"type": "cone", "radius": 1.0}}),
     "obstacles[1].shape"),
    (lambda r: r.update(collision={"ignore": [["left/l2", "no-such-link"]]}),
     "collision.ignore[0]"),
    (lambda r: r.update(collision={"ignore": [["left/l2", "right/l2"], ["ghost", "pillar"]]}),
     "collision.ignore[1]"),
    (lambda r: r["robots"][0]["links"][1].update(after_joint=7),
     "robots[0].links[1].after_joint"),
    (lambda r: r["obstacles"].append(copy.deepcopy(r["obstacles"][0])), "obstacles[1].name"),
])
def test_bad_geometry_names_the_field(base: dict[str, Any], mutate: Any, field: str) -> None:
    assert _field(base, mutate) == field


def test_coplanar_mesh_message_says_why(base: dict[str, Any]) -> None:
    req = copy.deepcopy(base)
    req["obstacles"].append({"name": "flat", "shape": {
        "type": "mesh", "vertices": [[0, 0, 0], [1, 0, 0], [0, 1, 0], [1, 1, 0], [2, 3, 0]]}})
    with pytest.raises(RequestError, match="coplanar"):
        kdqp.plan(req)


@pytest.mark.parametrize(("spec", "field"), [
    ({"type": "sphere", "radius": 0.0}, "s.radius"),
    ({"type": "sphere", "radius": math.nan}, "s.radius"),
    ({"type": "capsule", "radius": 0.1, "length": -1.0}, "s.length"),
    ({"type": "cylinder", "radius": math.inf, "length": 1.0}, "s.radius"),
    ({"type": "box", "size": [1.0, 1.0, 0.0]}, "s.size[2]"),
    ({"type": "box", "size": [1.0, 1.0]}, "s.size"),
    ({"type": "mesh", "vertices": [[0, 0, 0], [1, 0, 0], [0, 1, 0]]}, "s.vertices"),
    ({"type": "mesh", "vertices": [[0, 0, 0], [1, 0, 0], [0, 1, 0], [0, 0, math.nan]]},
     "s.vertices"),
    ({"type": "mesh", "vertices": [[0, 0, 0], [1, 1, 1], [2, 2, 2], [3, 3, 3]]}, "s.vertices"),
    ({"type": "torus", "radius": 1.0}, "s.type"),
])
def test_make_shape_rejects_bad_sizes_before_fcl(spec: dict[str, Any], field: str) -> None:
    """The library path (no pydantic) checks again: fcl itself accepts anything."""
    with pytest.raises(RequestError) as info:
        make_shape(spec, "s")
    assert info.value.field == field


def test_check_pose_rejects_non_finite_and_improper() -> None:
    bad = np.eye(4)
    bad[0, 3] = math.nan
    with pytest.raises(RequestError, match="finite"):
        check_pose(bad, "p")
    mirror = np.diag([1.0, 1.0, -1.0, 1.0])
    with pytest.raises(RequestError, match="rotation"):
        check_pose(mirror, "p")
    assert np.array_equal(check_pose(np.eye(4), "p"), np.eye(4))


def test_non_finite_pose_never_reaches_fcl(monkeypatch: pytest.MonkeyPatch) -> None:
    """NaN with signed distance segfaults python-fcl: kdqp raises a KdqpError first."""
    import fcl

    def boom(*_: Any) -> float:
        raise AssertionError("fcl.distance must not be called with a NaN pose")

    monkeypatch.setattr(fcl, "distance", boom)
    cyl = make_shape({"type": "cylinder", "radius": 0.1, "length": 0.5}, "c")
    box = make_shape({"type": "box", "size": [1, 1, 1]}, "b")
    pose = np.eye(4)
    pose[1, 3] = math.nan
    for a, b in ((cyl, box), (box, cyl), (box, box)):
        with pytest.raises(CollisionError):
            shape_distance(a, pose, b, np.eye(4))


def test_shapes_have_the_requested_dimensions() -> None:
    cap = make_shape({"type": "capsule", "radius": 0.1, "length": 0.6}, "c")
    assert cap.radius == 0.1 and cap.half_length == pytest.approx(0.3)
    np.testing.assert_allclose(cap.box_half, [0.1, 0.1, 0.4])
    box = make_shape({"type": "box", "size": [0.2, 0.4, 0.6]}, "b")
    np.testing.assert_allclose(box.half_extents, [0.1, 0.2, 0.3])
    poly = box_polytope(np.array([0.1, 0.2, 0.3]))
    assert poly.vertices.shape == (8, 3) and poly.edges.shape == (12, 2)
    assert poly.triangles.shape == (12, 3)
    # Every triangle lies on a face of the box.
    tri = poly.vertices[poly.triangles]
    assert np.all(np.any(np.all(np.isclose(np.abs(tri), [0.1, 0.2, 0.3]), axis=1), axis=1))
    mesh = make_shape({"type": "mesh", "vertices": [[0, 0, 0], [1, 0, 0], [0, 1, 0],
                                                    [0, 0, 1], [0.1, 0.1, 0.1]]}, "m")
    assert mesh.polytope is not None
    assert mesh.polytope.vertices.shape == (4, 3)  # the interior point is dropped
    assert mesh.polytope.normals.shape == (4, 3)


@pytest.mark.parametrize(("spec", "field"), [
    ({"type": "cylinder", "radius": 1e160, "length": 1e160}, "s.radius"),
    ({"type": "cylinder", "radius": 0.1, "length": 1e160}, "s.length"),
    ({"type": "box", "size": [1e155, 1.0, 1.0]}, "s.size[0]"),
    ({"type": "capsule", "radius": 1e-300, "length": 1.0}, "s.radius"),
    ({"type": "sphere", "radius": 5e-324}, "s.radius"),
    ({"type": "mesh", "vertices": [[0, 0, 0], [1e200, 0, 0], [0, 1, 0], [0, 0, 1]]},
     "s.vertices"),
])
def test_make_shape_rejects_sizes_out_of_bounds(spec: dict[str, Any], field: str) -> None:
    """Issue 15 item 2: fcl segfaults on finite sizes from ≈1e155 (box or cylinder against
    a cylinder): they are refused before any fcl object is built."""
    with pytest.raises(RequestError) as info:
        make_shape(spec, "s")
    assert info.value.field == field
    assert "bounds" in info.value.reason or "±" in info.value.reason


def test_sizes_at_the_bounds_are_safe_for_fcl() -> None:
    """The largest and smallest admitted sizes give finite fcl distances (cylinder pairs)."""
    big, small = MAX_SIZE, MIN_SIZE
    shapes = [make_shape({"type": "cylinder", "radius": big, "length": big}, "a"),
              make_shape({"type": "cylinder", "radius": small, "length": small}, "b"),
              make_shape({"type": "box", "size": [big, big, big]}, "c"),
              make_shape({"type": "box", "size": [small, small, small]}, "d")]
    far = np.eye(4)
    far[0, 3] = 3.0 * big
    for a in shapes[:2]:
        for b in shapes:
            got = shape_distance(a, np.eye(4), b, far)
            assert math.isfinite(got.distance) and got.distance > 0.0


@pytest.mark.parametrize(("shape", "field"), [
    ({"type": "cylinder", "radius": 1e160, "length": 1e160}, "obstacles[1].shape.radius"),
    ({"type": "box", "size": [1e155, 1e155, 1e155]}, "obstacles[1].shape.size[0]"),
])
def test_huge_obstacles_against_cylinder_links_are_request_errors(
        base: dict[str, Any], shape: dict[str, Any], field: str) -> None:
    req = copy.deepcopy(base)
    req["robots"][0]["links"][1]["shape"] = {"type": "cylinder", "radius": 0.05, "length": 0.2}
    req["obstacles"].append({"name": "huge", "shape": shape})
    assert _field(req, lambda r: None) == field
