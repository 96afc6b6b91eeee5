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

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from kdqp.collision.distance import shape_distance
from kdqp.collision.geometry import CollisionShape
from kdqp.config import CollisionConfig
from kdqp.errors import LimitError, RequestError, abbreviate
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


@dataclass(frozen=True)
class ShapeInput:
    """One collision shape as the request states it (converted by :mod:`kdqp.compile`).

    Attributes:
        name: Its name (a link's, an obstacle's or an object shape's).
        field: Request field that defines it (``robots[0].links[2]``).
        shape: The validated shape.
        pose: Robot link: its placement at ``q = 0`` in the robot's base frame; obstacle:
            its world pose; object shape: its pose in the object frame (4×4).
        after_joint: Robot link: it rides on the body moved by joints ``0..after_joint``
            (``-1``: the base); unused otherwise.
    """

    name: str
    field: str
    shape: CollisionShape
    pose: Array
    after_joint: int = -1


@dataclass(frozen=True)
class CollisionScene:
    """The collision elements of a problem and the pairs that are checked.

    Attributes:
        elements: Every shape of the scene.
        pairs: Index pairs ``(a, b)`` into ``elements``.
        carrier: Index of the robot carrying the object (−1: none).
    """

    elements: tuple[Element, ...]
    pairs: tuple[tuple[int, int], ...]
    carrier: int


def build_scene(system: System, links: Sequence[Sequence[ShapeInput]],
                obstacles: Sequence[ShapeInput], object_links: Sequence[ShapeInput],
                config: CollisionConfig, max_pairs: int | None = None) -> CollisionScene:
    """Elements and checked pairs of a system's geometry.

    Args:
        system: The system (robots, grasps).
        links: Per robot, its link shapes.
        obstacles: The obstacles.
        object_links: The carried object's shapes (carry tasks).
        config: Collision settings (``ignore``, ``include``, ``safety_distance``).
        max_pairs: Largest number of checked pairs (``None``: no limit).

    Raises:
        RequestError: bad geometry or ``ignore``/``include`` entries, naming the field;
            :class:`~kdqp.errors.LimitError` for more pairs than ``max_pairs``.
    """
    elements, carrier = build_elements(system, links, obstacles, object_links)
    pairs = build_pairs(system, elements, carrier, config, max_pairs)
    return CollisionScene(tuple(elements), tuple(pairs), carrier)


def build_elements(system: System, links: Sequence[Sequence[ShapeInput]],
                   obstacles: Sequence[ShapeInput], object_links: Sequence[ShapeInput]
                   ) -> tuple[list[Element], int]:
    """Elements of a scene, and the index of the robot carrying the object (−1: none).

    Raises:
        RequestError: ``after_joint`` beyond the robot, duplicate names.
    """
    out: list[Element] = []
    seen: dict[str, str] = {}

    def add(e: Element) -> None:
        if e.name in seen:
            raise RequestError(f"{e.field}.name", f"duplicate collision shape name "
                               f"{abbreviate(e.name)!r} (also {seen[e.name]})")
        seen[e.name] = e.field
        out.append(e)

    for i, (robot_links, robot) in enumerate(zip(links, system.robots, strict=True)):
        for link in robot_links:
            if link.after_joint >= robot.dof:
                raise RequestError(f"{link.field}.after_joint", f"robot {robot.name!r} has "
                                   f"{robot.dof} joints (after_joint ≤ {robot.dof - 1})")
            moving = link.after_joint >= 0
            add(Element(f"{robot.name}/{link.name}", robot.name, link.field, link.shape,
                        i if moving else STATIC, link.after_joint + 1 if moving else 0,
                        robot.base_in_world @ link.pose, owner=i))
    for obs in obstacles:
        add(Element(obs.name, obs.name, obs.field, obs.shape, STATIC, 0, obs.pose))
    carrier = -1
    if object_links:
        carrier = system.carrier
        for link in object_links:
            add(Element(f"{OBJECT}/{link.name}", OBJECT, link.field, link.shape, carrier,
                        system.robots[carrier].dof, link.pose, is_object=True))
    return out, carrier


def reference_pose(e: Element, system: System, carrier: int) -> Array:
    """World pose of an element at the reference configuration ``q = 0``."""
    if not e.is_object:
        return e.frame
    robot = system.robots[carrier]
    grasp = system.grasp_in_object[carrier]
    return robot.tool_at_zero_in_world @ np.linalg.inv(grasp) @ e.frame


def _holders(system: System) -> set[int]:
    """Robots holding the carried object."""
    if system.kind != "carry":
        return set()
    return {c.robot for c in system.circuits}


def _resolve(name: str, elements: list[Element], field: str) -> set[int]:
    exact = {k for k, e in enumerate(elements) if e.name == name}
    if exact:
        return exact
    group = {k for k, e in enumerate(elements) if e.group == name}
    if group:
        return group
    known = abbreviate(", ".join(sorted({e.name for e in elements})) or "none")
    raise RequestError(field, f"unknown collision shape {abbreviate(name)!r} (known: {known})")


def build_pairs(system: System, elements: list[Element], carrier: int,
                config: CollisionConfig, max_pairs: int | None = None) -> list[tuple[int, int]]:
    """Index pairs ``(a, b)`` of elements to check (see the module docstring).

    Raises:
        RequestError: an ``ignore`` or ``include`` entry naming no shape (field
            ``collision.ignore[i]``), or an ``include`` entry naming only pairs that
            cannot move relative to each other; :class:`~kdqp.errors.LimitError` for more
            pairs than ``max_pairs``.
    """
    holders = _holders(system)
    ignore, include = _stated_pairs(system, elements, holders, config)
    ref: list[Array] = [reference_pose(e, system, carrier) for e in elements]
    pairs: list[tuple[int, int]] = []
    for a, ea in enumerate(elements):
        for b in range(a + 1, len(elements)):
            if (a, b) in ignore:
                continue
            eb = elements[b]
            if (a, b) in include or _kept(ea, eb, ref[a], ref[b], holders,
                                          config.safety_distance):
                pairs.append((a, b))
        if max_pairs is not None and len(pairs) > max_pairs:
            raise LimitError("collision", "checked collision pairs", len(pairs), "max_pairs",
                             max_pairs)
    return pairs


def _kept(ea: Element, eb: Element, ref_a: Array, ref_b: Array, holders: set[int],
          safety_distance: float) -> bool:
    """Whether the default rules check a pair."""
    if not _checked(ea, eb, holders):
        return False
    if ea.owner >= 0 and ea.owner == eb.owner:
        # Self-collision: skip links overlapping at the reference configuration.
        return shape_distance(ea.shape, ref_a, eb.shape, ref_b).distance > safety_distance
    return True


def _stated_pairs(system: System, elements: list[Element], holders: set[int],
                  config: CollisionConfig) -> tuple[set[tuple[int, int]], set[tuple[int, int]]]:
    """The pairs of ``collision.ignore`` and of ``collision.include``."""
    ignore: set[tuple[int, int]] = set()
    for i, entry in enumerate(config.ignore):
        ignore |= _entry_pairs(entry, elements, f"collision.ignore[{i}]")
    include: set[tuple[int, int]] = set()
    for i, entry in enumerate(config.include):
        moving = {(a, b) for a, b in _entry_pairs(entry, elements, f"collision.include[{i}]")
                  if not _rigid(elements[a], elements[b], holders, system)}
        if not moving:
            raise RequestError(f"collision.include[{i}]", f"{abbreviate(entry[0])!r} and "
                               f"{abbreviate(entry[1])!r} never move relative to each other: "
                               "their distance cannot change")
        include |= moving
    return ignore, include


def _entry_pairs(entry: Sequence[str], elements: list[Element], field: str) -> set[tuple[int, int]]:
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
