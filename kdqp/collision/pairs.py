"""The collision elements of a request and the set of pairs that are checked.

Elements: every robot link shape (``"robot/link"``), every obstacle (``"name"``) and
every shape of a carried object (``"object/name"``). Pairs checked:

* link–obstacle, for every link that moves (base links are static like obstacles);
* link–link between different robots;
* self-collision within a robot, except links on the same or adjacent bodies
  (``|after_joint_a − after_joint_b| ≤ 1``) and links closer than the safety distance
  at the reference configuration ``q = 0`` (they overlap by design, e.g. at a joint);
* carried-object shape–obstacle, and object shape–links of robots not holding it;

plus the pairs of ``collision.include`` (pairs the rules above skip but the request
states: adjacent bodies, links overlapping at ``q = 0``, the object and a holder's links;
pairs that never change their distance — both static, or on one rigid body — are left
out, and an entry naming only such pairs is refused), minus the pairs of
``collision.ignore`` (it wins over ``include``). An entry names shapes as
``"robot/link"``, ``"obstacle"`` or ``"object/name"``, or a whole robot (``"left"``) or
``"object"`` for all of its shapes.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from kdqp.collision.distance import shape_distance
from kdqp.collision.geometry import CollisionShape, check_pose, make_shape
from kdqp.errors import RequestError
from kdqp.schemas import PlanRequest
from kdqp.se3 import Array
from kdqp.system import System

#: Owner code of a static element (obstacle or robot base link).
STATIC = -1
#: Owner group name of the carried object's shapes.
OBJECT = "object"


@dataclass
class Element:
    """One collision shape of the scene.

    Attributes:
        name: ``"robot/link"``, obstacle name or ``"object/name"``.
        group: Robot name, ``"object"`` or the obstacle name (for ``ignore``).
        field: Request field that defines it.
        shape: The validated shape.
        robot: Index of the robot whose joints move it, or :data:`STATIC`.
        body: Number of that robot's joints moving it (``after_joint + 1``; all joints for
            the carried object); 0 when static.
        frame: Robot link: its reference placement in the world (4×4); object shape: its
            pose in the object frame; static: its world pose.
        is_object: Whether it belongs to the carried object.
        owner: Index of the robot the link belongs to (also for base links), else −1.
    """

    name: str
    group: str
    field: str
    shape: CollisionShape
    robot: int
    body: int
    frame: Array
    is_object: bool = False
    owner: int = -1


def build_elements(req: PlanRequest, system: System) -> tuple[list[Element], int]:
    """Elements of a request, and the index of the robot carrying the object (−1: none).

    Raises:
        RequestError: invalid geometry, ``after_joint`` beyond the robot, duplicate names.
    """
    out: list[Element] = []
    seen: dict[str, str] = {}

    def add(e: Element) -> None:
        if e.name in seen:
            raise RequestError(f"{e.field}.name", f"duplicate collision shape name {e.name!r} "
                               f"(also {seen[e.name]})")
        seen[e.name] = e.field
        out.append(e)

    for i, (spec, robot) in enumerate(zip(req.robots, system.robots, strict=True)):
        for j, link in enumerate(spec.links):
            field = f"robots[{i}].links[{j}]"
            if link.after_joint >= robot.dof:
                raise RequestError(f"{field}.after_joint", f"robot {robot.name!r} has "
                                   f"{robot.dof} joints (after_joint ≤ {robot.dof - 1})")
            shape = make_shape(link.shape, f"{field}.shape")
            frame = robot.base_in_world @ check_pose(link.pose.matrix(), f"{field}.pose")
            moving = link.after_joint >= 0
            add(Element(f"{robot.name}/{link.name}", robot.name, field, shape,
                        i if moving else STATIC, link.after_joint + 1 if moving else 0, frame,
                        owner=i))
    for j, obs in enumerate(req.obstacles):
        field = f"obstacles[{j}]"
        shape = make_shape(obs.shape, f"{field}.shape")
        add(Element(obs.name, obs.name, field, shape, STATIC, 0,
                    check_pose(obs.pose.matrix(), f"{field}.pose")))
    carrier = -1
    task = req.task
    if task.kind == "carry" and task.object_links:
        names = [r.name for r in system.robots]
        carrier = names.index(task.grasps[0].robot)
        for j, link in enumerate(task.object_links):
            field = f"task.object_links[{j}]"
            shape = make_shape(link.shape, f"{field}.shape")
            add(Element(f"{OBJECT}/{link.name}", OBJECT, field, shape, carrier,
                        system.robots[carrier].dof,
                        check_pose(link.pose.matrix(), f"{field}.pose"), is_object=True))
    return out, carrier


def reference_pose(e: Element, system: System, carrier: int) -> Array:
    """World pose of an element at the reference configuration ``q = 0``."""
    if not e.is_object:
        return e.frame
    robot = system.robots[carrier]
    grasp = system.grasp_in_object[carrier]
    return robot.tool_at_zero_in_world @ np.linalg.inv(grasp) @ e.frame


def _holders(req: PlanRequest, system: System) -> set[int]:
    if req.task.kind != "carry":
        return set()
    names = [r.name for r in system.robots]
    return {names.index(g.robot) for g in req.task.grasps}


def _resolve(name: str, elements: list[Element], field: str) -> set[int]:
    exact = {k for k, e in enumerate(elements) if e.name == name}
    if exact:
        return exact
    group = {k for k, e in enumerate(elements) if e.group == name}
    if group:
        return group
    known = ", ".join(sorted({e.name for e in elements})) or "none"
    raise RequestError(field, f"unknown collision shape {name!r} (known: {known})")


def build_pairs(req: PlanRequest, system: System, elements: list[Element],
                carrier: int) -> list[tuple[int, int]]:
    """Index pairs ``(a, b)`` of elements to check (see the module docstring).

    Raises:
        RequestError: an ``ignore`` or ``include`` entry naming no shape (field
            ``collision.ignore[i]``), or an ``include`` entry naming only pairs that
            cannot move relative to each other.
    """
    ignore: set[tuple[int, int]] = set()
    for i, entry in enumerate(req.collision.ignore):
        ignore |= _entry_pairs(entry, elements, f"collision.ignore[{i}]")
    holders = _holders(req, system)
    include: set[tuple[int, int]] = set()
    for i, entry in enumerate(req.collision.include):
        moving = {(a, b) for a, b in _entry_pairs(entry, elements, f"collision.include[{i}]")
                  if not _rigid(elements[a], elements[b], holders, system)}
        if not moving:
            raise RequestError(f"collision.include[{i}]", f"{entry[0]!r} and {entry[1]!r} "
                               "never move relative to each other: their distance cannot "
                               "change")
        include |= moving
    d_s = req.collision.safety_distance
    ref: list[Array] = [reference_pose(e, system, carrier) for e in elements]
    pairs: list[tuple[int, int]] = []
    for a, ea in enumerate(elements):
        for b in range(a + 1, len(elements)):
            eb = elements[b]
            if (a, b) in ignore:
                continue
            if (a, b) in include:
                pairs.append((a, b))
                continue
            if not _checked(ea, eb, holders):
                continue
            if ea.owner >= 0 and ea.owner == eb.owner:
                # Self-collision: skip links overlapping at the reference configuration.
                w = shape_distance(ea.shape, ref[a], eb.shape, ref[b])
                if w.distance <= d_s:
                    continue
            pairs.append((a, b))
    return pairs


def _entry_pairs(entry: list[str], elements: list[Element], field: str) -> set[tuple[int, int]]:
    """Index pairs ``(a < b)`` named by one ``ignore``/``include`` entry."""
    left = _resolve(entry[0], elements, field)
    right = _resolve(entry[1], elements, field)
    return {(min(a, b), max(a, b)) for a in left for b in right if a != b}


def _rigid(ea: Element, eb: Element, holders: set[int], system: System) -> bool:
    """Whether two elements never move relative to each other (constant distance)."""
    if ea.robot == eb.robot and ea.body == eb.body:
        return True  # both static, or on the same body of one robot (or both on the object)
    if ea.is_object or eb.is_object:  # the object is fixed to each holder's last body
        other = eb if ea.is_object else ea
        return other.is_object or (other.robot in holders
                                   and other.body == system.robots[other.robot].dof)
    return False


def _checked(ea: Element, eb: Element, holders: set[int]) -> bool:
    """Whether a pair can ever change its distance and is meant to be checked."""
    if ea.robot == STATIC and eb.robot == STATIC:
        return False  # static–static (obstacles, base links)
    if ea.is_object and eb.is_object:
        return False
    if ea.is_object or eb.is_object:  # the object meets obstacles and robots not holding it
        other = eb if ea.is_object else ea
        return other.owner not in holders
    if ea.owner >= 0 and ea.owner == eb.owner:  # self-collision: not the same/adjacent body
        return abs(ea.body - eb.body) >= 2
    return True
