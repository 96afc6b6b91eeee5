"""Convert a request's URDF robots where their files are (the client side of a service).

A service reads URDF text only and never opens a file a request names, so it cannot
read collision meshes; it refuses a URDF whose chain has ``<collision>`` meshes rather
than plan without them. :func:`convert_request` resolves every ``robots[i].urdf``
locally (a file path or text; meshes through ``package_dirs`` and ``mesh_dir``, see
:func:`kdqp.models.urdf.from_urdf`) into the plain robot entry the service plans: its
``joints``, ``tool`` and collision ``links``, mesh hulls simplified to
``max_hull_vertices`` with their ``hull_error_m``. :class:`kdqp.Client` and
:class:`kdqp.AsyncClient` call it before sending a plan.
"""

from __future__ import annotations

import os
import time
from dataclasses import dataclass
from typing import Any

from kdqp.errors import RequestError
from kdqp.models.hulls import DEFAULT_MAX_HULL_VERTICES, check_budget
from kdqp.models.urdf import PackageDirs, from_urdf, max_hull_error
from kdqp.schemas import PlanRequest

__all__ = ["Converted", "convert_request"]

#: Keys of a robot entry that only describe its URDF source.
_URDF_KEYS = ("urdf", "base_link", "tool_link")


@dataclass(frozen=True)
class Converted:
    """A request with its URDF robots resolved locally.

    Attributes:
        request: The request to send: the input itself when no robot has a ``urdf``,
            else its JSON document with those robots as ``joints``/``tool``/``links``.
        setup_time_s: Wall time of the conversion [s] (files, meshes, hulls).
        hull_error_m: Largest ``hull_error_m`` of the converted mesh shapes [m], or
            ``None`` without converted meshes.
        converted: Indices of the robots converted.
    """

    request: PlanRequest | dict[str, Any]
    setup_time_s: float = 0.0
    hull_error_m: float | None = None
    converted: tuple[int, ...] = ()


def _collision_enabled(doc: dict[str, Any]) -> bool:
    collision = doc.get("collision")
    return not (isinstance(collision, dict) and collision.get("enabled") is False)


def _convert_robot(robot: dict[str, Any], field: str, collision: bool,
                   options: dict[str, Any]) -> tuple[dict[str, Any], float | None]:
    """A robot entry with its URDF resolved, and the largest hull error of its meshes."""
    urdf, base, tool = (robot.get(k) for k in _URDF_KEYS)
    if not isinstance(urdf, str):
        raise RequestError(f"{field}.urdf", "must be URDF text or a file path")
    if not isinstance(base, str) or not isinstance(tool, str) or not base or not tool:
        raise RequestError(f"{field}.urdf", "base_link and tool_link are required with urdf")
    own_links = bool(robot.get("links"))
    try:
        spec = from_urdf(urdf, base, tool, allow_files=True,
                         collision=collision and not own_links, **options)
    except RequestError as exc:
        raise RequestError(f"{field}.{exc.field}", exc.reason) from None
    out = {k: v for k, v in robot.items() if k not in _URDF_KEYS}
    out["joints"] = [j.model_dump(mode="json", exclude_none=True) for j in spec.joints]
    out["tool"] = spec.tool.model_dump(mode="json")
    if not own_links:
        out["links"] = [s.model_dump(mode="json", exclude_none=True) for s in spec.links]
        return out, max_hull_error(spec)
    return out, None


def convert_request(request: PlanRequest | dict[str, Any], *,
                    package_dirs: PackageDirs = (),
                    mesh_dir: str | os.PathLike[str] | None = None,
                    max_hull_vertices: int = DEFAULT_MAX_HULL_VERTICES) -> Converted:
    """Resolve every ``robots[i].urdf`` of a request here, meshes included.

    Args:
        request: A plan request or its JSON document; a robot's ``urdf`` may be text or
            a file path (read here).
        package_dirs: Where ``package://`` mesh URIs resolve: ``{package: folder}`` or
            folders holding packages.
        mesh_dir: Folder that relative mesh paths of URDF *text* resolve from (a URDF
            file's own folder otherwise).
        max_hull_vertices: Vertex budget of each mesh hull (see :mod:`kdqp.models.hulls`).

    Returns:
        The :class:`Converted` request. With ``collision.enabled`` false no mesh is read.
        A robot that gives its own ``links`` keeps them (the URDF's are not read).

    Raises:
        RequestError: naming ``robots[i].urdf…`` (unreadable file or mesh, invalid URDF).
        ValueError: ``max_hull_vertices`` out of range.
    """
    check_budget(max_hull_vertices)
    doc = request.model_dump(mode="json", exclude_unset=True) if isinstance(
        request, PlanRequest) else request
    robots = doc.get("robots") if isinstance(doc, dict) else None
    if not isinstance(robots, list) or not any(
            isinstance(r, dict) and r.get("urdf") is not None for r in robots):
        return Converted(request)
    tic = time.perf_counter()
    options = {"package_dirs": package_dirs, "mesh_dir": mesh_dir,
               "max_hull_vertices": max_hull_vertices}
    collision = _collision_enabled(doc)
    entries, errors, done = [], [], []
    for i, robot in enumerate(robots):
        if not isinstance(robot, dict) or robot.get("urdf") is None:
            entries.append(robot)
            continue
        entry, error = _convert_robot(robot, f"robots[{i}]", collision, options)
        entries.append(entry)
        done.append(i)
        if error is not None:
            errors.append(error)
    return Converted({**doc, "robots": entries}, time.perf_counter() - tic,
                     max(errors) if errors else None, tuple(done))
