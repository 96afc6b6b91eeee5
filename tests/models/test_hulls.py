"""Mesh hulls simplified to a vertex budget: the budget holds, the hull encloses the
original, and the reported error bounds the distance between the two hulls (checked by
an independent computation: a non-negative least-squares projection onto the hull)."""

from __future__ import annotations

from importlib.metadata import distribution
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from scipy.optimize import nnls
from scipy.spatial import ConvexHull

from kdqp.models.hulls import DEFAULT_MAX_HULL_VERTICES, HullError, simplify_hull
from kdqp.models.urdf import URDFError, from_urdf, load_urdf, max_hull_error

ROBOTS = Path(str(distribution("example-robot-data").locate_file(
    "cmeel.prefix/share/example-robot-data/robots")))
XARM_LINK2 = ROBOTS / "xarm_description/meshes/xarm7/visual/link2.stl"
PANDA = ROBOTS / "panda_description/urdf/panda.urdf"


def hull_distance(point: np.ndarray, vertices: np.ndarray) -> float:
    """Distance of ``point`` to the convex hull of ``vertices``: min |Vᵀλ − p| over the
    simplex, the sum constraint as a heavily weighted extra row (scipy's NNLS)."""
    weight = 1e4
    a = np.vstack([vertices.T, weight * np.ones(len(vertices))])
    lam, _ = nnls(a, np.append(point, weight))
    return float(np.linalg.norm(vertices.T @ (lam / lam.sum()) - point))


def _xarm_vertices() -> np.ndarray:
    import trimesh

    mesh: Any = trimesh.load(XARM_LINK2, force="mesh")
    return np.asarray(mesh.vertices, dtype=float)


def _cloud() -> np.ndarray:
    rng = np.random.default_rng(3)
    pts = rng.normal(size=(400, 3))
    return 0.1 * pts / np.linalg.norm(pts, axis=1, keepdims=True) * [1.0, 0.6, 2.0]


@pytest.mark.parametrize("points", [_xarm_vertices(), _cloud()], ids=["xarm-link2", "cloud"])
@pytest.mark.parametrize("budget", [4, 8, DEFAULT_MAX_HULL_VERTICES])
def test_budget_enclosure_and_error_bound(points: np.ndarray, budget: int) -> None:
    full = points[ConvexHull(points).vertices]
    assert len(full) > budget
    hull = simplify_hull(points, budget)
    assert 4 <= len(hull.vertices) <= budget and hull.simplified
    assert hull.original_vertices == len(full)
    # Independent distances: original vertices outside the simplified hull (none: it
    # encloses them), and simplified vertices outside the original hull (its growth).
    inward = max(hull_distance(p, hull.vertices) for p in full)
    outward = max(hull_distance(p, full) for p in hull.vertices)
    assert inward <= 1e-9
    assert hull.error_m >= max(inward, outward) - 1e-9
    assert hull.error_m == pytest.approx(outward, abs=1e-7)  # exact, not just a bound
    assert outward > 0.0  # a real simplification
    eq = ConvexHull(hull.vertices).equations
    assert (full @ eq[:, :3].T + eq[:, 3]).max() <= 1e-12


def test_error_vanishes_within_budget() -> None:
    points = _xarm_vertices()
    full = points[ConvexHull(points).vertices]
    exact = simplify_hull(points, len(full))
    assert exact.error_m == 0.0 and not exact.simplified
    assert sorted(map(tuple, exact.vertices)) == sorted(map(tuple, full))
    # More vertices, smaller error.
    errors = [simplify_hull(points, b).error_m for b in (8, 32, 128, 700)]
    assert errors == sorted(errors, reverse=True) and errors[-1] < 0.1 * errors[0]


def test_bad_inputs() -> None:
    with pytest.raises(HullError):
        simplify_hull(np.array([[0, 0, 0], [1, 0, 0], [0, 1, 0], [1, 1, 0.0]]))
    with pytest.raises(HullError):
        simplify_hull(np.zeros((3, 3)))
    for budget in (3, 5000, 32.0, True):
        with pytest.raises(ValueError):
            simplify_hull(_cloud(), budget)  # type: ignore[arg-type]


def test_load_urdf_keeps_the_budget_and_reports_the_error() -> None:
    dirs = {"example-robot-data": ROBOTS.parent}
    spec = load_urdf(PANDA, "panda_link0", "panda_hand", package_dirs=dirs)
    meshes = [s.shape for s in spec.links if s.shape.type == "mesh"]
    assert len(meshes) == 9
    assert all(len(m.vertices) <= DEFAULT_MAX_HULL_VERTICES for m in meshes)
    errors = [m.hull_error_m for m in meshes]
    assert all(e is not None and e > 0.0 for e in errors)
    assert max_hull_error(spec) == max(errors)  # type: ignore[type-var]
    exact = load_urdf(PANDA, "panda_link0", "panda_hand", package_dirs=dirs,
                      max_hull_vertices=4096)
    assert max_hull_error(exact) == 0.0
    with pytest.raises(URDFError) as info:
        load_urdf(PANDA, "panda_link0", "panda_hand", package_dirs=dirs, max_hull_vertices=2)
    assert info.value.field == "max_hull_vertices" and "4096" in info.value.reason


def test_text_meshes_refused_on_demand(tmp_path: Path) -> None:
    text = PANDA.read_text()
    with pytest.raises(URDFError) as info:
        from_urdf(text, "panda_link0", "panda_hand", on_mesh="refuse")
    assert info.value.field == "urdf.link[panda_link0]"
    assert "cannot be read on the server" in info.value.reason
    assert from_urdf(text, "panda_link0", "panda_hand", on_mesh="refuse",
                     collision=False).links == []
    # Text plus a mesh folder: relative mesh paths resolve from it.
    (tmp_path / "m").mkdir()
    import trimesh

    trimesh.creation.box((0.1, 0.2, 0.3)).export(tmp_path / "m" / "box.stl")
    urdf = ('<robot name="r"><link name="a"/><link name="b"><collision><geometry>'
            '<mesh filename="m/box.stl"/></geometry></collision></link>'
            '<joint name="j" type="revolute"><parent link="a"/><child link="b"/>'
            '<axis xyz="0 0 1"/><limit lower="-1" upper="1" velocity="1"/></joint></robot>')
    (shape,) = from_urdf(urdf, "a", "b", allow_files=True, mesh_dir=tmp_path).links
    assert shape.shape.type == "mesh" and len(shape.shape.vertices) == 8
    assert shape.shape.hull_error_m == 0.0


def test_clearance_with_simplified_hulls_is_conservative_within_the_error() -> None:
    """Along a Panda plan, the clearance with 16-vertex hulls is never above the one with
    the full hulls, and below it by at most twice the reported error (two shapes)."""
    import kdqp
    from kdqp.compile import robot_from_spec
    from kdqp.diagnostics import clearance_along
    from kdqp.schemas import Pose

    dirs = {"example-robot-data": ROBOTS.parent}
    q0 = [0.0, -0.785, 0.0, -2.356, 0.0, 1.571, 0.785]
    specs = [load_urdf(PANDA, "panda_link0", "panda_hand", name="arm", package_dirs=dirs,
                       max_hull_vertices=budget) for budget in (16, 4096)]
    start = robot_from_spec(specs[0], "arm").tool_in_world(q0)
    end = start.copy()
    end[:3, 3] += [0.0, 0.1, 0.05]
    poses = [Pose.from_matrix(m).model_dump() for m in (start, end)]

    def request(spec: Any) -> dict[str, Any]:
        return {"robots": [spec.model_dump(mode="json", exclude_none=True) | {"q0": q0}],
                "obstacles": [{"name": "ball", "shape": {"type": "sphere", "radius": 0.05},
                               "pose": {"position": [0.45, 0.2, 0.45]}}],
                "task": {"kind": "track", "tools": [{"robot": "arm", "trajectory": {
                    "times": [0.0, 0.5], "poses": poses}}]}, "dt": 0.05}

    simple, full = request(specs[0]), request(specs[1])
    result = kdqp.plan(simple)
    assert result.status == "ok", result.message
    error = result.diagnostics.max_hull_error_m
    assert error is not None and error == max_hull_error(specs[0]) and error > 0.0
    ours, _ = clearance_along(simple, result)
    true, _ = clearance_along(full, result)
    assert np.all(ours <= true + 1e-9)
    assert np.all(true <= ours + 2.0 * error + 1e-9)
    assert np.max(true - ours) > 0.0
