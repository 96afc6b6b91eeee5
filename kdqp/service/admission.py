"""Admission of a plan request: size cap, strict JSON, the request limits, validation.

Order of the checks (each answers with a structured error, never a 500); the first
three cost no parsing and run in the event loop, the rest in a compiling worker process
(:func:`admit`; decoding and validation hold the GIL for long, so a thread would still
stall the event loop):

1. A too large ``Content-Length`` is refused before any read (413, by
   :class:`kdqp.service.middleware.GuardMiddleware`); ``Content-Type`` must be JSON (415).
2. The body is read chunk by chunk and refused as soon as it passes
   ``max_body_bytes`` (413).
3. The overload check: the request takes its place in the worker pool (and the job
   store), or is answered 503 ``Overloaded`` at once, before any parsing.
4. Strict JSON: ``NaN``, ``Infinity``, ``-Infinity`` and numbers that overflow a float
   (``1e400``) are refused (422) naming the field but never echoing the value; a too
   deep nesting is a 422 too.
5. Counts (robots, joints per robot, waypoints, obstacles, mesh vertices) are checked on
   the raw document before the (more expensive) validation: 413 naming the limit.
6. :func:`kdqp.compile.compile_request` with the settings' limits
   (:meth:`~kdqp.service.settings.Settings.request_limits`): validation (422 naming the
   field), inline URDF conversion (its chain's joints held to ``max_joints``), samples,
   and every other count (413 ``LimitExceeded`` naming the field and the setting). The
   compiling worker answers the pickled :class:`~kdqp.compile.PlanProblem`, which the
   server forwards unopened to a planning worker: the request is parsed once.
"""

from __future__ import annotations

import json
import math
from collections.abc import Callable, Iterator
from dataclasses import dataclass
from typing import Any

from starlette.requests import Request

from kdqp.compile import PlanProblem, compile_request
from kdqp.errors import LimitError
from kdqp.service.errors import AnswerError, ApiError
from kdqp.service.pool import Place, WorkerPool
from kdqp.service.settings import RESULT_BYTES_PER_VALUE, Settings
from kdqp.service.worker import compile_message, split_compiled


def limit_error(field: str, what: str, count: int, name: str, settings: Settings) -> ApiError:
    """413 for ``count`` ``what`` at ``field`` beyond the setting ``name``."""
    maximum = getattr(settings, name)
    return ApiError(413, "LimitExceeded",
                    f"{field}: {count} {what} exceed the limit {name} = {maximum} "
                    f"(KDQP_{name.upper()})", field=field, limit=name)


def check_content_type(value: str | None) -> None:
    """Refuse a non-JSON ``Content-Type`` with 415."""
    media = (value or "").split(";", 1)[0].strip().lower()
    if media != "application/json" and not (media.startswith("application/")
                                            and media.endswith("+json")):
        raise ApiError(415, "UnsupportedMediaType",
                       "the body must be JSON (Content-Type: application/json)")


class _NonFinite:
    """Marker put in place of a non-finite number while decoding."""

    def __repr__(self) -> str:
        return "<non-finite>"


_NON_FINITE = _NonFinite()


def decode_json(body: bytes) -> Any:
    """Strict JSON decoding.

    Raises:
        ApiError: 422 for malformed JSON, a non-finite number (naming its field) or a too
            deep nesting.
    """
    found = False

    def constant(_name: str) -> Any:
        nonlocal found
        found = True
        return _NON_FINITE

    def number(text: str) -> Any:
        nonlocal found
        value = float(text)
        if math.isfinite(value):
            return value
        found = True
        return _NON_FINITE

    try:
        doc = json.loads(body, parse_constant=constant, parse_float=number)
    except RecursionError:
        raise ApiError(422, "RequestError", "the JSON nesting is too deep",
                       field="request") from None
    except json.JSONDecodeError as exc:
        raise ApiError(422, "RequestError", f"invalid JSON: {exc.msg} (line {exc.lineno}, "
                       f"column {exc.colno})", field="request") from None
    except (ValueError, UnicodeDecodeError) as exc:
        reason = "not UTF-8" if isinstance(exc, UnicodeDecodeError) else "a number is too long"
        raise ApiError(422, "RequestError", f"invalid JSON: {reason}", field="request") from None
    if found:
        raise ApiError(422, "RequestError",
                       f"{_find(doc)}: non-finite numbers are not accepted (JSON allows "
                       "finite numbers only)", field=_find(doc))
    return doc


def _find(doc: Any) -> str:
    """Path of the first non-finite marker in ``doc`` (iterative: no recursion limit)."""
    stack: list[tuple[Any, str]] = [(doc, "")]
    while stack:
        node, path = stack.pop()
        if node is _NON_FINITE:
            return path or "request"
        if isinstance(node, dict):
            stack.extend((v, f"{path}.{k}" if path else str(k))
                         for k, v in reversed(list(node.items())))
        elif isinstance(node, list):
            stack.extend((v, f"{path}[{i}]") for i, v in reversed(list(enumerate(node))))
    return "request"


def _list(node: Any, key: str) -> list[Any]:
    value = node.get(key) if isinstance(node, dict) else None
    return value if isinstance(value, list) else []


def _dict(node: Any, key: str) -> dict[str, Any]:
    value = node.get(key) if isinstance(node, dict) else None
    return value if isinstance(value, dict) else {}


def _trajectories(doc: Any) -> Iterator[tuple[str, dict[str, Any]]]:
    task = _dict(doc, "task")
    if "trajectory" in task:
        yield "task.trajectory", _dict(task, "trajectory")
    for i, tool in enumerate(_list(task, "tools")):
        yield f"task.tools[{i}].trajectory", _dict(tool, "trajectory")


def _meshes(doc: Any) -> Iterator[tuple[str, Any]]:
    for i, robot in enumerate(_list(doc, "robots")):
        for j, link in enumerate(_list(robot, "links")):
            yield f"robots[{i}].links[{j}].shape.vertices", _dict(link, "shape").get("vertices")
    for j, link in enumerate(_list(_dict(doc, "task"), "object_links")):
        yield f"task.object_links[{j}].shape.vertices", _dict(link, "shape").get("vertices")
    for j, obstacle in enumerate(_list(doc, "obstacles")):
        yield f"obstacles[{j}].shape.vertices", _dict(obstacle, "shape").get("vertices")


def check_counts(doc: Any, settings: Settings) -> None:
    """Check the counted limits on the raw (unvalidated) document.

    Raises:
        ApiError: 413 naming the first limit passed.
    """
    robots = _list(doc, "robots")
    if len(robots) > settings.max_robots:
        raise limit_error("robots", "robots", len(robots), "max_robots", settings)
    for i, robot in enumerate(robots):
        joints = _list(robot, "joints")
        if len(joints) > settings.max_joints:
            raise limit_error(f"robots[{i}].joints", "joints", len(joints), "max_joints",
                              settings)
    waypoints = 0
    for path, trajectory in _trajectories(doc):
        waypoints += max(len(_list(trajectory, "times")), len(_list(trajectory, "poses")))
        if waypoints > settings.max_waypoints:
            raise limit_error(f"{path}.times", "waypoints", waypoints, "max_waypoints",
                              settings)
    obstacles = _list(doc, "obstacles")
    if len(obstacles) > settings.max_obstacles:
        raise limit_error("obstacles", "obstacles", len(obstacles), "max_obstacles", settings)
    vertices = 0
    for path, mesh in _meshes(doc):
        if isinstance(mesh, list):
            vertices += len(mesh)
            if vertices > settings.max_mesh_vertices:
                raise limit_error(path, "mesh vertices", vertices, "max_mesh_vertices",
                                  settings)


def validate_plan_request(body: bytes, settings: Settings) -> PlanProblem:
    """Decode, limit-check and compile a plan request body (blocking: call it in a thread).

    Returns:
        The compiled problem, ready for a worker.

    Raises:
        ApiError: 413 or 422 (see the module docstring).
        RequestError: 422 naming the invalid field; ``LimitError`` (413) beyond a limit.
    """
    doc = decode_json(body)
    check_counts(doc, settings)
    try:
        return compile_request(doc, limits=settings.request_limits())
    except LimitError as exc:
        if exc.limit != "max_result_values":
            raise
        megabytes = exc.count * RESULT_BYTES_PER_VALUE / 2**20
        raise ApiError(413, "LimitExceeded", f"{exc.field}: the result would be ≈ "
                       f"{megabytes:.3g} MB ({exc.count} trajectory values), beyond "
                       f"max_result_mb = {settings.max_result_mb:g} (KDQP_MAX_RESULT_MB)",
                       field=exc.field, limit="max_result_mb") from None


async def read_body(request: Request, settings: Settings) -> bytes:
    """The body of a plan request, refused (413) as soon as it passes ``max_body_bytes``."""
    check_content_type(request.headers.get("content-type"))
    limit = settings.max_body_bytes
    body = bytearray()
    async for chunk in request.stream():
        body += chunk
        if len(body) > limit:
            raise limit_error("body", "bytes (at least)", len(body), "max_body_bytes", settings)
    return bytes(body)


@dataclass(frozen=True)
class Admitted:
    """An admitted request.

    Attributes:
        blob: The pickled :class:`~kdqp.compile.PlanProblem`, as the compiling worker
            answered it; the server never opens it, a planning worker does.
        request: The validated request's JSON (for a job's viewer page), or ``b""``.
    """

    blob: bytes
    request: bytes = b""


async def admit(request: Request, settings: Settings, reserve: Callable[[], Place],
                compilers: WorkerPool, *, want_request: bool = False,
                request_id: str | None = None) -> tuple[Admitted, Place]:
    """Admit a plan request: body, overload check, then decoding and compiling in a worker.

    Args:
        request: The HTTP request.
        settings: The limits.
        reserve: Takes the request's place in the pool, or raises the 503 (``Overloaded``,
            full job store); called once the body is read, before any parsing.
        compilers: The workers that run :func:`validate_plan_request` (decoding and
            validation hold the GIL for long: in the server they would stall the event
            loop, ``/v1/health`` included).
        want_request: Also return the validated request's JSON.
        request_id: Id of the request (logged on an unexpected error).

    Returns:
        What a planning worker plans, and the request's place in the pool.

    Raises:
        ApiError: 413 or 415 (see the module docstring); 503 from ``reserve``.
        AnswerError: the compiling worker's refusal (413, 422) or failure (503).
        ServiceError: the compiling worker died or passed the deadline.
    """
    body = await read_body(request, settings)
    place = reserve()
    try:
        status, answer = await compilers.run(
            compile_message(body, settings, want_request, request_id))
        if status != 200:
            raise AnswerError(status, bytes(answer))
    except BaseException:
        place.release()
        raise
    blob, validated = split_compiled(answer)
    return Admitted(blob, validated), place
