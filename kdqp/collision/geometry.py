"""Collision shapes: validated request shapes turned into kdqp's own exact geometry.

Every shape is described in its own frame (the frame of its ``pose``):

* sphere: a point core (the origin) swept by ``radius``;
* capsule: a segment core from ``(0, 0, −length/2)`` to ``(0, 0, +length/2)`` swept by
  ``radius`` (kdqp's capsule ``length`` is the cylinder part, caps excluded);
* box: a polytope core (the box of half extents ``size/2``), no sweep;
* mesh: the convex hull of its vertices (triangulated with Qhull), no sweep;
* cylinder: along z, centred, ``length`` long; kept as a cylinder (not a polytope).

Sizes and poses are checked here again before any shape reaches python-fcl: sizes
within ``[MIN_SIZE, MAX_SIZE]`` and mesh vertices within ``±MAX_SIZE``
(:mod:`kdqp.bounds`), poses finite. fcl has no checks of its own: it crashes (segfault)
on a NaN transform with signed distance enabled, and on finite sizes from ≈1e155 m
(a box or cylinder against a cylinder).
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

import numpy as np

from kdqp.bounds import MAX_SIZE, MIN_SIZE
from kdqp.errors import KdqpError, RequestError
from kdqp.se3 import Array

#: Smallest accepted hull volume of a mesh, relative to the cube of its extent.
MESH_FLATNESS = 1e-9


class CollisionError(KdqpError):
    """A collision query could not be evaluated (non-finite pose, fcl failure)."""


@dataclass
class Polytope:
    """A convex polytope in a shape frame.

    Attributes:
        vertices: Vertices (V×3) [m].
        triangles: Vertex indices of the hull's triangles (F×3).
        normals: Unique outward facet normals (N×3, unit).
        offsets: Plane offsets of ``normals`` (N,): inside iff ``normals @ x ≤ offsets``.
        edges: Vertex index pairs of the hull's edges (E×2).
        edge_dirs: Unique edge directions (D×3, unit, up to sign).
    """

    vertices: Array
    triangles: Array
    normals: Array
    offsets: Array
    edges: Array
    edge_dirs: Array
    _packed: tuple[Array, Array] | None = field(default=None, repr=False, compare=False)

    @property
    def packed(self) -> tuple[Array, Array]:
        """The polytope as the C kernels take it (built once, read only).

        Returns:
            ``(floats, ints)``: float64 ``[vertices (V×3), normals (N×3), offsets (N),
            edge_dirs (D×3)]`` flattened (shape frame, [m]) and int64 ``[V, N, D, F, E,
            triangles (F×3), edges (E×2)]`` flattened.
        """
        if self._packed is None:
            floats = np.concatenate([np.ravel(self.vertices), np.ravel(self.normals),
                                     np.ravel(self.offsets), np.ravel(self.edge_dirs)])
            tri = np.asarray(self.triangles, dtype=np.int64).reshape(-1, 3)
            edges = np.asarray(self.edges, dtype=np.int64).reshape(-1, 2)
            head = [len(self.vertices), len(self.normals), len(self.edge_dirs), len(tri),
                    len(edges)]
            ints = np.concatenate([np.array(head, dtype=np.int64), tri.ravel(), edges.ravel()])
            floats = np.ascontiguousarray(floats, dtype=np.float64)
            floats.flags.writeable = False
            ints.flags.writeable = False
            self._packed = (floats, ints)
        return self._packed


@dataclass
class CollisionShape:
    """A validated shape in its own frame.

    Attributes:
        kind: ``"sphere"``, ``"capsule"``, ``"box"``, ``"cylinder"`` or ``"mesh"``.
        radius: Sweep radius [m] (sphere, capsule) or cylinder radius; 0 for polytopes.
        half_length: Half length along z [m] (capsule segment, cylinder); 0 otherwise.
        half_extents: Box half extents (3,) [m]; zeros otherwise.
        polytope: The polytope core (box, mesh), else ``None``.
    """

    kind: str
    radius: float = 0.0
    half_length: float = 0.0
    half_extents: Array = field(default_factory=lambda: np.zeros(3))
    polytope: Polytope | None = None
    _fcl: Any = None

    @property
    def box_center(self) -> Array:
        """Centre of the shape's bounding box in its frame (3,) [m]."""
        if self.polytope is not None and self.kind == "mesh":
            return 0.5 * (self.polytope.vertices.min(axis=0) + self.polytope.vertices.max(axis=0))
        return np.zeros(3)

    @property
    def box_half(self) -> Array:
        """Half sizes of the shape's bounding box in its frame (3,) [m]."""
        if self.kind == "box":
            return np.asarray(self.half_extents, dtype=float)
        if self.kind == "mesh":
            assert self.polytope is not None
            v = self.polytope.vertices
            return 0.5 * (v.max(axis=0) - v.min(axis=0))
        r = self.radius
        return np.array([r, r, self.half_length + (r if self.is_swept else 0.0)])

    @property
    def is_swept(self) -> bool:
        """Whether the shape is a point or segment swept by a ball (sphere, capsule)."""
        return self.kind in ("sphere", "capsule")

    def fcl_geometry(self) -> Any:
        """The python-fcl geometry of this shape (built once)."""
        if self._fcl is None:
            import fcl

            if self.kind == "sphere":
                self._fcl = fcl.Sphere(self.radius)
            elif self.kind == "capsule":
                self._fcl = fcl.Capsule(self.radius, 2.0 * self.half_length)
            elif self.kind == "cylinder":
                self._fcl = fcl.Cylinder(self.radius, 2.0 * self.half_length)
            elif self.kind == "box":
                self._fcl = fcl.Box(*(2.0 * self.half_extents))
            else:
                assert self.polytope is not None
                tri = self.polytope.triangles
                faces = np.hstack([np.full((len(tri), 1), 3), tri]).ravel().astype(np.int64)
                self._fcl = fcl.Convex(self.polytope.vertices, len(tri), faces)
        return self._fcl


def _positive(value: float, field: str) -> float:
    """A size within ``[MIN_SIZE, MAX_SIZE]`` [m] (what fcl can take)."""
    try:
        value = float(value)
    except (TypeError, ValueError, OverflowError):
        raise RequestError(field, "must be a number") from None
    if not np.isfinite(value) or value <= 0.0:
        raise RequestError(field, f"must be a finite size > 0 (got {value:.6g})")
    if not MIN_SIZE <= value <= MAX_SIZE:
        raise RequestError(field, f"size {value:.6g} m is out of bounds "
                           f"[{MIN_SIZE:g}, {MAX_SIZE:g}] m")
    return value


def check_pose(pose: Array, field: str) -> Array:
    """Check a 4×4 pose is finite with a proper rotation.

    Raises:
        RequestError: naming ``field`` when it is not.
    """
    pose = np.asarray(pose, dtype=float)
    if pose.shape != (4, 4) or not np.all(np.isfinite(pose)):
        raise RequestError(field, "pose must be a finite 4×4 transform")
    rot = pose[:3, :3]
    if np.max(np.abs(rot.T @ rot - np.eye(3))) > 1e-6 or np.linalg.det(rot) < 0.0:
        raise RequestError(field, "pose rotation is not a proper rotation matrix")
    return pose


def box_polytope(half_extents: Array) -> Polytope:
    """The box of the given half extents as a :class:`Polytope` (8 vertices, 12 edges)."""
    h = np.asarray(half_extents, dtype=float)
    signs = np.array([[x, y, z] for x in (-1, 1) for y in (-1, 1) for z in (-1, 1)], float)
    vertices = signs * h
    edges = np.array([(i, j) for i in range(8) for j in range(i + 1, 8)
                      if np.sum(signs[i] != signs[j]) == 1])
    quads = []
    for axis in range(3):
        for side in (-1.0, 1.0):
            idx = [i for i in range(8) if signs[i, axis] == side]
            a, b, c, d = idx  # binary order: a, b, d, c run around the face
            quads += [(a, b, d), (a, d, c)]
    normals = np.vstack([np.eye(3), -np.eye(3)])
    return Polytope(vertices, np.array(quads), normals, np.concatenate([h, h]), edges,
                    np.eye(3))


def mesh_polytope(vertices: Array, field: str) -> Polytope:
    """Convex hull of mesh vertices as a :class:`Polytope`.

    Raises:
        RequestError: fewer than 4 points, non-finite or coplanar points.
    """
    from scipy.spatial import ConvexHull, QhullError

    v = np.asarray(vertices, dtype=float)
    if v.ndim != 2 or v.shape[1] != 3 or v.shape[0] < 4:
        raise RequestError(field, "a mesh needs at least 4 vertices [x, y, z]")
    if not np.all(np.isfinite(v)):
        raise RequestError(field, "mesh vertices must be finite")
    if np.max(np.abs(v)) > MAX_SIZE:
        raise RequestError(field, f"mesh vertex coordinates must lie within ±{MAX_SIZE:g} m")
    extent = float(np.max(np.ptp(v, axis=0)))
    try:
        hull = ConvexHull(v)
    except QhullError:
        raise RequestError(field, "mesh vertices are coplanar (no volume)") from None
    if extent <= 0.0 or hull.volume <= MESH_FLATNESS * extent**3:
        raise RequestError(field, "mesh vertices are coplanar (no volume)")
    used = np.unique(hull.simplices)
    remap = -np.ones(len(v), dtype=int)
    remap[used] = np.arange(used.size)
    verts = v[used]
    tri = remap[hull.simplices]
    # Orient triangles outward, collect unique facet planes and edges.
    eq = hull.equations  # n·x + off ≤ 0 inside
    normals, offsets = _unique_planes(eq[:, :3], -eq[:, 3])
    edge_set = set()
    for a, b, c in tri:
        for i, j in ((a, b), (b, c), (c, a)):
            edge_set.add((min(i, j), max(i, j)))
    edges = np.array(sorted(edge_set))
    # Keep only true hull edges (between non-coplanar facets) for the edge directions.
    dirs = verts[edges[:, 1]] - verts[edges[:, 0]]
    dirs /= np.linalg.norm(dirs, axis=1, keepdims=True)
    return Polytope(verts, tri, normals, offsets, edges, _unique_dirs(dirs))


def _unique_planes(normals: Array, offsets: Array) -> tuple[Array, Array]:
    """The facet planes, each kept once (coplanar facets of the hull share one)."""
    unit = normals / np.linalg.norm(normals, axis=1, keepdims=True)
    kept = _first_unique(unit, signed=True)
    return unit[kept], np.asarray(offsets, dtype=float)[kept]


def _unique_dirs(dirs: Array) -> Array:
    """The edge directions, each kept once up to sign."""
    return np.asarray(dirs)[_first_unique(np.asarray(dirs), signed=False)]


def _first_unique(units: Array, *, signed: bool) -> Array:
    """Indices of the unit vectors that are not within ``1e-9`` (in ``cos``) of an earlier
    kept one (up to sign unless ``signed``), in order: one vector product per row."""
    kept = np.empty((len(units), 3))
    index: list[int] = []
    for i, u in enumerate(units):
        if index:
            dots = kept[: len(index)] @ u
            if (dots if signed else np.abs(dots)).max() > 1.0 - 1e-9:
                continue
        kept[len(index)] = u
        index.append(i)
    return np.asarray(index, dtype=np.int64)


def make_shape(spec: Any, field: str) -> CollisionShape:
    """Build a :class:`CollisionShape` from a request shape model (or its dict).

    Args:
        spec: A :class:`kdqp.schemas.ShapeSphere` … :class:`kdqp.schemas.ShapeMesh`, or a
            dict with the same fields.
        field: Request field of the shape, for errors (``robots[0].links[2].shape``).

    Raises:
        RequestError: unknown type, non-positive or non-finite size, degenerate mesh.
    """
    data = spec if isinstance(spec, dict) else spec.model_dump()
    kind = data.get("type")
    if kind == "sphere":
        r = _positive(data["radius"], f"{field}.radius")
        return CollisionShape("sphere", radius=r)
    if kind == "capsule":
        r = _positive(data["radius"], f"{field}.radius")
        hl = 0.5 * _positive(data["length"], f"{field}.length")
        return CollisionShape("capsule", radius=r, half_length=hl)
    if kind == "cylinder":
        r = _positive(data["radius"], f"{field}.radius")
        hl = 0.5 * _positive(data["length"], f"{field}.length")
        return CollisionShape("cylinder", radius=r, half_length=hl)
    if kind == "box":
        size = data.get("size")
        if size is None or len(size) != 3:
            raise RequestError(f"{field}.size", "a box needs 3 side lengths")
        h = 0.5 * np.array([_positive(s, f"{field}.size[{i}]") for i, s in enumerate(size)])
        return CollisionShape("box", half_extents=h, polytope=box_polytope(h))
    if kind == "mesh":
        poly = mesh_polytope(data.get("vertices", []), f"{field}.vertices")
        return CollisionShape("mesh", polytope=poly)
    raise RequestError(f"{field}.type", f"unknown shape type {kind!r}")
