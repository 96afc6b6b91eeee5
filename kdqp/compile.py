"""Compile a plan request once into a frozen, fully checked :class:`PlanProblem`.

This is the only module that reads a request: it validates it (:mod:`kdqp.schemas`),
converts inline URDF, builds the system (robots, virtual chains, coupling graph, circuits;
:mod:`kdqp.system`), the collision scene (:mod:`kdqp.collision.pairs`) and the time grid,
counts everything a request may ask for against :class:`RequestLimits`, and checks a given
start. Everything below it (system, planner, terms, collision, kinematics) works on the
problem's plain records and never imports the wire schema. A problem is picklable, so a
service can compile in one process and plan in another.
"""

from __future__ import annotations

import dataclasses
import inspect
import time
from dataclasses import dataclass, fields
from typing import Any

import numpy as np

from kdqp.collision.geometry import check_pose, make_shape
from kdqp.collision.pairs import CollisionScene, ShapeInput, build_scene
from kdqp.config import CollisionConfig, IKConfig, SolverConfig, TimingConfig
from kdqp.errors import JointLimitError, LimitError, RequestError, abbreviate
from kdqp.interpolation import PoseTrajectory, path_parameter, sample_count, sample_times
from kdqp.network import Edge
from kdqp.qp.solve import available_backends
from kdqp.robot import Joint, JointType, Robot
from kdqp.schemas import (
    CarryTask,
    LinkShape,
    PlanRequest,
    RobotSpec,
    TrackTask,
    Trajectory,
    VirtualChainSpec,
    parse_request,
)
from kdqp.se3 import Array, inverse, pose_gaps
from kdqp.system import GROUND, System, TaskChain, assemble_system, tool_node
from kdqp.virtual_chains import CHAIN_KINDS, VirtualChain

__all__ = ["MAX_SAMPLES", "START_TOLERANCE", "PlanProblem", "RequestLimits",
           "compile_request", "resolve_model", "resolve_urdf"]

#: Largest number of samples a request may ask for without other limits (memory guard).
MAX_SAMPLES = 2_000_000
#: How far a given ``q0`` may leave the task start before it is rejected [m] / [rad].
START_TOLERANCE = 1e-6


@dataclass(frozen=True)
class RequestLimits:
    """What one request may ask for (``None``: unlimited). The service fills them from its
    settings (``KDQP_MAX_…``); a request beyond one raises :class:`~kdqp.errors.LimitError`.

    Attributes:
        max_robots: Robots.
        max_joints: Joints per robot (listed, or an inline URDF's chain).
        max_waypoints: Trajectory waypoints, summed over the trajectories.
        max_samples: Planning samples (duration / dt + 1).
        max_obstacles: Obstacles.
        max_mesh_vertices: Mesh vertices, summed over every shape.
        max_shapes: Collision shapes: robot links (URDF ones included), object shapes and
            obstacles.
        max_pairs: Checked collision pairs.
        max_result_values: Numbers in the result's trajectories (samples × joints × 2).
    """

    max_robots: int | None = None
    max_joints: int | None = None
    max_waypoints: int | None = None
    max_samples: int | None = MAX_SAMPLES
    max_obstacles: int | None = None
    max_mesh_vertices: int | None = None
    max_shapes: int | None = None
    max_pairs: int | None = None
    max_result_values: int | None = None

    def check(self, name: str, count: int, field: str, what: str) -> None:
        """Raise :class:`~kdqp.errors.LimitError` when ``count`` passes limit ``name``."""
        maximum = getattr(self, name)
        if maximum is not None and count > maximum:
            raise LimitError(field, what, count, name, maximum)


@dataclass(frozen=True)
class PlanProblem:
    """A request compiled for planning.

    Attributes:
        request: The validated request (inline URDF already converted).
        system: Robots, virtual chains, coupling graph and circuits.
        solver: Solver settings.
        collision: Collision settings.
        scene: Collision elements and checked pairs, or ``None`` without geometry (or
            with collision avoidance disabled).
        times: Sample times (K,) [s].
        weights: Per robot, joint weights of the speed norm (n_i,).
        q0: Per robot, the given start (n_i,) [rad] or [m], or ``None`` to solve it.
        timing: How the task is timed.
        limits: The limits it was compiled under (a retimed task is held to them too).
        ik: Per robot, how a start that is not given is solved (empty: the defaults).
        setup_time: Wall time of compiling it [s] (``diagnostics.setup_time_s``).
    """

    request: PlanRequest
    system: System
    solver: SolverConfig
    collision: CollisionConfig
    scene: CollisionScene | None
    times: Array
    weights: tuple[Array, ...]
    q0: tuple[Array | None, ...]
    timing: TimingConfig = dataclasses.field(default_factory=TimingConfig)
    limits: RequestLimits = dataclasses.field(default_factory=lambda: RequestLimits())
    ik: tuple[IKConfig, ...] = ()
    setup_time: float = 0.0

    @property
    def sample_count(self) -> int:
        """Number of samples K."""
        return int(self.times.size)

    @property
    def dt(self) -> float:
        """The request's step [s] (the last step may be shorter)."""
        return float(self.request.dt)


def compile_request(request: PlanRequest | dict[str, Any], *,
                    limits: RequestLimits | None = None,
                    skip_urdf_meshes: bool = False) -> PlanProblem:
    """Validate, convert and check a request once.

    Args:
        request: A :class:`~kdqp.schemas.PlanRequest` or its JSON-compatible dict.
        limits: What the request may ask for (default: :data:`MAX_SAMPLES` samples only).
        skip_urdf_meshes: Leave out the collision meshes of inline URDF text instead of
            refusing them (refused when ``collision.enabled``: their files cannot be
            read here); for a viewer drawing what it can, never for planning.

    Returns:
        The frozen :class:`PlanProblem`.

    Raises:
        RequestError: invalid input, naming the field (``JointLimitError`` for a ``q0``
            outside the limits, ``LimitError`` beyond a limit).
    """
    tic = time.perf_counter()
    limits = RequestLimits() if limits is None else limits
    req = parse_request(request)
    limits.check("max_robots", len(req.robots), "robots", "robots")
    if any(r.urdf is not None or r.model is not None for r in req.robots):
        req = req.model_copy(update={"robots": [
            resolve_urdf(resolve_model(r, f"robots[{i}]"), f"robots[{i}]", limits,
                         refuse_meshes=req.collision.enabled and not skip_urdf_meshes)
            for i, r in enumerate(req.robots)]})
    _check_counts(req, limits)
    if req.solver.method == "qp" and req.solver.backend not in available_backends():
        raise RequestError("solver.backend", f"unknown QP backend {req.solver.backend!r}; "
                           f"installed: {available_backends()}")
    system = build_system(req)
    if system.planar:
        _check_in_plane(system)
    count = sample_count(system.start, system.end, req.dt)
    limits.check("max_samples", count, "dt", "samples")
    limits.check("max_result_values", 2 * count * sum(r.dof for r in system.robots), "dt",
                 "result values (samples × joints × 2)")
    collision = _plain(CollisionConfig, req.collision.model_dump())
    _check_timing(req, system)
    return PlanProblem(req, system, _plain(SolverConfig, req.solver.model_dump()), collision,
                       _scene(req, system, collision, limits),
                       sample_times(system.start, system.end, req.dt), _weights(req, system),
                       _starts(req, system), _timing(req), limits, _ik(req, system),
                       time.perf_counter() - tic)


#: How far a planar task may leave its arms' plane [m] / tilt out of it [rad].
PLANE_TOLERANCE = 1e-9


def _check_in_plane(system: System) -> None:
    """Every waypoint of a planar task keeps each tool in its arm's plane: the same height
    and the same tilt as at ``q = 0`` (planar joints turn about z and slide in x-y only).

    Raises:
        RequestError: naming the waypoint, its height offset [m] and tilt [rad].
    """
    free = system.initial_free()
    for c in system.chains:
        if not isinstance(c.trajectory, PoseTrajectory):
            continue
        field = c.field.replace("virtual_chain", "trajectory") if "tools[" in c.field \
            else "task.trajectory"
        for i, t in enumerate(c.trajectory.times):
            for robot, tool in zip(system.robots, system.desired_tools(float(t), free),
                                   strict=True):
                home = robot.tool_at_zero_in_world
                offset = abs(float(tool[2, 3] - home[2, 3]))
                tilt = float(np.abs(tool[2, :3] - home[2, :3]).max())
                if offset > PLANE_TOLERANCE or tilt > PLANE_TOLERANCE:
                    raise RequestError(f"{field}.poses[{i}]", f"puts {robot.name}'s tool "
                                       f"{offset:.3g} m off its plane and tilts it by "
                                       f"{tilt:.3g} rad out of it; a planar task stays in "
                                       "the arms' plane (z and the tilt of q = 0)")


def _check_timing(req: PlanRequest, system: System) -> None:
    """Timing ``optimal`` needs a limit to be fast against."""
    speed = req.task.max_object_speed
    limited = any(np.isfinite(r.max_velocity).any() or np.isfinite(r.max_acceleration).any()
                  for r in system.robots) or (speed is not None and (
                      speed.linear is not None or speed.angular is not None))
    if req.task.timing == "optimal" and not limited:
        raise RequestError("task.timing", "'optimal' timing needs joint speed or acceleration "
                           "limits, or task.max_object_speed, to move as fast as they allow")


def _timing(req: PlanRequest) -> TimingConfig:
    """The task's timing settings."""
    speed = req.task.max_object_speed
    inf = float("inf")
    return TimingConfig(req.task.timing,
                        inf if speed is None or speed.linear is None else speed.linear,
                        inf if speed is None or speed.angular is None else speed.angular)


def _plain(kind: type[Any], data: dict[str, Any]) -> Any:
    """A plain settings record from a schema section's fields."""
    names = {f.name for f in fields(kind)}
    values = {k: (tuple(tuple(e) for e in v) if isinstance(v, list) else v)
              for k, v in data.items() if k in names}
    return kind(**values)


# -- counts ------------------------------------------------------------------------------
def _trajectories(req: PlanRequest) -> list[tuple[str, Trajectory]]:
    task = req.task
    if isinstance(task, CarryTask):
        return [("task.trajectory", task.trajectory)]
    return [(f"task.tools[{i}].trajectory", t.trajectory) for i, t in enumerate(task.tools)]


def _shapes(req: PlanRequest) -> list[tuple[str, LinkShape]]:
    out = [(f"robots[{i}].links[{j}]", link) for i, r in enumerate(req.robots)
           for j, link in enumerate(r.links)]
    if isinstance(req.task, CarryTask):
        out += [(f"task.object_links[{j}]", link) for j, link in enumerate(req.task.object_links)]
    return out


def _check_counts(req: PlanRequest, limits: RequestLimits) -> None:
    """Count robots, joints, waypoints, obstacles, shapes and mesh vertices."""
    limits.check("max_robots", len(req.robots), "robots", "robots")
    for i, robot in enumerate(req.robots):
        limits.check("max_joints", len(robot.joints), f"robots[{i}].joints", "joints")
    waypoints = 0
    for path, trajectory in _trajectories(req):
        waypoints += len(trajectory.poses)
        limits.check("max_waypoints", waypoints, f"{path}.times", "waypoints")
    limits.check("max_obstacles", len(req.obstacles), "obstacles", "obstacles")
    shapes = _shapes(req) + [(f"obstacles[{j}]", o) for j, o in enumerate(req.obstacles)]
    limits.check("max_shapes", len(shapes), "robots", "collision shapes")
    vertices = 0
    for path, item in shapes:
        vertices += len(getattr(item.shape, "vertices", ()))
        limits.check("max_mesh_vertices", vertices, f"{path}.shape.vertices", "mesh vertices")


# -- robots --------------------------------------------------------------------------------
def resolve_urdf(spec: RobotSpec, field: str, limits: RequestLimits | None = None, *,
                 refuse_meshes: bool = True) -> RobotSpec:
    """Replace an inline URDF by the joints, tool and collision links it describes.

    The URDF comes as text only; no file or URL it names is opened. Its chain's joints
    count against ``max_joints``. A ``<collision>`` mesh on the chain is refused
    (``refuse_meshes``, unless the spec gives its own ``links``): its file cannot be read
    here, and dropping it would plan without that shape (``kdqp.Client`` converts such a
    URDF where its meshes are; the request compiler passes ``collision.enabled``).

    Raises:
        RequestError: the URDF is invalid, under ``{field}.…`` (a mesh collision shape:
            ``{field}.urdf.link[NAME]``); LimitError beyond a limit.
    """
    if spec.urdf is None:
        return spec
    from kdqp.models import from_urdf

    if not spec.base_link or not spec.tool_link:
        raise RequestError(f"{field}.urdf", "base_link and tool_link are required with urdf")
    try:
        converted = from_urdf(spec.urdf, spec.base_link, spec.tool_link,
                              on_mesh="refuse" if refuse_meshes and not spec.links else "skip")
    except RequestError as exc:
        raise RequestError(f"{field}.{exc.field}", exc.reason) from None
    n = len(converted.joints)
    if limits is not None:
        limits.check("max_joints", n, f"{field}.urdf", "joints")
    for name in ("q0", "weights"):
        value = getattr(spec, name)
        if value is not None and len(value) != n:
            raise RequestError(f"{field}.{name}", f"has {len(value)} values for {n} joints")
    return spec.model_copy(update={"joints": converted.joints, "tool": converted.tool,
                                   "links": spec.links or converted.links, "urdf": None})


def resolve_model(spec: RobotSpec, field: str) -> RobotSpec:
    """Replace a shipped model's name by its joints, tool and collision links.

    The factory gets the spec's ``name``, ``base`` and ``options``; the spec's own
    ``links`` (when given), ``q0``, ``weights`` and ``ik`` are kept.

    Raises:
        RequestError: unknown model (``{field}.model``), unknown option or one of the
            wrong type (``{field}.options.<key>``), or ``model`` together with ``joints``
            or ``urdf``.
    """
    if spec.model is None:
        if spec.options is not None:
            raise RequestError(f"{field}.options", "options need a model")
        return spec
    from kdqp.models import MODELS, names

    if spec.joints or spec.urdf is not None:
        raise RequestError(f"{field}.model", "give a model, joints or a urdf, not several")
    factory = MODELS.get(spec.model)
    if factory is None:
        raise RequestError(f"{field}.model", f"unknown robot model "
                           f"{abbreviate(spec.model)!r}; shipped: {names()}")
    options = dict(spec.options or {})
    _check_options(factory, options, f"{field}.options")
    try:
        built = factory(name=spec.name, base=spec.base, **options)
    except ValueError as exc:  # pydantic's ValidationError and RequestError are ValueErrors
        raise RequestError(f"{field}.options", abbreviate(str(exc))) from None
    n = len(built.joints)
    for name in ("q0", "weights"):
        value = getattr(spec, name)
        if value is not None and len(value) != n:
            raise RequestError(f"{field}.{name}", f"has {len(value)} values for {n} joints")
    return spec.model_copy(update={"joints": built.joints, "tool": built.tool,
                                   "links": spec.links or built.links, "model": None,
                                   "options": None})


def _check_options(factory: Any, options: dict[str, Any], field: str) -> None:
    """Each option is a keyword of the factory with a value of its default's type."""
    params = {k: p for k, p in inspect.signature(factory).parameters.items()
              if p.kind is inspect.Parameter.KEYWORD_ONLY}
    for key, value in options.items():
        if key not in params:
            raise RequestError(f"{field}.{abbreviate(key)}", f"unknown option; the model "
                               f"takes {sorted(params)}")
        default = params[key].default
        kind = (int, float) if isinstance(default, float) else type(default)
        if isinstance(value, bool) != isinstance(default, bool) or not isinstance(value, kind):
            raise RequestError(f"{field}.{key}", f"expected {type(default).__name__}, got "
                               f"{type(value).__name__}")
        if isinstance(value, float) and not np.isfinite(value):
            raise RequestError(f"{field}.{key}", "must be finite")


def robot_from_spec(spec: RobotSpec, field: str) -> Robot:
    """Build a :class:`~kdqp.robot.Robot` from its request entry (resolving an inline URDF;
    its kinematics only, so collision meshes are not needed)."""
    spec = resolve_urdf(resolve_model(spec, field), field, refuse_meshes=False)
    joints = []
    for j in spec.joints:
        joints.append(Joint(
            JointType(j.type), tuple(j.axis), tuple(j.point), j.pitch,  # type: ignore[arg-type]
            -np.inf if j.lower is None else j.lower,
            np.inf if j.upper is None else j.upper,
            np.inf if j.max_velocity is None else j.max_velocity, j.name,
            np.inf if j.max_acceleration is None else j.max_acceleration,
            np.inf if j.max_jerk is None else j.max_jerk))
    return Robot(spec.name, joints, spec.tool.matrix(), spec.base.matrix())


def _check_planar(robot: Robot, field: str) -> None:
    base = robot.base_in_world
    if abs(base[2, 2] - 1.0) > 1e-9:
        raise RequestError(f"{field}.base", "a planar robot's base may only turn about z")
    for i, j in enumerate(robot.joints):
        a = np.asarray(j.axis) / np.linalg.norm(j.axis)
        if j.type is JointType.PRISMATIC and abs(a[2]) > 1e-9:
            raise RequestError(f"{field}.joints[{i}].axis", "a planar prismatic joint must "
                               "slide in the x-y plane")
        if j.type is not JointType.PRISMATIC and abs(abs(a[2]) - 1.0) > 1e-9:
            raise RequestError(f"{field}.joints[{i}].axis", "a planar revolute joint must "
                               "turn about z")


# -- system --------------------------------------------------------------------------------
def _chain(spec: VirtualChainSpec, planar: bool, field: str) -> VirtualChain:
    kind = CHAIN_KINDS.get(spec.type)
    if kind is None:  # pragma: no cover - the schema restricts the names
        raise RequestError(f"{field}.type", f"unknown virtual chain type {spec.type!r}")
    if kind.planar != planar:
        want = "planar (PPR, RPR)" if planar else "spatial (3P3R, PPPS, RPPS, RRPS)"
        raise RequestError(f"{field}.type", f"{spec.type} does not fit a "
                           f"{'planar' if planar else 'spatial'} system; use a {want} chain")
    try:
        return VirtualChain(spec.type, spec.free)
    except ValueError as exc:
        raise RequestError(f"{field}.free", str(exc)) from None


def _trajectory(spec: Trajectory, field: str, timing: str) -> PoseTrajectory:
    poses = [p.matrix() for p in spec.poses]
    times: list[float] | Array | None = spec.times
    if times is None:
        if timing != "optimal":
            raise RequestError(f"{field}.times", "waypoint times are required unless "
                               "task.timing is 'optimal'")
        times = path_parameter(poses, f"{field}.poses")
    try:
        return PoseTrajectory(times, poses, spec.boundary)
    except ValueError as exc:
        raise RequestError(field, str(exc)) from None


class _GraphBuilder:
    """Edges of the coupling graph, in the order robots and chains are added."""

    def __init__(self, robots: list[Robot]) -> None:
        self.robots = robots
        self.index = {r.name: i for i, r in enumerate(robots)}
        self.edges: list[Edge] = []
        self.robot_edges = [0] * len(robots)
        self.chain_edges: list[int] = []
        self.chains: list[TaskChain] = []
        self.used: list[int] = []

    def robot(self, name: str, field: str, again: str) -> int:
        """Add the robot called ``name`` (named at ``field``) and return its index."""
        if name not in self.index:
            raise RequestError(field, f"unknown robot {name!r}")
        ri = self.index[name]
        if ri in self.used:
            raise RequestError(field, f"robot {name!r} {again}")
        self.used.append(ri)
        self.robot_edges[ri] = len(self.edges)
        r = self.robots[ri]
        self.edges.append(Edge(f"R:{r.name}", GROUND, tool_node(r.name), r.dof))
        return ri

    def chain(self, c: TaskChain) -> None:
        """Add a virtual chain."""
        self.chain_edges.append(len(self.edges))
        self.edges.append(Edge(c.name, c.tail, c.head, c.chain.dof, virtual=True))
        self.chains.append(c)


def _carry(task: CarryTask, graph: _GraphBuilder, planar: bool) -> tuple[list[Array], int]:
    """Carry chains (the paper's Figure 4); returns the grasps per robot and the carrier."""
    traj = _trajectory(task.trajectory, "task.trajectory", task.timing)
    chain = _chain(task.virtual_chain, planar, "task.virtual_chain")
    grasps: list[Array] = [np.eye(4)] * len(graph.robots)
    first, first_grasp = -1, np.eye(4)
    for g_i, grasp in enumerate(task.grasps):
        ri = graph.robot(grasp.robot, f"task.grasps[{g_i}].robot", "grasps twice")
        g = grasps[ri] = grasp.tool_in_object.matrix()
        name = graph.robots[ri].name
        if first < 0:
            first, first_grasp = ri, g
            graph.chain(TaskChain("CV:object", chain, GROUND, tool_node(name), traj, None, g,
                                  "task.virtual_chain", True))
            continue
        head = tool_node(graph.robots[first].name)
        graph.chain(TaskChain(f"CV:{name}", VirtualChain("PPR" if planar else "3P3R"),
                              tool_node(name), head, None, inverse(g) @ first_grasp,
                              np.eye(4), f"task.grasps[{g_i}]", False))
    return grasps, first


def _track(task: TrackTask, graph: _GraphBuilder, planar: bool) -> None:
    """Track chains: one from the ground to each tool."""
    for t_i, tool in enumerate(task.tools):
        ri = graph.robot(tool.robot, f"task.tools[{t_i}].robot", "has two tool tasks")
        field = f"task.tools[{t_i}].virtual_chain"
        name = graph.robots[ri].name
        graph.chain(TaskChain(f"CV:{name}", _chain(tool.virtual_chain, planar, field), GROUND,
                              tool_node(name),
                              _trajectory(tool.trajectory, f"task.tools[{t_i}].trajectory",
                                          task.timing),
                              None, np.eye(4), field, True))


def build_system(request: PlanRequest) -> System:
    """Robots, virtual chains, coupling graph and circuits of a validated request.

    Raises:
        RequestError: unknown robot names, unused robots, chains that do not fit the
            space, singular chain coordinates, invalid trajectories.
    """
    planar = request.space == "planar"
    robots = [robot_from_spec(spec, f"robots[{i}]") for i, spec in enumerate(request.robots)]
    if planar:
        for i, r in enumerate(robots):
            _check_planar(r, f"robots[{i}]")
    graph = _GraphBuilder(robots)
    grasps: list[Array] = []
    carrier = -1
    if isinstance(request.task, CarryTask):
        grasps, carrier = _carry(request.task, graph, planar)
    else:
        _track(request.task, graph, planar)
    for i, r in enumerate(robots):
        if i not in graph.used:
            raise RequestError(f"robots[{i}].name", f"robot {r.name!r} takes no part in the task")
    return assemble_system(robots, graph.chains, graph.edges, graph.robot_edges,
                           graph.chain_edges, planar=planar, kind=request.task.kind,
                           grasps=grasps, carrier=carrier)


# -- geometry, weights, start ---------------------------------------------------------------
def _shape_input(link: LinkShape, field: str) -> ShapeInput:
    return ShapeInput(link.name, field, make_shape(link.shape, f"{field}.shape"),
                      check_pose(link.pose.matrix(), f"{field}.pose"), link.after_joint)


def _scene(req: PlanRequest, system: System, config: CollisionConfig,
           limits: RequestLimits) -> CollisionScene | None:
    """The collision scene, or ``None`` without geometry or with avoidance disabled."""
    if not (any(r.links for r in req.robots) or req.obstacles) or not config.enabled:
        return None
    links = [[_shape_input(link, f"robots[{i}].links[{j}]") for j, link in enumerate(r.links)]
             for i, r in enumerate(req.robots)]
    obstacles = [ShapeInput(o.name, f"obstacles[{j}]",
                            make_shape(o.shape, f"obstacles[{j}].shape"),
                            check_pose(o.pose.matrix(), f"obstacles[{j}].pose"))
                 for j, o in enumerate(req.obstacles)]
    object_links = [] if not isinstance(req.task, CarryTask) else [
        _shape_input(link, f"task.object_links[{j}]")
        for j, link in enumerate(req.task.object_links)]
    return build_scene(system, links, obstacles, object_links, config, limits.max_pairs)


def _ik(req: PlanRequest, system: System) -> tuple[IKConfig, ...]:
    """Per robot, its IK settings; a seed has one value per joint, within the limits."""
    out = []
    for i, (robot, spec) in enumerate(zip(system.robots, req.robots, strict=True)):
        seed = spec.ik.seed
        if seed is not None:
            field = f"robots[{i}].ik.seed"
            if len(seed) != robot.dof:
                raise RequestError(field, f"has {len(seed)} values for {robot.dof} joints")
            for j, v in enumerate(seed):
                if not robot.lower[j] <= v <= robot.upper[j]:
                    bound = robot.lower[j] if v < robot.lower[j] else robot.upper[j]
                    raise JointLimitError(f"{field}[{j}]", j, float(v), float(bound))
        out.append(IKConfig(None if seed is None else tuple(seed), spec.ik.attempts,
                            spec.ik.prefer))
    return tuple(out)


def _weights(req: PlanRequest, system: System) -> tuple[Array, ...]:
    return tuple(np.ones(r.dof) if spec.weights is None else np.asarray(spec.weights)
                 for r, spec in zip(system.robots, req.robots, strict=True))


def _starts(req: PlanRequest, system: System) -> tuple[Array | None, ...]:
    """Given starts, checked: one value per joint, within the limits, closing the task."""
    desired = system.desired_tools(system.start, system.initial_free())
    out: list[Array | None] = []
    for i, (robot, spec) in enumerate(zip(system.robots, req.robots, strict=True)):
        if spec.q0 is None:
            out.append(None)
            continue
        field = f"robots[{i}].q0"
        q = np.asarray(spec.q0, dtype=float)
        if q.size != robot.dof:
            raise RequestError(field, f"has {q.size} values for {robot.dof} joints")
        for j in range(robot.dof):
            name = robot.joints[j].name
            if q[j] < robot.lower[j]:
                raise JointLimitError(f"{field}[{j}]", j, float(q[j]), float(robot.lower[j]),
                                      name)
            if q[j] > robot.upper[j]:
                raise JointLimitError(f"{field}[{j}]", j, float(q[j]), float(robot.upper[j]),
                                      name)
        dist, ang = (float(x) for x in pose_gaps(system.planar, desired[i],
                                                 robot.tool_in_world(q)))
        if dist > START_TOLERANCE or ang > START_TOLERANCE:
            raise RequestError(field, f"puts the tool {dist:.3g} m and {ang:.3g} rad from "
                               "the task start; give a closing q0 or null to solve it")
        out.append(q)
    return tuple(out)
