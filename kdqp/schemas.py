"""The planning contract: request and result documents shared by library, server and client.

Every quantity is SI ([m], [rad], [s]); poses are ``{"position": [x, y, z],
"quat_xyzw": [x, y, z, w]}`` (scalar last) and, unless a field says otherwise, are
expressed in the world frame. Non-finite numbers are rejected everywhere, and every
number is held within the physical plausibility bounds of :mod:`kdqp.bounds`. Types are
strict: a boolean or a string is never read as a number (``"dt": true`` and ``"dt":
"0.01"`` are refused), while an integer is accepted where a float is expected.

:func:`parse_request` turns a JSON-compatible dict into a :class:`PlanRequest` and raises
:class:`kdqp.errors.RequestError` naming the first offending field (and listing every one
in ``errors``); it never repeats more than :data:`kdqp.errors.ECHO_LIMIT` characters of
the input.
"""

from __future__ import annotations

import math
from typing import Annotated, Any, Literal

import numpy as np
from pydantic import (
    BaseModel,
    BeforeValidator,
    ConfigDict,
    Field,
    ValidationError,
    ValidationInfo,
    field_serializer,
    field_validator,
    model_validator,
)

from kdqp import bounds
from kdqp.errors import ECHO_LIMIT, RequestError, abbreviate
from kdqp.se3 import Array, pose_from

#: Accepted deviation of a quaternion's norm from 1 before it is rejected (it is
#: normalised within this tolerance).
QUAT_NORM_TOLERANCE = 1e-3



def _plain_integer(value: Any) -> Any:
    """numpy integers as ``int``; anything else is left for the strict check."""
    return int(value) if isinstance(value, np.integer) else value


#: A float: strict (no bool or string), integers accepted, finite (model config).
Real = Annotated[float, Field(strict=True)]
#: An integer: strict (no bool, float or string); numpy integers accepted.
Int = Annotated[int, BeforeValidator(_plain_integer), Field(strict=True)]
#: A boolean: strict (no number or string).
Flag = Annotated[bool, Field(strict=True)]
#: A name: at most :data:`kdqp.bounds.MAX_NAME_LENGTH` characters.
Name = Annotated[str, Field(max_length=bounds.MAX_NAME_LENGTH)]
Coordinate = Annotated[float, Field(strict=True, ge=-bounds.MAX_COORDINATE,
                                    le=bounds.MAX_COORDINATE)]
Vec3 = Annotated[list[Coordinate], Field(min_length=3, max_length=3)]
Time = Annotated[float, Field(strict=True, ge=-bounds.MAX_TIME, le=bounds.MAX_TIME)]
Size = Annotated[float, Field(strict=True, ge=bounds.MIN_SIZE, le=bounds.MAX_SIZE)]
AxisComponent = Annotated[float, Field(strict=True, ge=-bounds.MAX_AXIS_COMPONENT,
                                       le=bounds.MAX_AXIS_COMPONENT)]
JointValue = Annotated[float, Field(strict=True, ge=-bounds.MAX_JOINT_POSITION,
                                    le=bounds.MAX_JOINT_POSITION)]
MeshCoordinate = Annotated[float, Field(strict=True, ge=-bounds.MAX_SIZE, le=bounds.MAX_SIZE)]


class _Model(BaseModel):
    model_config = ConfigDict(extra="forbid", allow_inf_nan=False, frozen=False)


class Pose(_Model):
    """A rigid pose: position [m] and unit quaternion ``[x, y, z, w]``."""

    position: Vec3 = Field(default_factory=lambda: [0.0, 0.0, 0.0],
                           description="Origin [m] in the parent frame (the world unless the "
                           "field says otherwise).")
    quat_xyzw: Annotated[list[Real], Field(min_length=4, max_length=4)] = Field(
        default_factory=lambda: [0.0, 0.0, 0.0, 1.0],
        description="Orientation in the parent frame as a unit quaternion [x, y, z, w] "
        "(scalar last).")

    @field_validator("quat_xyzw")
    @classmethod
    def _unit_quaternion(cls, value: list[float]) -> list[float]:
        norm = math.sqrt(sum(x * x for x in value))
        if abs(norm - 1.0) > QUAT_NORM_TOLERANCE:
            raise ValueError(f"quaternion norm {norm:.6g} is not 1 "
                             f"(tolerance {QUAT_NORM_TOLERANCE})")
        return [x / norm for x in value]

    def matrix(self) -> Array:
        """4×4 homogeneous matrix of this pose."""
        return pose_from(self.position, self.quat_xyzw)

    @classmethod
    def from_matrix(cls, pose: Array) -> Pose:
        """Pose document from a 4×4 matrix."""
        from kdqp.se3 import matrix_to_quat

        return cls(position=[float(x) for x in pose[:3, 3]],
                   quat_xyzw=[float(x) for x in matrix_to_quat(pose[:3, :3])])


class JointSpec(_Model):
    """One joint at the reference configuration ``q = 0``, in the robot base frame."""

    type: Literal["revolute", "prismatic", "helical"] = Field(
        description="Joint kind: revolute q [rad], prismatic q [m], helical q [rad] "
        "(turns and slides pitch · q [m]).")
    axis: Annotated[list[AxisComponent], Field(min_length=3, max_length=3)] = Field(
        description="Joint axis direction s (normalised).")
    point: Vec3 = Field(default_factory=lambda: [0.0, 0.0, 0.0],
                        description="A point s_o on the axis [m].")
    pitch: float = Field(0.0, strict=True, ge=-bounds.MAX_PITCH, le=bounds.MAX_PITCH,
                         description="Helical pitch h [m/rad]; 0 for other types.")
    lower: JointValue | None = Field(None, description="Lower position limit [rad] or [m].")
    upper: JointValue | None = Field(None, description="Upper position limit [rad] or [m].")
    max_velocity: float | None = Field(None, strict=True, ge=bounds.MIN_JOINT_SPEED,
                                       le=bounds.MAX_JOINT_SPEED,
                                       description="Speed limit [rad/s] or [m/s].")
    name: Name = Field("", description="Joint name (results' joint_names; default "
                       "joint_1… 1-based).")
    max_acceleration: float | None = Field(
        None, strict=True, ge=bounds.MIN_JOINT_ACCELERATION, le=bounds.MAX_JOINT_ACCELERATION,
        description="Acceleration limit [rad/s²] or [m/s²]; none if unset.")
    max_jerk: float | None = Field(None, strict=True, ge=bounds.MIN_JOINT_JERK,
                                   le=bounds.MAX_JOINT_JERK,
                                   description="Jerk limit [rad/s³] or [m/s³]; none if unset.")

    @field_validator("axis")
    @classmethod
    def _nonzero_axis(cls, value: list[float]) -> list[float]:
        if math.sqrt(sum(x * x for x in value)) < bounds.MIN_AXIS_NORM:
            raise ValueError("axis has zero length")
        return value

    @field_validator("pitch")
    @classmethod
    def _pitch_only_helical(cls, value: float, info: ValidationInfo) -> float:
        if info.data.get("type") != "helical" and value != 0.0:
            raise ValueError("pitch is only meaningful for helical joints")
        return value

    @field_validator("upper")
    @classmethod
    def _ordered_limits(cls, value: float | None, info: ValidationInfo) -> float | None:
        lower = info.data.get("lower")
        if value is not None and lower is not None and lower > value:
            raise ValueError(f"lower limit {lower:.9g} exceeds upper limit {value:.9g}")
        return value


class ShapeSphere(_Model):
    """Sphere of radius [m] centred on its pose."""

    type: Literal["sphere"] = Field(description="Shape kind.")
    radius: Size = Field(description="Radius [m].")


class ShapeCapsule(_Model):
    """Capsule along its local z axis: cylinder of ``length`` [m] plus hemispherical caps."""

    type: Literal["capsule"] = Field(description="Shape kind.")
    radius: Size = Field(description="Radius [m] of the cylinder and its caps.")
    length: Size = Field(description="Length [m] of the axis segment (without the caps), "
                         "centred on the shape origin along its z axis.")


class ShapeCylinder(_Model):
    """Cylinder along its local z axis, centred on its pose."""

    type: Literal["cylinder"] = Field(description="Shape kind.")
    radius: Size = Field(description="Radius [m].")
    length: Size = Field(description="Length [m] along the shape's z axis.")


class ShapeBox(_Model):
    """Box of full side lengths ``size`` [m], centred on its pose."""

    type: Literal["box"] = Field(description="Shape kind.")
    size: Annotated[list[Size], Field(min_length=3, max_length=3)] = Field(
        description="Full side lengths [m] along the shape's x, y and z axes.")


class ShapeMesh(_Model):
    """Convex mesh: the convex hull of ``vertices`` [m] in the shape frame."""

    type: Literal["mesh"] = Field(description="Shape kind.")
    vertices: Annotated[list[Annotated[list[MeshCoordinate], Field(min_length=3, max_length=3)]],
                        Field(min_length=4)] = Field(description="Vertices [m] in the shape "
                                                     "frame; the shape is their convex hull.")
    faces: list[Annotated[list[Int], Field(min_length=3, max_length=3)]] | None = Field(
        None, description="Triangles as vertex indices (0-based); optional, the hull is "
        "computed from the vertices.")
    hull_error_m: Annotated[float, Field(strict=True, ge=0.0, le=bounds.MAX_SIZE)] | None = \
        Field(None, description="Added distance error [m] of a simplified hull (URDF "
              "conversion, max_hull_vertices): the Hausdorff distance to the mesh's full "
              "convex hull, which this one encloses, so clearances are underestimated by "
              "at most this much. Informational (reported as diagnostics.max_hull_error_m); "
              "null: not known (not from a URDF conversion).")

    @field_validator("vertices")
    @classmethod
    def _solid(cls, value: list[list[float]]) -> list[list[float]]:
        pts = np.asarray(value, dtype=float)
        extent = float(np.max(np.ptp(pts, axis=0)))
        sing = np.linalg.svd(pts - pts.mean(axis=0), compute_uv=False)
        if extent <= 0.0 or sing[-1] <= 1e-9 * extent * math.sqrt(len(value)):
            raise ValueError("mesh vertices are coplanar (the hull has no volume)")
        return value

    @model_validator(mode="after")
    def _faces_in_range(self) -> ShapeMesh:
        n = len(self.vertices)
        for i, face in enumerate(self.faces or []):
            if any(not 0 <= v < n for v in face):
                raise ValueError(f"faces[{i}] indexes a vertex outside 0..{n - 1}")
        return self


Shape = Annotated[
    ShapeSphere | ShapeCapsule | ShapeCylinder | ShapeBox | ShapeMesh,
    Field(discriminator="type"),
]


class LinkShape(_Model):
    """A collision shape on a robot body.

    The shape rides on the body moved by joints ``0..after_joint`` (``-1``: the base);
    ``pose`` is its placement at the reference configuration, in the robot base frame.
    """

    name: Name = Field(min_length=1, description="Link name (pairs are named "
                       "'robot/link').")
    after_joint: Int = Field(ge=-1, le=bounds.MAX_JOINT_INDEX, description="Index (0-based) "
                             "of the last joint moving the shape; -1: the base.")
    shape: Shape = Field(description="The collision shape.")
    pose: Pose = Field(default_factory=Pose, description="Shape frame at q = 0, in the "
                       "robot base frame [m].")


class Obstacle(_Model):
    """A static obstacle in the world."""

    name: Name = Field(min_length=1, description="Obstacle name (used in pair names and "
                       "collision.ignore).")
    shape: Shape = Field(description="The collision shape.")
    pose: Pose = Field(default_factory=Pose, description="Shape frame in the world [m].")


class IKSettings(_Model):
    """How the start of a robot without ``q0`` is solved by inverse kinematics."""

    seed: list[JointValue] | None = Field(
        None, description="Joint values [rad] or [m] to start the search from (one per "
        "joint); default: the middle of the joint ranges.")
    attempts: int = Field(12, strict=True, ge=1, le=200, description="Number of seeds "
                          "tried: the seed, the middle of the ranges, then deterministic "
                          "pseudo-random ones.")
    prefer: Literal["seed", "center", "clearance"] = Field(
        "seed", description="Which collision-free solution wins: 'seed' the first in seed "
        "order (the seed's own if collision-free), 'center' the farthest from the joint "
        "limits, 'clearance' the one with the largest clearance.")


class RobotSpec(_Model):
    """A serial robot (the paper's Table 1 form), a URDF chain to be converted to it, or a
    shipped model by name."""

    name: Name = Field(min_length=1, description="Robot name, unique in the request.")
    base: Pose = Field(default_factory=Pose, description="Base frame in the world.")
    joints: list[JointSpec] = Field(default_factory=list, description="Joints base to tool "
                                    "(the paper's Table 1), in the base frame at q = 0.")
    tool: Pose = Field(default_factory=Pose, description="Tool frame at q = 0 in the base frame.")
    q0: list[JointValue] | None = Field(None, description="Start configuration; IK at t = 0 "
                                        "if null.")
    weights: list[Annotated[float, Field(strict=True, ge=bounds.MIN_JOINT_WEIGHT,
                                         le=bounds.MAX_JOINT_WEIGHT)]] | None = Field(
        None, description="Per-joint weights of the speed norm (default 1).")
    links: list[LinkShape] = Field(default_factory=list, description="Collision shapes on "
                                   "the robot's bodies.")
    urdf: str | None = Field(None, description="Inline URDF text; replaces `joints` and `tool`.")
    base_link: Name | None = Field(None, description="URDF link the chain starts at (with "
                                   "urdf).")
    tool_link: Name | None = Field(None, description="URDF link holding the tool frame (with "
                                   "urdf).")
    model: Name | None = Field(None, description="Name of a shipped model (GET /v1/robots); "
                               "replaces `joints`, `tool` and `links`.")
    options: dict[Name, Any] | None = Field(None, description="Options of the shipped "
                                            "model's factory, e.g. {\"hand\": false}.")
    ik: IKSettings = Field(default_factory=IKSettings, description="How the start is "
                           "solved when q0 is null.")

    @field_validator("q0", "weights")
    @classmethod
    def _one_per_joint(cls, value: list[float] | None,
                       info: ValidationInfo) -> list[float] | None:
        joints = info.data.get("joints")
        if value is not None and joints and len(value) != len(joints):
            raise ValueError(f"has {len(value)} values for {len(joints)} joints")
        return value

    @model_validator(mode="after")
    def _has_joints(self) -> RobotSpec:
        if self.urdf is None and self.model is None and not self.joints:
            raise ValueError("a robot needs at least one joint (or a urdf or a model)")
        return self


class Trajectory(_Model):
    """Timed waypoints of a pose, interpolated cubically (position) and by a C² rotation
    spline (orientation)."""

    times: Annotated[list[Time], Field(min_length=2)] | None = Field(
        None, description="Waypoint times [s], strictly increasing; optional only with "
        "task.timing 'optimal' (then only the waypoints' order matters).")
    poses: Annotated[list[Pose], Field(min_length=2)] = Field(
        description="Waypoint poses in the world frame [m], quaternion [x, y, z, w].")
    boundary: Literal["not-a-knot", "clamped", "natural"] = Field(
        "not-a-knot", description="End conditions of the position spline; 'clamped' starts "
        "and stops at rest.")

    @model_validator(mode="after")
    def _increasing(self) -> Trajectory:
        if self.times is None:
            return self
        if len(self.times) != len(self.poses):
            raise ValueError(f"{len(self.times)} times for {len(self.poses)} poses")
        least = bounds.MIN_WAYPOINT_INTERVAL * (1.0 - 1e-6)
        for i in range(1, len(self.times)):
            if not self.times[i] - self.times[i - 1] >= least:
                raise ValueError("times must increase by at least "
                                 f"{bounds.MIN_WAYPOINT_INTERVAL} s (times[{i}] = "
                                 f"{self.times[i]:.9g} after {self.times[i - 1]:.9g})")
        return self


ChainType = Literal["3P3R", "PPPS", "RPPS", "RRPS", "PPR", "RPR"]


class VirtualChainSpec(_Model):
    """The Assur virtual chain closing a task loop; ``free`` joints are solved for."""

    type: ChainType = Field("3P3R", description="Assur virtual chain (paper Table 2): "
                            "spatial 3P3R, PPPS, RPPS, RRPS; planar PPR, RPR.")
    free: list[Name] = Field(default_factory=list, description="Names of free virtual joints.")


class Grasp(_Model):
    """A robot holding the carried object rigidly."""

    robot: Name = Field(description="Name of the holding robot.")
    tool_in_object: Pose = Field(default_factory=Pose, description="The robot's tool frame "
                                 "in the object frame [m].")


Timing = Literal["given", "optimal", "scaled"]
_TIMING = ("Timing of the path: 'given' keeps the waypoint times; 'optimal' keeps the path "
           "and moves along it as fast as every joint's speed and acceleration limits (and "
           "max_object_speed) allow (TOPP-RA); 'scaled' keeps the given times where the "
           "limits hold and slows down only where they bind.")


class ObjectSpeed(_Model):
    """A Cartesian speed limit of the task frame (the carried object, or each tool)."""

    linear: float | None = Field(None, strict=True, ge=bounds.MIN_OBJECT_SPEED,
                                 le=bounds.MAX_OBJECT_SPEED, description="[m/s] of its origin.")
    angular: float | None = Field(None, strict=True, ge=bounds.MIN_OBJECT_SPEED,
                                  le=bounds.MAX_OBJECT_SPEED, description="[rad/s].")


class CarryTask(_Model):
    """One object held rigidly by every robot in ``grasps`` follows ``trajectory``."""

    kind: Literal["carry"] = Field(description="Task kind.")
    timing: Timing = Field("given", description=_TIMING)
    max_object_speed: ObjectSpeed | None = Field(
        None, description="Speed limit of the object in 'optimal' and 'scaled' timing.")
    trajectory: Trajectory = Field(description="Object frame in the world along time.")
    grasps: Annotated[list[Grasp], Field(min_length=1)] = Field(
        description="Robots holding the object; the first closes the task chain.")
    virtual_chain: VirtualChainSpec = Field(default_factory=VirtualChainSpec,
                                            description="Chain from the ground to the object.")
    object_links: list[LinkShape] = Field(
        default_factory=list, description="Collision shapes of the object (pose in the object "
        "frame; after_joint is ignored).")


class ToolTask(_Model):
    """One robot's tool frame follows ``trajectory``."""

    robot: Name = Field(description="Name of the robot.")
    trajectory: Trajectory = Field(description="Tool frame in the world along time.")
    virtual_chain: VirtualChainSpec = Field(default_factory=VirtualChainSpec,
                                            description="Chain from the ground to the tool.")


class TrackTask(_Model):
    """Each listed robot's tool follows its own trajectory."""

    kind: Literal["track"] = Field(description="Task kind.")
    timing: Timing = Field("given", description=_TIMING)
    max_object_speed: ObjectSpeed | None = Field(
        None, description="Speed limit of each tool in 'optimal' and 'scaled' timing.")
    tools: Annotated[list[ToolTask], Field(min_length=1)] = Field(
        description="One tool task per robot.")


Task = Annotated[CarryTask | TrackTask, Field(discriminator="kind")]


class SolverSettings(_Model):
    """How each step is resolved."""

    method: Literal["qp", "pinv"] = Field("qp", description="'qp': a QP per step with the "
                                          "limits; 'pinv': the paper's (damped) "
                                          "pseudo-inverse, limits ignored.")
    backend: str = Field("daqp", max_length=bounds.MAX_NAME_LENGTH,
                         description="qpsolvers backend name (method 'qp').")
    damping: float = Field(0.0, strict=True, ge=0.0, le=bounds.MAX_DAMPING,
                           description="Damping λ of the pseudo-inverse.")
    feedback_gain: float = Field(1.0, strict=True, ge=0.0, le=1.0, description="Share of the "
                                 "closure error removed per step (1: dead-beat, 0: open loop, "
                                 "eq. 29).")
    second_order: Flag = Field(True, description="Predict the second-order (Lie bracket) term "
                               "of each step's displacement.")
    corrector_iterations: Int = Field(0, ge=0, le=10, description="Newton corrections of "
                                      "every step, whatever its error.")
    sample_tolerance: float = Field(1e-7, strict=True, ge=bounds.MIN_TOLERANCE,
                                    le=bounds.MAX_TOLERANCE, description="Largest task or closure "
                                    "error [m], [rad] left at a sample before its step is "
                                    "Newton-corrected (up to 3 times); 1e-10 reaches ≤ 1e-9.")
    position_limit_gain: float = Field(0.95, strict=True, gt=0.0, le=1.0, description="Share "
                                       "of the distance to a position limit allowed per step.")
    joint_centering_weight: float = Field(0.0, strict=True, ge=0.0,
                                          le=bounds.MAX_OBJECTIVE_WEIGHT,
                                          description="Gain of the joint-limit centering "
                                          "objective.")
    manipulability_weight: float = Field(0.0, strict=True, ge=0.0,
                                         le=bounds.MAX_OBJECTIVE_WEIGHT, description="Gain of the "
                                         "manipulability (singularity dodging) objective.")
    relax: Flag = Field(False, description="Relax the task with a weighted slack when limits "
                        "cannot hold, instead of stopping with status 'infeasible'.")
    slack_weight: float = Field(1e6, strict=True, ge=bounds.MIN_SLACK_WEIGHT,
                                le=bounds.MAX_SLACK_WEIGHT, description="Weight of the task slack.")
    equality_tolerance: float = Field(1e-9, strict=True, ge=bounds.MIN_TOLERANCE,
                                      le=bounds.MAX_TOLERANCE, description="Accepted residual "
                                      "of the Kirchhoff–Davies equality in a solution.")


class CollisionSettings(_Model):
    """Collision avoidance (Faverjon–Tournassoud velocity damper).

    Every checked pair closer than ``influence_distance`` obeys the damper
    ``ḋ ≥ −ξ (d − d_s)/(d_i − d_s)`` (``ξ = gain``), imposed per step in its exact
    discrete form: one step may close at most the share ``1 − exp(−ξ dt/(d_i − d_s))``
    of the margin ``d − d_s`` (5.4 % with the defaults and dt = 0.01 s), so the clearance
    at the samples never drops below ``d_s`` (see :mod:`kdqp.collision.damper`).
    """

    enabled: Flag = Field(True, description="Check the collision pairs (false: plan "
                          "without them).")
    safety_distance: float = Field(0.01, strict=True, ge=0.0, le=bounds.MAX_DISTANCE,
                                   description="d_s [m]: smallest clearance.")
    influence_distance: float = Field(0.10, strict=True, gt=0.0, le=bounds.MAX_DISTANCE,
                                      description="d_i [m]: pairs closer "
                                      "than this are constrained.")
    gain: float = Field(0.5, strict=True, ge=bounds.MIN_DAMPER_GAIN, le=bounds.MAX_DAMPER_GAIN,
                        description="ξ [m/s]: damper gain, the largest "
                        "approach speed allowed at d_i (the approach slows exponentially "
                        "with time constant (d_i − d_s)/ξ).")
    repulsion_weight: float = Field(0.0, strict=True, ge=0.0, le=bounds.MAX_OBJECTIVE_WEIGHT,
                                    description="w [s²/m²]: weight of the "
                                    "repulsive cost ½ w Σ u² (ḋ − ξ u)², u = (d_i − d)/"
                                    "(d_i − d_s) clipped to [0, 1], relative to the speed "
                                    "norm; 0 disables it.")
    ignore: list[Annotated[list[Name], Field(min_length=2, max_length=2)]] = Field(
        default_factory=list, description="Pairs of shapes to skip, as 'robot/link', "
        "'obstacle', 'object/name', or a robot name or 'object' for all its shapes.")
    include: list[Annotated[list[Name], Field(min_length=2, max_length=2)]] = Field(
        default_factory=list, description="Pairs of shapes to check although the default "
        "rules skip them (links on adjacent bodies, links overlapping at q = 0, the held "
        "object and a holder's links), named as in 'ignore'; pairs that never move "
        "relative to each other are refused.")

    @model_validator(mode="after")
    def _distances(self) -> CollisionSettings:
        if self.influence_distance <= self.safety_distance:
            raise ValueError("influence_distance must exceed safety_distance")
        return self


class PlanRequest(_Model):
    """A planning request: robots, a task, a step and solver settings."""

    robots: Annotated[list[RobotSpec], Field(min_length=1)] = Field(
        description="The robots (names unique).")
    task: Task = Field(description="What the robots do: carry one object, or track one "
                       "tool trajectory each.")
    dt: float = Field(0.01, strict=True, ge=bounds.MIN_DT, le=bounds.MAX_DT,
                      description="Step [s].")
    space: Literal["spatial", "planar"] = Field("spatial", description="λ = 6 or λ = 3.")
    solver: SolverSettings = Field(default_factory=SolverSettings,
                                   description="Solver settings: method, backend, "
                                   "tolerances, objectives.")
    obstacles: list[Obstacle] = Field(default_factory=list, description="Static obstacles "
                                      "in the world.")
    collision: CollisionSettings = Field(default_factory=CollisionSettings,
                                         description="Collision avoidance settings.")

    @model_validator(mode="after")
    def _names(self) -> PlanRequest:
        names = [r.name for r in self.robots]
        if len(set(names)) != len(names):
            raise ValueError("robot names must be unique")
        return self


class RobotTrajectory(BaseModel):
    """Joint trajectory of one robot: ``q``, ``qd`` and ``qdd`` are K×n.

    ``qd[k]`` is the speed held over ``[t_k, t_{k+1})`` so that
    ``q[k+1] = q[k] + (t_{k+1} − t_k) qd[k]``; the last row is the speed at the end.
    ``qdd[k]`` is the change of the held speed at sample ``k`` over the distance of the
    steps' middles, ``(qd[k] − qd[k−1]) / ((h_{k−1} + h_k)/2)`` with
    ``h_k = t_{k+1} − t_k`` (``h_{K−1} = 0`` for the end's exact speed); from rest
    ``qdd[0] = qd[0] / (h_0/2)``, else 0 (:func:`kdqp.diagnostics.accelerations`).
    """

    model_config = ConfigDict(arbitrary_types_allowed=True)

    name: str = Field(description="Robot name.")
    joint_names: list[str] = Field(default_factory=list, description="One name per joint "
                                   "(the URDF's, the request's, or joint_1… 1-based).")
    q: list[list[float]] | Any = Field(description="Joint positions K×n [rad] or [m].")
    qd: list[list[float]] | Any = Field(description="Joint speeds K×n [rad/s] or [m/s], each "
                                        "held until the next sample.")
    qdd: list[list[float]] | Any = Field(None, description="Joint accelerations K×n "
                                         "[rad/s²] or [m/s²] (changes of the held speeds).")

    @field_serializer("q", "qd", "qdd")
    def _lists(self, value: Any) -> Any:
        return value.tolist() if isinstance(value, np.ndarray) else value


class Diagnostics(BaseModel):
    """Figures of merit of a plan (maxima over the returned samples)."""

    max_task_error_m: float = Field(0.0, description="Largest tool (track) or object "
                                    "(carry) position error [m], world frame.")
    max_task_error_rad: float = Field(0.0, description="Largest task orientation error "
                                      "[rad].")
    max_closure_error_m: float = Field(0.0, description="Largest position error [m] between "
                                       "the object poses implied by the grasps (carry).")
    max_closure_error_rad: float = Field(0.0, description="Largest orientation error [rad] "
                                         "between the grasps' object poses (carry).")
    max_joint_limit_violation: float = Field(0.0, description="Largest excess over a "
                                             "position limit [rad] or [m].")
    max_speed_violation: float = Field(0.0, description="Largest excess over a speed limit "
                                       "[rad/s] or [m/s].")
    max_equality_residual: float = Field(0.0, description="Largest residual of the "
                                         "Kirchhoff–Davies equality in a solution (twist "
                                         "units: [rad/s], [m/s]).")
    max_condition_number: float = Field(0.0, description="Largest condition number of the "
                                        "network's secondary block N_s (dimensionless).")
    max_task_slack: float = Field(0.0, description="Largest task slack used (solver.relax; "
                                  "twist units per step: [rad], [m]).")
    max_joint_acceleration: float = Field(0.0, description="Largest norm of a step's joint "
                                          "speed change per second [rad/s²] or [m/s²].")
    min_clearance_m: float | None = Field(None, description="Smallest distance [m] over the "
                                          "checked pairs and samples (null: no pairs).")
    closest_pair: list[str] | None = Field(None, description="The two shapes at "
                                           "min_clearance_m ('robot/link', obstacle, "
                                           "'object/name').")
    active_collision_rows: int = Field(0, description="Damper rows held tight, summed over "
                                       "the steps.")
    steps: int = Field(0, description="Steps planned.")
    corrections: int = Field(0, description="Newton corrections made (samples whose error "
                             "exceeded solver.sample_tolerance).")
    solve_time_s: float = Field(0.0, description="Wall time of the QP builds and solves, "
                                "summed [s].")
    plan_time_s: float = Field(0.0, description="Wall time of the whole plan [s].")
    setup_time_s: float = Field(0.0, description="Wall time of the set-up before planning "
                                "[s]: parsing and checking the request, URDF conversion, "
                                "system and collision scene build; through kdqp.Client also "
                                "its local URDF conversion (mesh hulls). Not in plan_time_s.")
    max_hull_error_m: float | None = Field(None, description="Largest hull_error_m of the "
                                           "request's mesh shapes [m]: clearances are "
                                           "underestimated by at most this much (null: no "
                                           "simplified hull).")
    sample_task_error_m: list[float] = Field(default_factory=list,
                                             description="Task position error per sample [m].")
    sample_closure_error_m: list[float] = Field(default_factory=list, description="Closure "
                                                "position error per sample [m].")
    step_status: list[str] = Field(default_factory=list, description="Solver status of "
                                   "each step.")
    step_solve_time_s: list[float] = Field(default_factory=list, description="Wall time of "
                                           "each step's QP build and solve [s].")
    step_time_s: list[float] = Field(default_factory=list, description="Wall time of each "
                                     "whole step: kinematics, network, solve, integration [s].")
    step_min_clearance_m: list[float] | None = Field(None, description="Clearance [m] at "
                                                     "each sample: exact inside the influence "
                                                     "distance, else a lower bound above it.")
    duration_s: float = Field(0.0, description="Duration of the returned trajectory [s].")
    delay_s: float | None = Field(None, description="Timing 'scaled': how much longer than "
                                  "the given times the trajectory takes [s].")
    peak_joint_acceleration: list[list[float]] = Field(
        default_factory=list, description="Per robot and joint, the largest |qdd| [rad/s²] "
        "or [m/s²].")
    peak_joint_jerk: list[list[float]] = Field(
        default_factory=list, description="Per robot and joint, the largest change of qdd "
        "per second [rad/s³] or [m/s³].")
    peak_acceleration_ratio: list[list[float | None]] = Field(
        default_factory=list, description="Per robot and joint, peak acceleration over its "
        "limit (null: no limit).")
    peak_jerk_ratio: list[list[float | None]] = Field(
        default_factory=list, description="Per robot and joint, peak jerk over its limit "
        "(null: no limit).")
    export_excess: dict[str, float] | None = Field(
        None, description="The export (PlanResult.to_joint_trajectory) interpolated as a "
        "controller does, cubic or quintic: its largest relative excess over the position, "
        "velocity, acceleration and jerk limits, by kind ({'position', 'velocity', "
        "'acceleration', 'jerk'}; 0: within every such limit; null: not measured).")


class PlanResult(BaseModel):
    """The answer to a :class:`PlanRequest`."""

    model_config = ConfigDict(arbitrary_types_allowed=True)

    status: Literal["ok", "relaxed", "infeasible", "solver_failed"] = Field(
        description="ok: every sample meets the task and the limits; relaxed: the limits held "
        "but the task was missed (solver.relax), by the message's figure; infeasible or "
        "solver_failed: stopped at failed_step with the partial trajectory.")
    message: str = Field("", description="Why the plan stopped or was relaxed (empty "
                         "when ok).")
    t: list[float] | Any = Field(description="Sample times K [s] (the last step may be "
                                 "shorter than dt).")
    robots: list[RobotTrajectory] = Field(description="One joint trajectory per robot, in "
                                          "request order.")
    task_time: list[float] | Any = Field(None, description="Where on the requested "
                                         "trajectory each sample is [s] (equal to t with "
                                         "timing 'given').")
    failed_step: int | None = Field(None, description="Index of the step that failed "
                                    "(0-based), or null.")
    diagnostics: Diagnostics = Field(default_factory=Diagnostics,
                                     description="Figures of merit of the plan.")

    @field_serializer("t", "task_time")
    def _list(self, value: Any) -> Any:
        return value.tolist() if isinstance(value, np.ndarray) else value

    def to_joint_trajectory(self, robot: str | int | None = None) -> dict[str, Any]:
        """One robot's plan as a ROS 2 ``trajectory_msgs/JointTrajectory`` (plain JSON; see
        :func:`kdqp.export.to_joint_trajectory`)."""
        from kdqp.export import to_joint_trajectory

        return to_joint_trajectory(self, robot)

    def arrays(self) -> PlanResult:
        """Copy with ``t``, ``q`` and ``qd`` as numpy arrays."""
        # The values are validated already: construct without re-validating (which would
        # walk every array element against the list type first).
        return self.model_copy(update={
            "t": np.asarray(self.t, dtype=float),
            "task_time": None if self.task_time is None else np.asarray(self.task_time,
                                                                         dtype=float),
            "robots": [RobotTrajectory.model_construct(
                name=r.name, joint_names=list(r.joint_names), q=np.asarray(r.q, dtype=float),
                qd=np.asarray(r.qd, dtype=float),
                qdd=None if r.qdd is None else np.asarray(r.qdd, dtype=float))
                for r in self.robots],
        })


def parse_request(request: PlanRequest | dict[str, Any]) -> PlanRequest:
    """Validate a request document.

    Args:
        request: A :class:`PlanRequest` or its JSON-compatible dict.

    Returns:
        The validated request.

    Raises:
        RequestError: naming the first invalid field (``robots[0].joints[1].axis``), and
            every one in ``errors``.
    """
    if isinstance(request, PlanRequest):
        return request
    if not isinstance(request, dict):
        raise RequestError("request", f"expected an object, got {type(request).__name__}")
    try:
        return PlanRequest.model_validate(request)
    except ValidationError as exc:
        raise request_error(exc) from None


#: Most validation errors a :class:`~kdqp.errors.RequestError` lists in ``errors``.
MAX_ERRORS = 20


def request_error(exc: ValidationError, prefix: str = "") -> RequestError:
    """The :class:`~kdqp.errors.RequestError` of a pydantic error: its first one as
    ``field`` and ``reason``, and up to :data:`MAX_ERRORS` of them in ``errors``.

    The field path and the reason are cut to :data:`kdqp.errors.ECHO_LIMIT` characters
    of input each, and never carry pydantic's version or documentation URL.

    Args:
        exc: A pydantic validation error.
        prefix: Field path the error's locations are relative to (``urdf.joint[j1]``).
    """
    found = []
    for err in exc.errors(include_url=False, include_input=False)[:MAX_ERRORS]:
        where = field_path(err["loc"])
        if prefix:
            where = prefix if where == "request" else f"{prefix}.{where}"
        found.append({"field": where, "reason": _reason(err)})
    return RequestError(found[0]["field"], found[0]["reason"], errors=found)


def field_path(loc: tuple[Any, ...] | list[Any]) -> str:
    """Dotted path of a pydantic error location: ``robots[0].joints[1].axis``.

    A key longer than :data:`kdqp.errors.ECHO_LIMIT` characters (an unknown key of a
    request) is abbreviated.
    """
    out = ""
    skip = {"carry", "track", "sphere", "capsule", "cylinder", "box", "mesh"}
    for part in loc:
        if isinstance(part, int):
            out += f"[{part}]"
        elif part in skip or str(part).startswith("function-"):
            continue
        else:
            out += ("." if out else "") + abbreviate(part)
    return out or "request"


def _reason(err: Any) -> str:
    msg = str(err.get("msg", "invalid"))
    if msg.startswith("Value error, "):
        msg = msg[len("Value error, "):]
    for value in (err.get("ctx") or {}).values():  # input pydantic quotes (a union tag)
        text = str(value)
        if len(text) > ECHO_LIMIT:
            msg = msg.replace(text, abbreviate(text))
    return abbreviate(msg, 2 * ECHO_LIMIT)
