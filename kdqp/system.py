"""A cooperative system: robots, virtual chains, coupling graph and circuits.

:mod:`kdqp.compile` builds it from a request; nothing here reads the request.

Carry task (the paper's case, Figure 4): the object is held rigidly by the first
grasping robot's tool, so object and that tool are one body. The task chain runs from
the ground to that body and places the **object frame** (``tool_in_object`` of the
first grasp sits between the chain end and the tool); each further grasping robot's tool
is tied to the first tool by a virtual chain holding their constant relative pose
(null speeds, as in the paper). Track task: one chain from the ground to each tool.

Virtual chains grow the spanning tree, so every robot is a chord and closes a circuit
of its own: with two robots and the edge order ``[R1, CV1, R2, CV2]`` the circuit
matrix is the paper's eq. 19 and the network matrix eq. 22.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass, field

import numpy as np

from kdqp.errors import RequestError
from kdqp.interpolation import PoseTrajectory, RetimedTrajectory
from kdqp.network import CouplingGraph, Edge, split
from kdqp.robot import Robot
from kdqp.se3 import PLANAR_ROWS, Array, adjoint, inverse
from kdqp.virtual_chains import VirtualChain

GROUND = "ground"


def tool_node(robot: str) -> str:
    """Graph node name of a robot's tool body."""
    return f"{robot}/tool"


@dataclass
class TaskChain:
    """A virtual chain of the system.

    Attributes:
        name: Edge name.
        chain: The Assur chain.
        tail: Tail body.
        head: Head body.
        trajectory: Task pose of the chain end in the tail frame over time, or ``None``
            for a constant pose.
        constant: The constant end pose (4×4) when ``trajectory`` is ``None``.
        head_offset: Pose of the head body's frame in the chain-end frame (4×4).
        field: Request field that defines it.
        is_task: Whether it carries the task (relaxed by slack when allowed).
        free_offset: Index of its first free joint in the free-joint state vector.
    """

    name: str
    chain: VirtualChain
    tail: str
    head: str
    trajectory: PoseTrajectory | RetimedTrajectory | None
    constant: Array | None
    head_offset: Array
    field: str
    is_task: bool
    free_offset: int = 0

    def task_pose(self, t: float) -> Array:
        """Task pose of the chain end in the tail frame at ``t`` (4×4)."""
        if self.trajectory is None:
            assert self.constant is not None
            return self.constant
        return self.trajectory.poses(t)[0]


@dataclass
class Circuit:
    """One independent circuit: a robot chord closed through virtual chains.

    Attributes:
        robot: Index of the robot closing the circuit.
        sign: Its entry in ``B``.
        chains: ``(chain index, B entry)`` of the virtual chains on the circuit.
    """

    robot: int
    sign: float
    chains: list[tuple[int, float]]


@dataclass
class System:
    """Robots, virtual chains, coupling graph and circuits of a request."""

    robots: list[Robot]
    chains: list[TaskChain]
    graph: CouplingGraph
    circuits: list[Circuit]
    planar: bool
    kind: str
    start: float
    end: float
    robot_edges: list[int]
    chain_edges: list[int]
    grasp_in_object: list[Array] = field(default_factory=list)  # carry: per robot
    n_free: int = 0
    carrier: int = -1  # carry: the first grasping robot (the object rides on its tool)

    @property
    def joint_slices(self) -> list[slice]:
        """Each robot's slice of the concatenated joint vector."""
        out, start = [], 0
        for r in self.robots:
            out.append(slice(start, start + r.dof))
            start += r.dof
        return out

    @property
    def rows(self) -> list[int]:
        """Twist rows in use: all six, or :data:`PLANAR_ROWS`."""
        return list(PLANAR_ROWS) if self.planar else list(range(6))

    @property
    def lam(self) -> int:
        """Order λ of the screw system (6 spatial, 3 planar)."""
        return 3 if self.planar else 6

    def initial_free(self, task_poses: Sequence[Array | None] | None = None) -> Array:
        """Free joint values where the task poses put them (n_free,): per chain, its task
        pose in the tail frame (4×4; ``None``: its constant pose); default: the start."""
        poses = self._task_poses(self.start) if task_poses is None else task_poses
        out = [c.chain.initial_free(self._task_or_constant(c, p))
               for c, p in zip(self.chains, poses, strict=True)]
        return np.concatenate(out) if out else np.zeros(0)

    def _task_poses(self, t: float) -> list[Array | None]:
        return [None if c.trajectory is None else c.trajectory.poses(t)[0]
                for c in self.chains]

    @staticmethod
    def _task_or_constant(chain: TaskChain, pose: Array | None) -> Array:
        task = chain.constant if pose is None else pose
        assert task is not None
        return task

    def ends_for(self, task_poses: Sequence[Array | None], free: Array) -> list[Array]:
        """Desired end pose of every chain in its tail frame (4×4 each) for its task pose
        (4×4 in the tail frame; ``None``: its constant pose) and the free joint values."""
        return [c.chain.end_pose(self._task_or_constant(c, p),
                                 free[c.free_offset: c.free_offset + c.chain.n_free])
                for c, p in zip(self.chains, task_poses, strict=True)]

    def chain_ends(self, t: float, free: Array) -> list[Array]:
        """Desired end pose of every chain in its tail frame at ``t`` (4×4 each)."""
        return self.ends_for(self._task_poses(t), free)

    def desired_for(self, task_poses: Sequence[Array | None], free: Array
                    ) -> tuple[Array, dict[str, Array], list[Array]]:
        """Desired tool poses (R×4×4, world), every body's pose and the chain ends for the
        chains' task poses (``None``: constant) and the free joint values."""
        ends = self.ends_for(task_poses, free)
        poses = self.node_poses(ends)
        return np.stack([poses[tool_node(r.name)] for r in self.robots]), poses, ends

    def node_poses(self, ends: list[Array]) -> dict[str, Array]:
        """World pose of every body, composed along the tree of virtual chains."""
        poses = {GROUND: np.eye(4)}
        pending = list(range(len(self.chains)))
        while pending:
            progressed = False
            for i in list(pending):
                c = self.chains[i]
                if c.tail in poses:
                    poses[c.head] = poses[c.tail] @ ends[i] @ c.head_offset
                elif c.head in poses:
                    poses[c.tail] = poses[c.head] @ inverse(ends[i] @ c.head_offset)
                else:
                    continue
                pending.remove(i)
                progressed = True
            if not progressed:  # pragma: no cover - guarded by the graph construction
                raise RuntimeError("virtual chains do not form a tree from the ground")
        return poses

    def desired_tools(self, t: float, free: Array) -> list[Array]:
        """Desired tool pose of every robot at ``t`` for the given free values."""
        return list(self.desired_for(self._task_poses(t), free)[0])

    def tail_pose(self, chain: int, poses: dict[str, Array]) -> Array:
        """World pose of a chain's tail body."""
        return poses[self.chains[chain].tail]


@dataclass
class NetworkSnapshot:
    """The Kirchhoff–Davies matrices of a system at one configuration (eq. 19–24).

    Attributes:
        circuit_matrix: ``B`` expanded per joint (c × Σ dof), eq. 19.
        network: ``N = [D diag(B_b)]_b`` ((λc) × Σ dof), eq. 21–22.
        primary: Mask of the primary (prescribed virtual) joints (Σ dof,).
        secondary_matrix: ``N_s`` (eq. 24): robot joints and free virtual joints.
        primary_matrix: ``N_p`` (eq. 23).
        primary_speeds: ``q̇_p`` (eq. 25, 28): prescribed virtual joint speeds from the
            task's exact derivative.
    """

    circuit_matrix: Array
    network: Array
    primary: Array
    secondary_matrix: Array
    primary_matrix: Array
    primary_speeds: Array


def network_snapshot(system: System, q: list[Array], t: float,
                     free: Array | None = None) -> NetworkSnapshot:
    """Network matrices of ``system`` at robot configurations ``q`` and time ``t``.

    Args:
        system: The system.
        q: Joint values per robot.
        t: Time [s] (places the virtual chains on the task).
        free: Free joint values (defaults to their initial values).
    """
    free = system.initial_free() if free is None else free
    ends = system.chain_ends(t, free)
    poses = system.node_poses(ends)
    rows = system.rows
    blocks: list[Array] = []
    primary: list[Array] = []
    speeds: list[Array] = []
    edge_chain = {e: i for i, e in enumerate(system.chain_edges)}
    edge_robot = {e: i for i, e in enumerate(system.robot_edges)}
    for e in range(len(system.graph.edges)):
        if e in edge_robot:
            r = edge_robot[e]
            blocks.append(system.robots[r].screws_in_world(q[r])[rows])
            primary.append(np.zeros(system.robots[r].dof, dtype=bool))
            continue
        c = system.chains[edge_chain[e]]
        f = free[c.free_offset: c.free_offset + c.chain.n_free]
        tail = poses[c.tail]
        blocks.append(c.chain.columns_in_world(tail, ends[edge_chain[e]], f)[rows])
        primary.append(~c.chain.free_mask)
        if c.trajectory is None:
            qd = np.zeros(c.chain.dof)
        else:  # task twist (world) → tail frame → chain joint speeds
            twist_world = c.trajectory.twists(t)[0]
            twist_tail = adjoint(inverse(tail)) @ twist_world
            qd = c.chain.speeds(ends[edge_chain[e]], twist_tail, f)
        speeds.append(qd[~c.chain.free_mask])
    mask = np.concatenate(primary)
    n = system.graph.network_matrix(blocks)
    n_s, n_p = split(n, mask)
    return NetworkSnapshot(system.graph.circuit_matrix(), n, mask, n_s, n_p,
                           np.concatenate(speeds))


def assemble_system(robots: list[Robot], chains: list[TaskChain], edges: list[Edge],
                    robot_edges: list[int], chain_edges: list[int], *, planar: bool,
                    kind: str, grasps: list[Array], carrier: int) -> System:
    """The system of robots and virtual chains joined by the coupling-graph ``edges``.

    Args:
        robots: The robots.
        chains: The virtual chains, in edge order.
        edges: Every coupling, robots and chains; their order is the column order of
            ``B`` and ``N``.
        robot_edges: Edge index of every robot.
        chain_edges: Edge index of every chain.
        planar: Whether the system is planar (λ = 3).
        kind: ``carry`` or ``track``.
        grasps: Carry: per robot, its tool in the object frame (4×4); else empty.
        carrier: Carry: index of the first grasping robot; else −1.

    Raises:
        RequestError: the trajectories share no time interval, or a chain's coordinates
            are singular at its start or end.
    """
    starts = [c.trajectory.start for c in chains if c.trajectory is not None]
    ends = [c.trajectory.end for c in chains if c.trajectory is not None]
    start, end = max(starts), min(ends)
    if not end > start:
        raise RequestError("task", "the tool trajectories share no time interval")
    offset = 0
    for c in chains:
        c.free_offset = offset
        offset += c.chain.n_free
        try:  # singular coordinates of polar/cylindrical/spherical chains
            c.chain.coordinates(c.task_pose(start)[:3, 3])
            c.chain.coordinates(c.task_pose(end)[:3, 3])
        except ValueError as exc:
            raise RequestError(f"{c.field}.type", str(exc)) from None
    graph = CouplingGraph(edges, GROUND)
    return System(robots, chains, graph, _circuits(graph, robot_edges, chain_edges), planar,
                  kind, start, end, robot_edges, chain_edges, grasps, offset, carrier)


def _circuits(graph: CouplingGraph, robot_edges: list[int], chain_edges: list[int]
              ) -> list[Circuit]:
    """One circuit per chord of the graph, each closed by exactly one robot."""
    edge_to_robot = {e: i for i, e in enumerate(robot_edges)}
    edge_to_chain = {e: i for i, e in enumerate(chain_edges)}
    circuits = []
    for ci in range(graph.n_circuits):
        members = graph.circuit_edges(ci)
        robots_in = [(edge_to_robot[e], s) for e, s in members if e in edge_to_robot]
        assert len(robots_in) == 1, "each circuit holds exactly one robot by construction"
        circuits.append(Circuit(robots_in[0][0], robots_in[0][1],
                                [(edge_to_chain[e], s) for e, s in members if e in edge_to_chain]))
    return circuits
