"""The viewer's one adapter to kdqp: request + result → the data the page draws.

Every use of kdqp's kinematics and collision code by the viewer is here (the rest of
:mod:`kdqp.viewer` only handles the JSON document this module returns), so a change of
those internals touches this file only. Per sample ``k`` it computes, in the world
frame [m]:

* the pose of every collision shape (robot links, carried-object shapes, obstacles);
* every robot's tool frame and joint "skeleton" (base, joint points, tool);
* the carried object's frame (carry task) and the path of the object or tools;
* the closest checked pair, its witness points and its exact clearance;
* with :class:`MeshFiles`, the pose of every ``<visual>`` shape of inline URDF robots.

Poses are ``[x, y, z, qx, qy, qz, qw]`` (quaternion scalar last), rounded to 1 µm.
"""

from __future__ import annotations

import math
import os
import re
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
from pydantic import ValidationError

from kdqp.collision import CollisionModel, build_model, make_shape
from kdqp.compile import PlanProblem, compile_request
from kdqp.diagnostics import exact_clearance
from kdqp.errors import RequestError
from kdqp.schemas import LinkShape, PlanRequest, PlanResult, RobotSpec, field_path, parse_request
from kdqp.se3 import Array, inverse, matrix_to_quat
from kdqp.system import System

#: Decimals kept of every length [m] and quaternion component in the page data.
DECIMALS = 6
#: Most samples drawn: a longer plan is shown every n-th sample (see :func:`shown_samples`).
MAX_SHOWN_SAMPLES = 3000
#: Largest accepted gap between a result time and the request's sample time [s].
TIME_TOLERANCE = 1e-6


class ViewerError(RequestError):
    """A result that cannot be shown with its request (it does not belong to it, or is
    not a plan result); ``field`` names the part of the result (``result.robots[1].q``)."""


@dataclass
class Compiled:
    """What the viewer needs of a request.

    Attributes:
        problem: The compiled request (validated request, system, scene, sample times).
        model: Its collision model with exact distances of every pair, or ``None``
            without collision shapes.
    """

    problem: PlanProblem
    model: CollisionModel | None

    @property
    def request(self) -> PlanRequest:
        """The validated request."""
        return self.problem.request

    @property
    def system(self) -> System:
        """Its robots and task."""
        return self.problem.system

    @property
    def times(self) -> Array:
        """The request's sample times (K,) [s]."""
        return self.problem.times


def compile_for_view(request: PlanRequest | dict[str, Any]) -> Compiled:
    """Compile a request and build its collision model (exact distances, every pair).

    Shapes are drawn even when the request turns collision avoidance off.

    Raises:
        RequestError: the request is invalid, naming the field.
    """
    req = parse_request(request)
    if not req.collision.enabled:
        req = req.model_copy(update={"collision": req.collision.model_copy(
            update={"enabled": True})})
    problem = compile_request(req, skip_urdf_meshes=True)  # draw what the request holds
    model = None if problem.scene is None else build_model(
        problem.scene, problem.system, problem.collision, influence_distance=np.inf)
    return Compiled(problem, model)


#: Vertex budget of a visual mesh's hull (finer than the collision hulls' default: a hull
#: drawn is not a hull queried at every step).
VISUAL_HULL_VERTICES = 256


@dataclass(frozen=True)
class MeshFiles:
    """Leave to read the mesh files of a request's inline URDF robots (Python API and
    ``kdqp view --mesh-dir`` only; the service never reads files).

    With it, every robot given as ``urdf`` is also drawn by its ``<visual>`` elements
    (a mesh as the convex hull of its vertices), its collision shapes then hidden by
    default.

    Attributes:
        package_dirs: Where ``package://`` URIs resolve: ``{package: folder}`` or folders
            holding packages (as :func:`kdqp.models.from_urdf`).
        base_dir: Folder that relative mesh paths start from (the URDF's own folder).
    """

    package_dirs: Mapping[str, str | os.PathLike[str]] | Sequence[str | os.PathLike[str]] = ()
    base_dir: str | os.PathLike[str] | None = None


#: ``<collision>…</collision>`` elements (dropped to read the visuals through the
#: collision converter).
_COLLISION = re.compile(r"<collision\b.*?</collision\s*>|<collision\b[^>]*/>", re.S)
_VISUAL = re.compile(r"<(/?)visual\b")
_FILENAME = re.compile(r'filename\s*=\s*"([^"]*)"')


def _visuals_as_collisions(urdf: str, base_dir: Path | None) -> str:
    """URDF text whose ``<visual>`` elements stand where its ``<collision>`` ones were."""
    text = _VISUAL.sub(lambda m: f"<{m.group(1)}collision", _COLLISION.sub("", urdf))
    if base_dir is None:
        return text

    def absolute(m: re.Match[str]) -> str:
        name = m.group(1)
        if "://" in name or os.path.isabs(name):
            return m.group(0)
        return f'filename="{(base_dir / name).resolve()}"'

    return _FILENAME.sub(absolute, text)


def visual_links(spec: RobotSpec, files: MeshFiles, field: str) -> list[LinkShape]:
    """The ``<visual>`` shapes of a URDF robot as link shapes (base frame, at ``q = 0``).

    Raises:
        RequestError: the URDF or one of its meshes cannot be read (``field.urdf…``).
    """
    if spec.urdf is None or not spec.base_link or not spec.tool_link:
        return []
    from kdqp.models import from_urdf

    base = None if files.base_dir is None else Path(files.base_dir)
    try:
        visual = from_urdf(_visuals_as_collisions(spec.urdf, base), spec.base_link,
                           spec.tool_link, allow_files=True, package_dirs=files.package_dirs,
                           max_hull_vertices=VISUAL_HULL_VERTICES)
    except RequestError as exc:
        raise RequestError(f"{field}.urdf (visual)", exc.message) from None
    return list(visual.links)


def parse_result(result: PlanResult | dict[str, Any]) -> PlanResult:
    """Validate a result document.

    Raises:
        ViewerError: naming the first invalid field under ``result.``.
    """
    if isinstance(result, PlanResult):
        return result
    if not isinstance(result, dict):
        raise ViewerError("result", f"expected an object, got {type(result).__name__}")
    try:
        return PlanResult.model_validate(result)
    except ValidationError as exc:
        err = exc.errors()[0]
        raise ViewerError(f"result.{field_path(err['loc'])}",
                          str(err.get("msg", "invalid"))[:100]) from None


def _check_match(compiled: Compiled, res: PlanResult) -> list[Array]:
    """Joint values per robot (K×n each) after checking the result fits the request.

    Raises:
        ViewerError: other robots, joint counts or sample times than the request's.
    """
    system, times = compiled.system, compiled.times
    names = [r.name for r in system.robots]
    got = [r.name for r in res.robots]
    if got != names:
        raise ViewerError("result.robots", f"robots {_short(got)} are not the request's "
                          f"robots {_short(names)}")
    t = _numbers(res.t, "result.t").reshape(-1)
    if getattr(compiled.request.task, "timing", "given") == "given":
        _check_times(t, times, compiled.request.dt, res.status)
    else:
        _check_retimed(t, times, compiled.request.dt)
    k = t.size
    qs = []
    for i, (robot, traj) in enumerate(zip(system.robots, res.robots, strict=True)):
        for name in ("q", "qd"):
            arr = _numbers(getattr(traj, name), f"result.robots[{i}].{name}")
            if arr.ndim != 2 or arr.shape != (k, robot.dof):
                raise ViewerError(f"result.robots[{i}].{name}", f"shape {arr.shape} where "
                                  f"robot {robot.name!r} needs {k} samples × {robot.dof} joints")
            if not np.all(np.isfinite(arr)):
                raise ViewerError(f"result.robots[{i}].{name}", "values must be finite")
        qs.append(_numbers(traj.q, f"result.robots[{i}].q"))
    return qs


def _numbers(value: Any, field: str) -> Array:
    """A float array of a result field.

    Raises:
        ViewerError: not numbers, or rows of unequal lengths.
    """
    try:
        return np.asarray(value, dtype=float)
    except (TypeError, ValueError):
        raise ViewerError(field, "must be numbers (a list, or a list of equal-length "
                          "rows)") from None


def _check_times(t: Array, times: Array, dt: float, status: str) -> None:
    """A result on the request's own time grid: the same times (all of them if ``ok``)."""
    k = t.size
    if k == 0 or k > times.size or (status == "ok" and k != times.size):
        raise ViewerError("result.t", f"{k} samples where the request has {times.size} "
                          f"(from t = {times[0]:g} s to {times[-1]:g} s every {dt:g} s)")
    if not np.all(np.abs(t - times[:k]) <= TIME_TOLERANCE):
        i = int(np.argmax(np.abs(t - times[:k])))
        raise ViewerError(f"result.t[{i}]", f"time {t[i]:.6g} s is not the request's "
                          f"sample time {times[i]:.6g} s")


def _check_retimed(t: Array, times: Array, dt: float) -> None:
    """A retimed task (timing ``optimal``/``scaled``): its own duration, the request's step."""
    if t.size == 0 or not np.all(np.isfinite(t)):
        raise ViewerError("result.t", "no finite sample times")
    if abs(t[0] - times[0]) > TIME_TOLERANCE:
        raise ViewerError("result.t[0]", f"starts at {t[0]:.6g} s, not at the request's "
                          f"{times[0]:.6g} s")
    steps = np.diff(t)
    if steps.size and (steps.min() <= 0.0 or steps.max() > dt + TIME_TOLERANCE):
        raise ViewerError("result.t", f"steps from {steps.min():.3g} s to {steps.max():.3g} "
                          f"s where the request steps by {dt:g} s")


def _short(names: list[str]) -> str:
    text = ", ".join(repr(n) for n in names)
    return f"[{text[:80]}{'…' if len(text) > 80 else ''}]"


def _pose7(m: Array) -> list[float]:
    """``[x, y, z, qx, qy, qz, qw]`` of a 4×4 pose, rounded."""
    return [round(float(x), DECIMALS) for x in (*m[:3, 3], *matrix_to_quat(m[:3, :3]))]


def _points(p: Array) -> list[list[float]]:
    return np.round(np.asarray(p, dtype=float), DECIMALS).tolist()


def _shape_doc(element: Any) -> dict[str, Any]:
    """A collision element as the page builds it."""
    return {"name": element.name, "group": element.group, "object": bool(element.is_object),
            "static": element.robot < 0, **_geometry(element.shape)}


def _geometry(s: Any) -> dict[str, Any]:
    """A shape's kind and sizes [m]; a mesh as its hull's outward triangles."""
    doc: dict[str, Any] = {"kind": s.kind}
    if s.kind in ("sphere", "capsule", "cylinder"):
        doc.update(radius=s.radius, length=2.0 * s.half_length)
    elif s.kind == "box":
        doc["size"] = [2.0 * float(h) for h in s.half_extents]
    else:
        v = np.asarray(s.polytope.vertices, dtype=float)
        tri = np.asarray(s.polytope.triangles, dtype=int).copy()
        centre = v.mean(axis=0)
        normal = np.cross(v[tri[:, 1]] - v[tri[:, 0]], v[tri[:, 2]] - v[tri[:, 0]])
        inward = np.einsum("ij,ij->i", normal, v[tri].mean(axis=1) - centre) < 0.0
        tri[inward] = tri[inward][:, ::-1]
        doc.update(vertices=_points(v), triangles=tri.tolist())
    return doc


def _visual_doc(robot: str, link: LinkShape) -> dict[str, Any]:
    """A visual shape of a robot as the page builds it (moves with the robot)."""
    shape = make_shape(link.shape, f"{robot} visual {link.name}")
    return {"name": f"{robot}/{link.name}", "group": robot, "object": False,
            "static": False, **_geometry(shape)}


def _skeleton(system: System, r: int, bodies: Array, tool: Array) -> list[list[float]]:
    """Base origin, each joint's point carried to the current configuration, tool origin."""
    robot = system.robots[r]
    pts = [robot.base_in_world[:3, 3]]
    for j, joint in enumerate(robot.joints):
        p0 = robot.base_in_world @ np.array([*joint.point, 1.0])
        pts.append((bodies[j] @ p0)[:3])
    pts.append(tool[:3, 3])
    return _points(np.array(pts))


def _limits(robot: Any) -> list[dict[str, Any]]:
    def finite(x: float) -> float | None:
        return float(x) if math.isfinite(x) else None

    return [{"name": j.name or f"q{i + 1}", "type": j.type.value, "lower": finite(j.lower),
             "upper": finite(j.upper), "max_velocity": finite(j.max_velocity),
             "max_acceleration": finite(getattr(j, "max_acceleration", math.inf))}
            for i, j in enumerate(robot.joints)]


def scene_data(request: PlanRequest | dict[str, Any], result: PlanResult | dict[str, Any],
               mesh_files: MeshFiles | None = None) -> dict[str, Any]:
    """The page data of a plan: geometry per sample, clearance, joint tables.

    Args:
        request: The planned request (model or JSON dict).
        result: Its result (model or JSON dict), possibly partial (not ``ok``).
        mesh_files: Leave to read the mesh files of inline URDF robots, to draw their
            ``<visual>`` shapes (``None``: no file is read).

    Returns:
        A JSON-compatible dict (see ``static/viewer.js`` for how each key is drawn).

    Raises:
        RequestError: the request is invalid.
        ViewerError: the result is not a plan result, or not one of this request.
    """
    raw = parse_request(request)
    compiled = compile_for_view(raw)
    res = parse_result(result)
    qs = _check_match(compiled, res)
    req, system, model = compiled.request, compiled.system, compiled.model
    plan = _plan_clearance(res, len(qs[0]))
    keep = shown_samples(len(qs[0]), plan)
    qs = [q[keep] for q in qs]
    elements = list(model.elements) if model is not None else []
    visuals = [] if mesh_files is None else [
        (r, link) for r, spec in enumerate(raw.robots)
        for link in visual_links(spec, mesh_files, f"robots[{r}]")]
    return {
        "status": res.status, "message": res.message[:200],
        "t": [round(float(x), 9) for x in np.asarray(res.t, dtype=float)[keep]],
        "sample_index": keep.tolist(), "sample_total": len(res.t),
        "space": req.space, "task": req.task.kind,
        "safety_distance": req.collision.safety_distance,
        "influence_distance": req.collision.influence_distance,
        "shapes": [_shape_doc(e) for e in elements],
        "pair_count": len(model.pairs) if model is not None else 0,
        "visuals": [_visual_doc(system.robots[r].name, link) for r, link in visuals],
        **_frames(compiled, qs, visuals),
        "plan_clearance": None if plan is None else [plan[k] for k in keep],
        "robots": [{"name": robot.name, "joints": _limits(robot), "q": _points(q),
                    "qd": _points(np.asarray(traj.qd, dtype=float)[keep]),
                    **_accelerations(traj, keep, f"result.robots[{i}].qdd")}
                   for i, (robot, q, traj) in enumerate(zip(system.robots, qs, res.robots,
                                                            strict=True))],
    }


def shown_samples(k_total: int, plan_clearance: list[float | None] | None) -> Any:
    """Indices of the samples drawn: all of them up to :data:`MAX_SHOWN_SAMPLES`, else
    every n-th, the last one and the plan's closest one (int array, increasing)."""
    if k_total <= MAX_SHOWN_SAMPLES:
        return np.arange(k_total)
    stride = math.ceil(k_total / (MAX_SHOWN_SAMPLES - 2))
    keep = set(range(0, k_total, stride)) | {k_total - 1}
    known = [(v, k) for k, v in enumerate(plan_clearance or []) if v is not None]
    if known:
        keep.add(min(known)[1])
    return np.array(sorted(keep), dtype=int)


def _frames(compiled: Compiled, qs: list[Array], visuals: list[tuple[int, LinkShape]]
            ) -> dict[str, Any]:
    """Per-sample poses (collision and visual shapes), tools, skeletons, object frame,
    paths and closest pairs."""
    req, system, model = compiled.request, compiled.system, compiled.model
    k_total = qs[0].shape[0]
    carrier = -1
    if req.task.kind == "carry":
        carrier = [r.name for r in system.robots].index(req.task.grasps[0].robot)
    object_in_tool = inverse(system.grasp_in_object[carrier]) if carrier >= 0 else None
    poses, tools, skeletons, objects, visual_poses = [], [], [], [], []
    wit = exact_clearance(compiled.problem, np.hstack(qs))
    rest = [(r, link.after_joint + 1, system.robots[r].base_in_world @ link.pose.matrix())
            for r, link in visuals]  # visual shape frames at q = 0, world
    for k in range(k_total):
        kin = [r.kinematics_with_bodies(q[k]) for r, q in zip(system.robots, qs, strict=True)]
        bodies, tool_poses = [x[2] for x in kin], [x[0] for x in kin]
        if model is not None and model.elements:
            placed = model.place(bodies, tool_poses)
            poses.append([_pose7(m) for m in placed])
        tools.append([_pose7(m) for m in tool_poses])
        if rest:
            visual_poses.append([_pose7(bodies[r][b] @ f) for r, b, f in rest])
        skeletons.append([_skeleton(system, r, bodies[r], tool_poses[r])
                          for r in range(len(system.robots))])
        if object_in_tool is not None:
            objects.append(_pose7(tool_poses[carrier] @ object_in_tool))
    paths = ([[p[:3] for p in objects]] if objects
             else [[t[r][:3] for t in tools] for r in range(len(system.robots))])
    return {
        "poses": poses, "visual_poses": visual_poses, "tools": tools, "skeletons": skeletons,
        "object": objects or None, "paths": paths,
        "closest": {
            "clearance": [round(float(d), 9) if math.isfinite(d) else None
                          for d in wit.clearance],
            "pair": [list(p) if p is not None else None for p in wit.pairs],
            "a": _points(np.nan_to_num(wit.point_a)), "b": _points(np.nan_to_num(wit.point_b)),
        },
    }


def _accelerations(traj: Any, keep: Any, field: str) -> dict[str, Any]:
    """``{"qdd": K×n}`` when the result carries joint accelerations, else ``{}``."""
    qdd = getattr(traj, "qdd", None)
    if qdd is None:
        return {}
    arr = _numbers(qdd, field)
    q = np.asarray(traj.q)
    if arr.shape != q.shape or not np.all(np.isfinite(arr)):
        raise ViewerError(field, f"shape {arr.shape} or values do not match "
                          f"q {q.shape} (finite numbers)")
    return {"qdd": _points(arr[keep])}


def _plan_clearance(res: PlanResult, k_total: int) -> list[float | None] | None:
    """The plan's own clearance per sample (``diagnostics.step_min_clearance_m``)."""
    values = res.diagnostics.step_min_clearance_m
    if not values:
        return None
    out: list[float | None] = [float(v) if math.isfinite(v) and v < 1e299 else None
                               for v in values[:k_total]]
    return out + [None] * (k_total - len(out))
