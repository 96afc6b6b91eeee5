"""Forward and inverse kinematics of one robot, as a request describes it.

``kdqp.fk(robot, q)`` gives the tool pose (world frame) at joint values ``q``;
``kdqp.ik(robot, tool_pose)`` gives joint values within the limits that place the tool
there (collisions are not checked). ``robot`` is a ``robots[i]`` entry of a plan request:
a :class:`~kdqp.schemas.RobotSpec`, its dict (joints, an inline URDF or a shipped
``model`` with ``options``), or a shipped model's name. They help choose grasps: the
tool pose of a ready configuration gives ``tool_in_object`` for an object placed there.
The service offers them as ``POST /v1/fk`` and ``POST /v1/ik``.
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

import numpy as np
from pydantic import BaseModel, ConfigDict, Field, ValidationError

from kdqp.compile import robot_from_spec
from kdqp.errors import RequestError
from kdqp.ik import IKSearch, ik_solutions, unreachable
from kdqp.robot import Robot
from kdqp.schemas import JointValue, Pose, RobotSpec, request_error
from kdqp.se3 import Array

__all__ = ["FKRequest", "FKResult", "IKRequest", "IKResult", "fk", "ik", "robot_of"]

RobotArg = RobotSpec | dict[str, Any] | str


class FKRequest(BaseModel):
    """Body of ``POST /v1/fk``."""

    model_config = ConfigDict(extra="forbid", allow_inf_nan=False)

    robot: RobotSpec = Field(description="The robot, as a plan request's robots[i] (its "
                             "base pose places it in the world).")
    q: list[JointValue] = Field(description="Joint values [rad] or [m], one per joint.")


class FKResult(BaseModel):
    """Answer of ``POST /v1/fk``."""

    tool: Pose = Field(description="Tool pose in the world frame [m], quaternion [x,y,z,w].")


class IKRequest(BaseModel):
    """Body of ``POST /v1/ik``."""

    model_config = ConfigDict(extra="forbid", allow_inf_nan=False)

    robot: RobotSpec = Field(description="The robot, as a plan request's robots[i].")
    tool: Pose = Field(description="Wanted tool pose in the world frame [m], quaternion "
                       "[x,y,z,w].")
    seed: list[JointValue] | None = Field(None, description="Joint values [rad] or [m] to "
                                          "start from; default: the middle of the ranges.")
    attempts: int = Field(12, strict=True, ge=1, le=200, description="Number of seeds tried.")


class IKResult(BaseModel):
    """Answer of ``POST /v1/ik``."""

    q: list[float] = Field(description="Joint values [rad] or [m] within the limits.")


def robot_of(robot: RobotArg, field: str = "robot") -> Robot:
    """The kinematic robot of a ``robots[i]`` entry or a shipped model's name.

    Raises:
        RequestError: an invalid entry, naming the field under ``field``.
    """
    if isinstance(robot, str):
        robot = {"name": robot, "model": robot}
    if not isinstance(robot, RobotSpec):
        if not isinstance(robot, dict):
            raise RequestError(field, f"expected a robot object, got {type(robot).__name__}")
        try:
            robot = RobotSpec.model_validate(robot)
        except ValidationError as exc:
            raise request_error(exc, field) from None
    return robot_from_spec(robot, field)


def _joint_values(robot: Robot, q: Sequence[float] | Array, field: str) -> Array:
    values = np.asarray(q, dtype=float).reshape(-1)
    if values.size != robot.dof:
        raise RequestError(field, f"has {values.size} values for {robot.dof} joints")
    if not np.all(np.isfinite(values)):
        raise RequestError(field, "must be finite")
    return values


def fk(robot: RobotArg, q: Sequence[float] | Array) -> Pose:
    """Tool pose of a robot at joint values ``q``.

    Args:
        robot: A ``robots[i]`` entry (spec or dict) or a shipped model's name.
        q: Joint values (n,) [rad] or [m].

    Returns:
        The tool pose in the world frame.

    Raises:
        RequestError: an invalid robot (field ``robot.…``) or ``q`` of the wrong length.
    """
    r = robot_of(robot)
    return Pose.from_matrix(r.tool_in_world(_joint_values(r, q, "q")))


def ik(robot: RobotArg, tool_pose: Pose | dict[str, Any] | Array,
       seed: Sequence[float] | Array | None = None, *, attempts: int = 12) -> Array:
    """Joint values within the limits placing the tool at ``tool_pose``.

    The search starts from ``seed`` (default: the middle of the joint ranges), then from
    deterministic pseudo-random seeds (:func:`kdqp.ik.ik_solutions`); the first solution
    wins. Collisions are not checked.

    Args:
        robot: A ``robots[i]`` entry (spec or dict) or a shipped model's name.
        tool_pose: Wanted tool pose in the world frame (a pose, its dict or 4×4 matrix).
        seed: Joint values (n,) [rad] or [m] to start from.
        attempts: Number of seeds tried (≥ 1).

    Returns:
        Joint values (n,) [rad] or [m] with closure error ≤ 1e-9.

    Raises:
        RequestError: invalid input (``robot.…``, ``tool_pose``, ``seed``, ``attempts``).
        UnreachableError: no seed reaches the pose within the limits (field ``tool_pose``).
    """
    r = robot_of(robot)
    target = _pose_matrix(tool_pose)
    start = None if seed is None else _joint_values(r, seed, "seed")
    if isinstance(attempts, bool) or not isinstance(attempts, int) or not 1 <= attempts <= 200:
        raise RequestError("attempts", "must be an integer from 1 to 200")
    search = IKSearch()
    for q in ik_solutions(r, target, seed=start, attempts=attempts, search=search):
        return q
    raise unreachable(r, search.best_error, "tool_pose")


def _pose_matrix(pose: Pose | dict[str, Any] | Array) -> Array:
    if isinstance(pose, Pose):
        return pose.matrix()
    if isinstance(pose, dict):
        try:
            return Pose.model_validate(pose).matrix()
        except ValidationError as exc:
            raise request_error(exc, "tool_pose") from None
    m = np.asarray(pose, dtype=float)
    if m.shape != (4, 4) or not np.all(np.isfinite(m)):
        raise RequestError("tool_pose", "expected a pose or a finite 4×4 matrix")
    try:
        return Pose.from_matrix(m).matrix()
    except ValidationError as exc:
        raise request_error(exc, "tool_pose") from None
