"""URDF import: the chain from a base link to a tool link in the paper's form.

A URDF describes a tree of links joined by joints; each joint carries an ``<origin>``
(the joint frame in the parent link frame, ``xyz`` [m] and fixed-axis ``rpy`` [rad],
``R = Rz(yaw) Ry(pitch) Rx(roll)``), an ``<axis>`` in the joint frame and a child link
whose frame *is* the joint frame. :func:`from_urdf` walks the tree from ``tool_link`` up
to ``base_link``, composes the origins at ``q = 0`` and gives, per moving joint, the
axis ``s`` and a point ``s_o`` (the joint frame origin) **in the base-link frame**
(the paper's Table 1 form, :class:`~kdqp.schemas.JointSpec`), and the tool frame at
``q = 0`` in the base-link frame.

* ``revolute`` and ``continuous`` joints become revolute joints (continuous ones without
  position limits), ``prismatic`` joints prismatic ones; ``fixed`` joints are folded
  into the next body. ``floating`` and ``planar`` joints and ``<mimic>`` joints on the
  chain are rejected (they are not 1-DOF independent joints).
* Limits ``lower``/``upper`` [rad] or [m] and ``velocity`` [rad/s] or [m/s] come from
  ``<limit>`` (absent ``lower``/``upper`` default to 0 as in the URDF specification);
  ``<safety_controller>`` soft limits are ignored. URDF exporters write
  zeros for limits they do not know, so ``lower == upper`` means "no position limits"
  and ``velocity="0"`` "no speed limit" (a joint that cannot move is a ``fixed`` one).
* ``<collision>`` elements of the links on the chain (and of links fixed to them) become
  :class:`~kdqp.schemas.LinkShape` entries placed in the base frame at ``q = 0``, with
  ``after_joint`` the index of the last chain joint that moves them (``-1``: the base):
  ``box``, ``cylinder`` (along z, as in URDF), ``sphere`` and ``capsule``; ``mesh``
  elements become the convex hull of the mesh vertices (through ``trimesh``, the
  ``mesh`` extra) **only when files may be opened** (below), simplified to at most
  ``max_hull_vertices`` vertices (default
  :data:`~kdqp.models.hulls.DEFAULT_MAX_HULL_VERTICES`) as a hull enclosing the full one,
  with its added distance error in the shape's ``hull_error_m`` [m]
  (:mod:`kdqp.models.hulls`). Links moved by joints off the chain (e.g. gripper
  fingers) are left out.

Files: the HTTP service passes the URDF inline, and must never open a path a request
names. :func:`from_urdf` therefore accepts **text only** (a string whose first
non-blank character is ``<``) unless the caller passes ``allow_files=True``; only then
does it read a file path and mesh files (``package://`` URIs through ``package_dirs``,
``file://`` URIs and paths relative to the URDF's folder). :func:`load_urdf` is the
file-reading entry point for user code. Without ``allow_files`` mesh collision elements
are skipped (``on_mesh="skip"``, the default) or refused (``on_mesh="refuse"``: what the
request compiler asks for, so that a server never drops a robot's mesh collision
geometry silently; :class:`kdqp.Client` converts such URDFs locally instead).

The XML is parsed with the standard library parser after a guard: at most
:data:`MAX_URDF_BYTES`, and no ``<!DOCTYPE``/``<!ENTITY`` declarations (a URDF needs
none; this rules out entity-expansion attacks).

Numbers are held within the bounds of :mod:`kdqp.bounds`: ``<origin xyz>`` within
:data:`~kdqp.bounds.MAX_COORDINATE`, ``rpy`` and position limits within
:data:`~kdqp.bounds.MAX_JOINT_POSITION`, ``velocity`` within
:data:`~kdqp.bounds.MAX_JOINT_SPEED`, mesh ``scale`` within
:data:`~kdqp.bounds.MAX_MESH_SCALE`, and the converted joints, tool and shapes pass the
request schema's bounds.

Every problem raises :class:`URDFError` (a :class:`~kdqp.errors.RequestError`) whose
``field`` names the culprit: ``urdf``, ``base_link``, ``tool_link``,
``urdf.joint[NAME]`` or ``urdf.link[NAME]``. Messages repeat at most
:data:`~kdqp.errors.ECHO_LIMIT` characters of any name or attribute, and never pydantic's
own text.
"""

from __future__ import annotations

import math
import os
import re
import xml.etree.ElementTree as ET
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Literal

import numpy as np
from pydantic import ValidationError

from kdqp import bounds
from kdqp.errors import RequestError, abbreviate
from kdqp.models.hulls import (
    DEFAULT_MAX_HULL_VERTICES,
    Hull,
    HullError,
    check_budget,
    simplify_hull,
)
from kdqp.schemas import JointSpec, LinkShape, Pose, RobotSpec, request_error
from kdqp.se3 import Array

#: Largest URDF text accepted [bytes].
MAX_URDF_BYTES = 20_000_000

#: Where ``package://`` URIs resolve: ``{package: folder}`` or folders holding packages.
PackageDirs = Mapping[str, "str | os.PathLike[str]"] | Sequence["str | os.PathLike[str]"]

_DECLARATION = re.compile(r"<!\s*(DOCTYPE|ENTITY)", re.IGNORECASE)


class URDFError(RequestError):
    """A URDF that cannot be converted; ``field`` names the element at fault."""


def _joint_field(name: str) -> str:
    return f"urdf.joint[{abbreviate(name)}]"


def _link_field(name: str) -> str:
    return f"urdf.link[{abbreviate(name)}]"


def _schema_error(exc: ValidationError, where: str, what: str = "") -> URDFError:
    """The :class:`URDFError` of a converted element the request schema refuses."""
    err = request_error(exc)
    inner = "" if err.field == "request" else f"{err.field}: "
    return URDFError(where, f"{what}{inner}{err.reason}")


@dataclass
class _Joint:
    name: str
    type: str
    parent: str
    child: str
    origin: Array
    axis: Array
    lower: float | None
    upper: float | None
    velocity: float | None
    mimic: bool


@dataclass
class _Link:
    name: str
    element: ET.Element
    collisions: list[ET.Element] = field(default_factory=list)


@dataclass
class _Tree:
    name: str
    links: dict[str, _Link]
    joints: dict[str, _Joint]
    parent_joint: dict[str, str]  # child link -> joint name


def rpy_matrix(rpy: Sequence[float]) -> Array:
    """Rotation of URDF fixed-axis roll-pitch-yaw angles [rad]: ``Rz(y) Ry(p) Rx(r)`` (3×3)."""
    r, p, y = (float(a) for a in rpy)
    cr, sr, cp, sp, cy, sy = (math.cos(r), math.sin(r), math.cos(p), math.sin(p),
                              math.cos(y), math.sin(y))
    return np.array([
        [cy * cp, cy * sp * sr - sy * cr, cy * sp * cr + sy * sr],
        [sy * cp, sy * sp * sr + cy * cr, sy * sp * cr - cy * sr],
        [-sp, cp * sr, cp * cr],
    ])


def _floats(text: str | None, count: int, where: str, what: str,
            default: Sequence[float] | None = None, limit: float | None = None) -> list[float]:
    """``count`` numbers of an attribute, each finite and within ``±limit`` if given."""
    if text is None:
        if default is None:
            raise URDFError(where, f"{what} is missing")
        return list(default)
    shown = repr(abbreviate(text))
    try:
        values = [float(x) for x in text.split()]
    except ValueError:
        raise URDFError(where, f"{what} {shown} is not a list of numbers") from None
    if len(values) != count:
        raise URDFError(where, f"{what} {shown} needs {count} numbers")
    if not all(math.isfinite(v) for v in values):
        raise URDFError(where, f"{what} {shown} is not finite")
    if limit is not None and any(abs(v) > limit for v in values):
        raise URDFError(where, f"{what} {shown} is out of bounds (|value| ≤ {limit:g})")
    return values


def _origin(element: ET.Element | None, where: str) -> Array:
    """4×4 pose of an ``<origin>`` element (identity when absent)."""
    out = np.eye(4)
    if element is None:
        return out
    xyz = _floats(element.get("xyz"), 3, where, "origin xyz", (0.0, 0.0, 0.0),
                  bounds.MAX_COORDINATE)
    rpy = _floats(element.get("rpy"), 3, where, "origin rpy", (0.0, 0.0, 0.0),
                  bounds.MAX_JOINT_POSITION)
    out[:3, :3] = rpy_matrix(rpy)
    out[:3, 3] = xyz
    return out


def _optional_float(element: ET.Element, key: str, where: str) -> float | None:
    text = element.get(key)
    if text is None:
        return None
    return _floats(text, 1, where, f"limit {key}")[0]


def _parse_text(text: str) -> ET.Element:
    if len(text.encode("utf-8", errors="replace")) > MAX_URDF_BYTES:
        raise URDFError("urdf", f"is larger than {MAX_URDF_BYTES} bytes")
    if _DECLARATION.search(text):
        raise URDFError("urdf", "DOCTYPE and ENTITY declarations are not accepted")
    try:
        root = ET.fromstring(text)
    except ET.ParseError as exc:
        raise URDFError("urdf", f"is not well-formed XML ({exc})") from None
    if root.tag != "robot":
        raise URDFError("urdf", f"root element is <{abbreviate(root.tag)}>, expected <robot>")
    return root


def _read_links(root: ET.Element) -> dict[str, _Link]:
    links: dict[str, _Link] = {}
    for el in root.findall("link"):
        name = el.get("name")
        if not name:
            raise URDFError("urdf", "a <link> has no name")
        if name in links:
            raise URDFError(_link_field(name), "is declared twice")
        links[name] = _Link(name, el, el.findall("collision"))
    return links


def _joint_links(el: ET.Element, where: str, links: dict[str, _Link],
                 parent_joint: dict[str, str]) -> tuple[str, str]:
    """``(parent, child)`` link names of a ``<joint>``, checked against the tree so far."""
    parent_el, child_el = el.find("parent"), el.find("child")
    parent = parent_el.get("link") if parent_el is not None else None
    child = child_el.get("link") if child_el is not None else None
    if not parent or not child:
        raise URDFError(where, "needs <parent link=...> and <child link=...>")
    for role, link in (("parent", parent), ("child", child)):
        if link not in links:
            raise URDFError(where, f"{role} link {abbreviate(link)!r} is not declared")
    if parent == child:
        raise URDFError(where, f"joins link {abbreviate(parent)!r} to itself (a loop)")
    if child in parent_joint:
        raise URDFError(where, f"link {abbreviate(child)!r} already has parent joint "
                        f"{abbreviate(parent_joint[child])!r}: the joints form a loop, "
                        "not a tree")
    return parent, child


def _read_joint(el: ET.Element, links: dict[str, _Link], joints: dict[str, _Joint],
                parent_joint: dict[str, str]) -> _Joint:
    name = el.get("name")
    if not name:
        raise URDFError("urdf", "a <joint> has no name")
    where = _joint_field(name)
    if name in joints:
        raise URDFError(where, "is declared twice")
    kind = el.get("type")
    if kind not in ("revolute", "continuous", "prismatic", "fixed", "floating", "planar"):
        raise URDFError(where, f"unknown joint type {abbreviate(kind)!r}")
    parent, child = _joint_links(el, where, links, parent_joint)
    axis_el = el.find("axis")
    axis = np.array(_floats(axis_el.get("xyz") if axis_el is not None else None, 3,
                            where, "axis xyz", (1.0, 0.0, 0.0), bounds.MAX_AXIS_COMPONENT))
    lower = upper = velocity = None
    limit = el.find("limit")
    if limit is not None:  # bounds are checked on the chain only (_joint_limits)
        lower = _optional_float(limit, "lower", where) or 0.0  # URDF defaults: 0
        upper = _optional_float(limit, "upper", where) or 0.0
        velocity = _optional_float(limit, "velocity", where)
    return _Joint(name, kind, parent, child, _origin(el.find("origin"), where), axis,
                  lower, upper, velocity, el.find("mimic") is not None)


def _check_acyclic(links: dict[str, _Link], joints: dict[str, _Joint],
                   parent_joint: dict[str, str]) -> None:
    """Every link must lead up to a root: no cycles."""
    done: set[str] = set()
    for start in links:
        trail: list[str] = []
        on_trail: set[str] = set()
        link = start
        while link not in done and link in parent_joint:
            if link in on_trail:
                cycle = [abbreviate(x, 40) for x in [*trail[trail.index(link):], link][:8]]
                more = " ..." if len(trail) - trail.index(link) + 1 > 8 else ""
                raise URDFError(_joint_field(parent_joint[link]),
                                f"closes a loop of links ({' <- '.join(cycle)}{more})")
            trail.append(link)
            on_trail.add(link)
            link = joints[parent_joint[link]].parent
        done.update(trail)


def _read_tree(root: ET.Element) -> _Tree:
    links = _read_links(root)
    joints: dict[str, _Joint] = {}
    parent_joint: dict[str, str] = {}
    for el in root.findall("joint"):
        joint = _read_joint(el, links, joints, parent_joint)
        joints[joint.name] = joint
        parent_joint[joint.child] = joint.name
    _check_acyclic(links, joints, parent_joint)
    return _Tree(root.get("name") or "robot", links, joints, parent_joint)


def _path_to(tree: _Tree, base_link: str, tool_link: str) -> list[_Joint]:
    """Joints from ``base_link`` down to ``tool_link``, base first."""
    if base_link not in tree.links:
        raise URDFError("base_link", f"link {abbreviate(base_link)!r} is not in the URDF")
    if tool_link not in tree.links:
        raise URDFError("tool_link", f"link {abbreviate(tool_link)!r} is not in the URDF")
    path: list[_Joint] = []
    link, seen = tool_link, {tool_link}
    while link != base_link:
        joint_name = tree.parent_joint.get(link)
        if joint_name is None:
            raise URDFError("tool_link", f"link {abbreviate(tool_link)!r} is not below base "
                            f"link {abbreviate(base_link)!r} (the chain up from it ends at "
                            f"{abbreviate(link)!r})")
        joint = tree.joints[joint_name]
        path.append(joint)
        link = joint.parent
        if link in seen:
            raise URDFError(_joint_field(joint_name), "closes a loop of links")
        seen.add(link)
    path.reverse()
    return path


def _joint_limits(joint: _Joint, where: str) -> tuple[float | None, float | None, float | None]:
    """``(lower, upper, velocity)`` of a chain joint, ``None`` where there is no limit."""
    lower, upper = joint.lower, joint.upper
    if joint.type == "continuous":
        lower = upper = None
    if lower is not None and upper is not None and lower > upper:
        raise URDFError(where, f"limit lower {lower:.9g} exceeds upper {upper:.9g}")
    if lower is not None and lower == upper:  # exporters' "unspecified" (0, 0)
        lower = upper = None
    velocity = joint.velocity
    if velocity is not None and velocity < 0.0:
        raise URDFError(where, f"limit velocity {velocity:.9g} is negative")
    if velocity == 0.0:  # exporters' "unspecified"
        velocity = None
    for key, value, limit in (("lower", lower, bounds.MAX_JOINT_POSITION),
                              ("upper", upper, bounds.MAX_JOINT_POSITION),
                              ("velocity", velocity, bounds.MAX_JOINT_SPEED)):
        if value is not None and abs(value) > limit:
            raise URDFError(where, f"limit {key} {value:.9g} is out of bounds "
                            f"(|value| ≤ {limit:g})")
    return lower, upper, velocity


def _joint_spec(joint: _Joint, frame_in_base: Array) -> JointSpec:
    where = _joint_field(joint.name)
    if joint.type in ("floating", "planar"):
        raise URDFError(where, f"{joint.type} joints are not supported on the chain "
                        "(kdqp chains have 1-DOF joints)")
    if joint.mimic:
        raise URDFError(where, "mimic joints are not supported on the chain (the joint "
                        "would not move independently)")
    norm = float(np.linalg.norm(joint.axis))
    if norm < bounds.MIN_AXIS_NORM:
        raise URDFError(where, "axis has zero length")
    axis = frame_in_base[:3, :3] @ (joint.axis / norm)
    lower, upper, velocity = _joint_limits(joint, where)
    try:
        return JointSpec(type="prismatic" if joint.type == "prismatic" else "revolute",
                         axis=[float(a) for a in axis],
                         point=[float(p) for p in frame_in_base[:3, 3]],
                         pitch=0.0, lower=lower, upper=upper, max_velocity=velocity,
                         name=joint.name)
    except ValidationError as exc:  # e.g. the composed origins end beyond MAX_COORDINATE
        raise _schema_error(exc, where) from None


# --------------------------------------------------------------------- collision shapes


def _package_candidates(filename: str, base_dir: Path | None,
                        package_dirs: PackageDirs) -> list[Path]:
    """Where a ``package://`` URI may resolve, in order."""
    package, _, inner = filename[len("package://"):].partition("/")
    candidates: list[Path] = []
    if isinstance(package_dirs, Mapping):
        if package in package_dirs:
            candidates.append(Path(package_dirs[package]) / inner)
    else:
        for d in package_dirs:
            candidates += [Path(d) / package / inner, Path(d) / inner]
    if base_dir is not None:  # a URDF inside its package: <pkg>/urdf/x.urdf
        candidates += [up / inner for up in (base_dir, *base_dir.parents) if up.name == package]
    return candidates


def _resolve_mesh(filename: str, base_dir: Path | None,
                  package_dirs: PackageDirs, where: str) -> Path:
    """Local path of a mesh URI (``package://``, ``file://`` or relative)."""
    shown = repr(abbreviate(filename))
    if filename.startswith("package://"):
        for c in _package_candidates(filename, base_dir, package_dirs):
            if c.is_file():
                return c
        raise URDFError(where, f"mesh {shown} not found (give package_dirs)")
    if filename.startswith("file://"):
        path = Path(filename[len("file://"):])
    elif "://" in filename:
        raise URDFError(where, f"mesh URI scheme of {shown} is not supported")
    else:
        path = Path(filename)
        if not path.is_absolute() and base_dir is not None:
            path = base_dir / path
    if not path.is_file():
        raise URDFError(where, f"mesh file {abbreviate(str(path))!r} not found")
    return path


def mesh_hull(path: str | os.PathLike[str], scale: Sequence[float] = (1.0, 1.0, 1.0),
              max_vertices: int = DEFAULT_MAX_HULL_VERTICES) -> Hull:
    """Convex hull of a mesh file (STL, OBJ, DAE, ...) within a vertex budget, in its frame.

    Args:
        path: Mesh file read by ``trimesh`` (the ``mesh`` extra).
        scale: Per-axis scale applied to the vertices (URDF ``scale``).
        max_vertices: Vertex budget of the hull (:func:`kdqp.models.hulls.simplify_hull`).

    Returns:
        The :class:`~kdqp.models.hulls.Hull`: at most ``max_vertices`` vertices [m],
        enclosing the mesh, and its added distance error ``error_m`` [m].

    Raises:
        RequestError: on ``urdf``: trimesh missing, unreadable file, no solid hull.
    """
    try:
        import trimesh
    except ImportError:  # pragma: no cover - depends on the environment
        raise RequestError("urdf", "mesh collision needs trimesh (pip install "
                           "kdqp[mesh])") from None
    shown = repr(abbreviate(str(path)))
    try:
        loaded: Any = trimesh.load(str(path), force="mesh")
    except Exception as exc:  # trimesh raises many types (ImportError: DAE without pycollada)
        raise RequestError("urdf", f"cannot read mesh {shown}: {abbreviate(str(exc))}") from None
    vertices = np.asarray(loaded.vertices, dtype=np.float64) * np.asarray(scale, dtype=np.float64)
    if vertices.shape[0] < 4:
        raise RequestError("urdf", f"mesh {shown} has fewer than 4 vertices")
    try:
        return simplify_hull(vertices, max_vertices)
    except HullError as exc:
        raise RequestError("urdf", f"mesh {shown} has {exc}") from None


def mesh_hull_vertices(path: str | os.PathLike[str], scale: Sequence[float] = (1.0, 1.0, 1.0),
                       max_vertices: int = DEFAULT_MAX_HULL_VERTICES) -> Array:
    """Vertices (m×3) [m] of :func:`mesh_hull`: at most ``max_vertices``, enclosing the mesh."""
    return mesh_hull(path, scale, max_vertices).vertices


def _mesh_shape(element: ET.Element, where: str, files: dict[str, Any]) -> dict[str, Any] | None:
    """Shape document of a ``<mesh>`` (its convex hull); ``None`` when files are closed and
    meshes are skipped."""
    if not files["allow"]:
        if files["on_mesh"] == "refuse":
            raise URDFError(where, "has a mesh collision shape, and mesh files cannot be "
                            "read on the server: convert the URDF where its meshes are "
                            "(kdqp.Client does, or kdqp.models.load_urdf), or disable "
                            "collision")
        return None
    filename = element.get("filename")
    if not filename:
        raise URDFError(where, "mesh has no filename")
    scale = _floats(element.get("scale"), 3, where, "mesh scale", (1.0, 1.0, 1.0),
                    bounds.MAX_MESH_SCALE)
    path = _resolve_mesh(filename, files["base_dir"], files["package_dirs"], where)
    key = (str(path), tuple(scale))
    if key not in files["cache"]:
        try:
            files["cache"][key] = mesh_hull(path, scale, files["max_vertices"])
        except URDFError:
            raise
        except RequestError as exc:
            raise URDFError(where, exc.reason) from None
    hull: Hull = files["cache"][key]
    return {"type": "mesh", "vertices": hull.vertices.tolist(),
            "hull_error_m": hull.error_m}


def _shape(geometry: ET.Element, where: str, files: dict[str, Any]) -> dict[str, Any] | None:
    """Shape document of a ``<geometry>`` child, or ``None`` to skip it."""
    for child in geometry:
        tag = child.tag
        if tag == "box":
            return {"type": "box", "size": _floats(child.get("size"), 3, where, "box size")}
        if tag == "sphere":
            return {"type": "sphere",
                    "radius": _floats(child.get("radius"), 1, where, "sphere radius")[0]}
        if tag in ("cylinder", "capsule"):
            return {"type": tag,
                    "radius": _floats(child.get("radius"), 1, where, f"{tag} radius")[0],
                    "length": _floats(child.get("length"), 1, where, f"{tag} length")[0]}
        if tag == "mesh":
            return _mesh_shape(child, where, files)
        raise URDFError(where, f"unknown geometry <{abbreviate(tag)}>")
    raise URDFError(where, "collision has an empty <geometry>")


def _link_shapes(tree: _Tree, link: _Link, link_in_base: Array, after_joint: int,
                 files: dict[str, Any]) -> list[LinkShape]:
    out = []
    many = len(link.collisions) > 1
    where = _link_field(link.name)
    for i, col in enumerate(link.collisions):
        geometry = col.find("geometry")
        if geometry is None:
            raise URDFError(where, f"collision {i} has no <geometry>")
        shape = _shape(geometry, where, files)
        if shape is None:
            continue
        pose = link_in_base @ _origin(col.find("origin"), where)
        label = col.get("name") or (f"{link.name}:{i}" if many else link.name)
        try:
            out.append(LinkShape.model_validate({"name": label, "after_joint": after_joint,
                                                 "shape": shape,
                                                 "pose": Pose.from_matrix(pose).model_dump()}))
        except ValidationError as exc:
            raise _schema_error(exc, where, f"collision {i}: ") from None
    return out


def _fixed_children(tree: _Tree) -> dict[str, list[_Joint]]:
    """Fixed joints by parent link."""
    out: dict[str, list[_Joint]] = {}
    for j in tree.joints.values():
        if j.type == "fixed":
            out.setdefault(j.parent, []).append(j)
    return out


def _read_source(text_or_path: str, allow_files: bool) -> tuple[str, Path | None]:
    """URDF text and the folder of its file (``None`` for text)."""
    if not isinstance(text_or_path, str):
        raise URDFError("urdf", f"expected a string, got {type(text_or_path).__name__}")
    text = text_or_path.lstrip("\ufeff \t\r\n")
    if text.startswith("<"):
        return text, None
    if not allow_files:
        raise URDFError("urdf", "is not URDF text (it must start with '<'); file paths "
                        "are only read by load_urdf() or from_urdf(..., allow_files=True)")
    path = Path(text_or_path)
    if not path.is_file():
        raise URDFError("urdf", f"file {abbreviate(text_or_path)!r} not found")
    if path.stat().st_size > MAX_URDF_BYTES:
        raise URDFError("urdf", f"file is larger than {MAX_URDF_BYTES} bytes")
    return path.read_text(encoding="utf-8"), path.resolve().parent


@dataclass
class _Conversion:
    """The chain's joints and collision shapes, gathered base first."""

    tree: _Tree
    files: dict[str, Any] | None  # None: no collision shapes
    on_chain: set[str]
    fixed: dict[str, list[_Joint]]
    joints: list[JointSpec] = field(default_factory=list)
    shapes: list[LinkShape] = field(default_factory=list)

    def add_shapes(self, link: str, pose: Array, after: int) -> None:
        """Shapes of ``link`` and of the links fixed to it off the chain (iterative)."""
        if self.files is None:
            return
        stack = [(link, pose)]
        while stack:
            name, at = stack.pop()
            self.shapes.extend(_link_shapes(self.tree, self.tree.links[name], at, after,
                                            self.files))
            stack.extend((j.child, at @ j.origin) for j in reversed(self.fixed.get(name, []))
                         if j.child not in self.on_chain)

    def walk(self, base_link: str, chain: list[_Joint]) -> Array:
        """Gather joints and shapes along ``chain``; the tool frame in the base frame (4×4)."""
        link_in_base = np.eye(4)
        self.add_shapes(base_link, link_in_base, -1)
        for joint in chain:
            link_in_base = link_in_base @ joint.origin
            if joint.type == "fixed":
                if joint.mimic:
                    raise URDFError(_joint_field(joint.name), "mimic on a fixed joint")
            else:
                self.joints.append(_joint_spec(joint, link_in_base))
            self.add_shapes(joint.child, link_in_base, len(self.joints) - 1)
        return link_in_base


# -------------------------------------------------------------------------- entry points


def from_urdf(text_or_path: str, base_link: str, tool_link: str, name: str | None = None, *,
              allow_files: bool = False,
              package_dirs: PackageDirs = (),
              collision: bool = True,
              mesh_dir: str | os.PathLike[str] | None = None,
              max_hull_vertices: int = DEFAULT_MAX_HULL_VERTICES,
              on_mesh: Literal["skip", "refuse"] = "skip") -> RobotSpec:
    """Convert the URDF chain from ``base_link`` to ``tool_link`` to a robot model.

    Args:
        text_or_path: URDF text (first non-blank character ``<``); a file path only
            with ``allow_files=True``.
        base_link: Link whose frame becomes the robot base frame.
        tool_link: Link whose frame becomes the tool frame; must lie below
            ``base_link`` in the tree.
        name: Robot name (default: the URDF's ``<robot name>``).
        allow_files: Whether a path and mesh files may be opened (Python API only; the
            HTTP service never sets it).
        package_dirs: Where ``package://`` URIs resolve: ``{package: folder}`` or a
            list of folders holding packages.
        collision: Whether to import ``<collision>`` shapes.
        mesh_dir: Folder relative mesh paths resolve from (with ``allow_files``;
            default: the URDF file's folder, or the working directory for text).
        max_hull_vertices: Vertex budget of each mesh's convex hull (4 … 4096; see
            :mod:`kdqp.models.hulls`); the shape's ``hull_error_m`` reports its error.
        on_mesh: Without ``allow_files``: ``"skip"`` mesh collision elements, or
            ``"refuse"`` them (a :class:`URDFError` naming the link).

    Returns:
        The robot as a :class:`~kdqp.schemas.RobotSpec` (joints in the base-link frame
        at ``q = 0``, tool at ``q = 0``, identity base pose, collision ``links``).

    Raises:
        URDFError: naming the field at fault (``urdf``, ``base_link``, ``tool_link``,
            ``urdf.joint[NAME]``, ``urdf.link[NAME]``, ``max_hull_vertices``).
    """
    try:
        check_budget(max_hull_vertices)
    except ValueError as exc:
        raise URDFError("max_hull_vertices", str(exc)) from None
    text, base_dir = _read_source(text_or_path, allow_files)
    if mesh_dir is not None:
        base_dir = Path(mesh_dir).resolve()
    tree = _read_tree(_parse_text(text))
    chain = _path_to(tree, base_link, tool_link)
    files = {"allow": allow_files, "base_dir": base_dir, "package_dirs": package_dirs,
             "cache": {}, "max_vertices": max_hull_vertices, "on_mesh": on_mesh}
    work = _Conversion(tree, files if collision else None,
                       {base_link} | {j.child for j in chain},
                       _fixed_children(tree) if collision else {})
    tool = work.walk(base_link, chain)
    if not work.joints:
        raise URDFError("tool_link", f"the chain from {abbreviate(base_link)!r} to "
                        f"{abbreviate(tool_link)!r} has no moving joint")
    try:
        return RobotSpec(name=name or tree.name, joints=work.joints,
                         tool=Pose.from_matrix(tool), links=work.shapes)
    except ValidationError as exc:  # the tool beyond MAX_COORDINATE, a too long name
        err = request_error(exc)
        where = "tool_link" if (err.field or "").startswith("tool") else "urdf"
        raise URDFError(where, f"{err.field}: {err.reason}") from None


def load_urdf(path: str | os.PathLike[str], base_link: str, tool_link: str,
              name: str | None = None, *,
              package_dirs: PackageDirs = (),
              collision: bool = True,
              max_hull_vertices: int = DEFAULT_MAX_HULL_VERTICES) -> RobotSpec:
    """Read a URDF file (and its collision meshes) into a robot model (user code only).

    Args:
        path: URDF file.
        base_link: Base link name.
        tool_link: Tool link name.
        name: Robot name (default: the URDF's).
        package_dirs: Where ``package://`` mesh URIs resolve (see :func:`from_urdf`).
        collision: Whether to import collision shapes.
        max_hull_vertices: Vertex budget of each mesh hull (see :func:`from_urdf`);
            :func:`max_hull_error` gives the largest added error [m].

    Returns:
        The :class:`~kdqp.schemas.RobotSpec` (see :func:`from_urdf`).
    """
    p = Path(path)
    if not p.is_file():
        raise URDFError("urdf", f"file {str(p)!r} not found")
    return from_urdf(str(p), base_link, tool_link, name, allow_files=True,
                     package_dirs=package_dirs, collision=collision,
                     max_hull_vertices=max_hull_vertices)


def max_hull_error(spec: RobotSpec) -> float | None:
    """Largest ``hull_error_m`` [m] of a robot's mesh shapes (``None``: none reported)."""
    errors = [s.shape.hull_error_m for s in spec.links
              if s.shape.type == "mesh" and s.shape.hull_error_m is not None]
    return max(errors) if errors else None


def link_names(text: str) -> list[str]:
    """Names of the links of URDF text (to pick ``base_link`` and ``tool_link``)."""
    return list(_read_tree(_parse_text(text)).links)


__all__ = ["DEFAULT_MAX_HULL_VERTICES", "MAX_URDF_BYTES", "URDFError", "from_urdf",
           "link_names", "load_urdf", "max_hull_error", "mesh_hull", "mesh_hull_vertices",
           "rpy_matrix"]
