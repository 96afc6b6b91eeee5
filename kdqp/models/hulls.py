"""Convex hulls of mesh vertices, simplified to a vertex budget with their added error.

A link mesh's convex hull can have hundreds of vertices; the collision terms' cost per
step grows with the vertices, facets and edge directions of each hull, and the README's
step figures are for hulls of about 30 vertices. :func:`simplify_hull` keeps at most
``max_vertices`` vertices and stays **conservative** (a superset of the original hull):

1. the full hull's vertices (Qhull);
2. if there are more than the budget, a subset chosen greedily: a spread-out
   tetrahedron (as Quickhull starts), then repeatedly the vertex farthest outside the
   hull of those kept (by plane distance), until the budget is reached;
3. that inner hull scaled about its centroid just enough to enclose every original
   vertex (so the simplified hull contains the original one).

Its **added distance error** ``error_m`` is the Hausdorff distance between the two
hulls, computed exactly from their vertices (the distance to a convex set is convex, so
its largest value over a polytope is at a vertex): the largest distance of a simplified
vertex from the original hull, and of an original vertex from the simplified hull (0 up
to rounding, as it encloses them). A clearance computed with the simplified hull is
never larger than the true one, and smaller by at most ``error_m``.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np
from scipy.spatial import ConvexHull, QhullError

from kdqp.collision.distance import closest_on_triangles
from kdqp.se3 import Array

__all__ = ["DEFAULT_MAX_HULL_VERTICES", "MAX_HULL_VERTICES", "MIN_HULL_VERTICES", "Hull",
           "HullError", "check_budget", "distance_to_hull", "simplify_hull"]

#: Default vertex budget of a mesh's convex hull (``max_hull_vertices``).
DEFAULT_MAX_HULL_VERTICES = 32
#: Smallest vertex budget (a tetrahedron).
MIN_HULL_VERTICES = 4
#: Largest vertex budget accepted.
MAX_HULL_VERTICES = 4096


class HullError(ValueError):
    """Points without a solid convex hull (fewer than 4, coplanar, non-finite)."""


@dataclass(frozen=True)
class Hull:
    """A (possibly simplified) convex hull.

    Attributes:
        vertices: Its vertices (m×3) [m], in the frame of the input points.
        original_vertices: Number of vertices of the full convex hull.
        error_m: Hausdorff distance between this hull and the full one [m]; 0 when
            nothing was simplified. This hull contains the full one.
    """

    vertices: Array
    original_vertices: int
    error_m: float

    @property
    def simplified(self) -> bool:
        """Whether vertices were dropped."""
        return len(self.vertices) < self.original_vertices


def _hull(points: Array) -> ConvexHull:
    try:
        hull = ConvexHull(points)
    except (QhullError, ValueError) as exc:
        raise HullError(f"no solid convex hull: {str(exc).splitlines()[0][:80]}") from None
    if len(hull.vertices) < 4 or float(hull.volume) <= 0.0:
        raise HullError("no solid convex hull (flat)")
    return hull


def distance_to_hull(points: Array, hull_vertices: Array) -> Array:
    """Euclidean distance of points to the solid convex hull of ``hull_vertices``.

    The closest point of a convex polytope to an outside point lies on a facet whose
    plane has the point on its outer side, so only those triangles are searched.

    Args:
        points: P×3 [m].
        hull_vertices: m×3 [m] (m ≥ 4, not coplanar).

    Returns:
        (P,) distances [m]: 0 inside, else the distance to the nearest hull triangle.
    """
    pts = np.asarray(points, dtype=np.float64).reshape(-1, 3)
    hull = _hull(np.asarray(hull_vertices, dtype=np.float64))
    eq = hull.equations  # one plane per triangle of hull.simplices
    plane = pts @ eq[:, :3].T + eq[:, 3]
    out = np.zeros(len(pts))
    tri = hull.points[hull.simplices]
    for i in np.flatnonzero(plane.max(axis=1) > 0.0):
        _, dist = closest_on_triangles(pts[i:i + 1], tri[plane[i] > 0.0])
        out[i] = dist.min()
    return out


def _tetrahedron(points: Array) -> list[int]:
    """Indices of 4 spread-out, non-coplanar points (as Quickhull starts): the farthest
    from the centroid, the farthest from it, the farthest from their line, the farthest
    from the plane of the three."""
    a = int(np.argmax(np.linalg.norm(points - points.mean(axis=0), axis=1)))
    b = int(np.argmax(np.linalg.norm(points - points[a], axis=1)))
    u = (points[b] - points[a]) / np.linalg.norm(points[b] - points[a])
    rel = points - points[a]
    c = int(np.argmax(np.linalg.norm(rel - np.outer(rel @ u, u), axis=1)))
    normal = np.cross(points[b] - points[a], points[c] - points[a])
    d = int(np.argmax(np.abs(rel @ normal)))
    return [a, b, c, d]


def _greedy_subset(points: Array, budget: int) -> Array:
    """Indices of at most ``budget`` hull vertices: each next one the farthest outside
    (largest plane distance) the hull of those kept. Past 8 kept, a round adds up to one
    in 8 more at once, each the farthest beyond a different facet (so that a large budget
    takes O(log budget) hull builds, not O(budget))."""
    keep = _tetrahedron(points)
    while len(keep) < budget:
        eq = _hull(points[keep]).equations
        plane = points @ eq[:, :3].T + eq[:, 3]  # V×F plane distances
        facet = plane.argmax(axis=1)
        excess = plane[np.arange(len(points)), facet]
        order = np.argsort(-excess)
        order = order[excess[order] > 0.0]
        if order.size == 0:
            break
        _, first = np.unique(facet[order], return_index=True)  # farthest per facet
        best = order[np.sort(first)]  # by excess, descending
        room = min(budget - len(keep), max(1, len(keep) // 8))
        keep.extend(int(k) for k in best[:room])
    return np.asarray(keep)


def _enclosing(sub: Array, points: Array) -> Array:
    """``sub`` scaled about its centroid until its hull holds every one of ``points``."""
    eq = _hull(sub).equations  # n·y + d ≤ 0 inside
    centre = sub.mean(axis=0)
    depth = -(eq[:, :3] @ centre + eq[:, 3])  # > 0: the centroid is inside
    gauge = ((points - centre) @ eq[:, :3].T) / depth
    # A hair more than needed, so that rounding leaves no original vertex outside.
    grow = max(1.0, float(gauge.max())) * (1.0 + 4.0 * np.finfo(float).eps)
    return centre + grow * (sub - centre)


def check_budget(max_vertices: Any) -> int:
    """``max_vertices`` as a vertex budget.

    Raises:
        ValueError: not an integer in ``[MIN_HULL_VERTICES, MAX_HULL_VERTICES]``.
    """
    if isinstance(max_vertices, bool) or not isinstance(max_vertices, int | np.integer) or \
            not MIN_HULL_VERTICES <= max_vertices <= MAX_HULL_VERTICES:
        raise ValueError(f"max_hull_vertices must be an integer in [{MIN_HULL_VERTICES}, "
                         f"{MAX_HULL_VERTICES}]")
    return int(max_vertices)


def simplify_hull(points: Array, max_vertices: int = DEFAULT_MAX_HULL_VERTICES) -> Hull:
    """Convex hull of ``points`` with at most ``max_vertices`` vertices, enclosing them.

    Args:
        points: N×3 points [m] (N ≥ 4, not coplanar, finite).
        max_vertices: Vertex budget, in ``[MIN_HULL_VERTICES, MAX_HULL_VERTICES]``.

    Returns:
        The :class:`Hull`: the full hull when it fits the budget (``error_m`` 0), else
        the simplified superset (see the module notes) and its Hausdorff error [m].

    Raises:
        HullError: the points have no solid hull.
        ValueError: ``max_vertices`` out of range.
    """
    budget = check_budget(max_vertices)
    pts = np.asarray(points, dtype=np.float64)
    if pts.ndim != 2 or pts.shape[1] != 3 or pts.shape[0] < 4:
        raise HullError("needs at least 4 points [x, y, z]")
    if not np.all(np.isfinite(pts)):
        raise HullError("points must be finite")
    full = pts[_hull(pts).vertices]
    if len(full) <= budget:
        return Hull(full, len(full), 0.0)
    out = _enclosing(full[_greedy_subset(full, budget)], full)
    out = out[_hull(out).vertices]
    error = max(float(distance_to_hull(out, full).max()),
                float(distance_to_hull(full, out).max()))
    return Hull(out, len(full), error)
