"""Online control: one Kirchhoff–Davies QP per control tick, from the measured joints.

A :class:`Controller` is built once from the same description as a plan request, minus the
trajectory (robots, grasps or tools, virtual chain, limits with acceleration and jerk,
collision geometry and settings, solver settings). Each tick takes the measured joint
values and the desired pose **and twist** of the object (carry) or of each tool (track),
and returns the joint speeds to hold over the tick: the planner's own step
(:meth:`kdqp.planner.Planner.step_to`) towards ``exp(dt · twist) · pose``, so the
feedforward twist moves the target over the tick and the measured error is fed back
(``solver.feedback_gain``; 1 removes it within the tick). A tick never raises: one the
limits do not let follow the target is relaxed (the closure exact, the target missed by
the least slack; status ``relaxed``), or, with ``relax=False``, ``infeasible`` with zero
speeds and the binding limit named; the controller stays usable.

The tick is compiled (:class:`kdqp.tick.CompiledStep`: targets, kinematics, bounds, the
equality, daqp and the checks in one C call, the previous ticks remembered in C)
whenever the planner's step is (:func:`kdqp.tick.unsupported`: no free joints, no
repulsion or manipulability cost, daqp, the native kernels). With collision geometry of
capsules, spheres, boxes and convex meshes the tick computes the velocity damper's rows
in the same C call (:meth:`kdqp.tick.CompiledStep.set_collision`, the damper's memory
kept in C); with cylinders, whose pair distances may need fcl from Python, the collision
kernels evaluate the rows just before that call. A tick the compiled code cannot solve
is redone by the Python step, which also explains it (the damper's memory handed over
both ways). Free virtual joints (e.g. a carried part free to turn about its axis) are variables
of each tick, remembered from tick to tick (:attr:`Controller.free_joints`; they start
where the first target puts them), on the Python step.
"""

from __future__ import annotations

import copy
import functools
import time
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any, NamedTuple

import numpy as np

from kdqp.api import planner_of
from kdqp.collision.geometry import CollisionError
from kdqp.compile import PlanProblem, compile_request, robot_from_spec
from kdqp.equality import sample_error
from kdqp.errors import RequestError
from kdqp.interpolation import PoseTrajectory
from kdqp.planner import MAX_CORRECTIONS, Kinematics, StepRecord, StepState
from kdqp.schemas import PlanRequest, Pose, RobotSpec
from kdqp.se3 import Array, exp6, inverse, log6
from kdqp.system import tool_node
from kdqp.terms import Remembers, StepContext
from kdqp.tick import CompiledStep, sole_damper, stacked_rows

__all__ = ["Controller", "Followed", "Tick"]

_EMPTY = np.zeros(0)


class Tick(NamedTuple):
    """What one tick decided (a named tuple: cheap to make at every tick).

    Attributes:
        qd: Per robot, the joint speeds to hold over the tick (n_i,) [rad/s] or [m/s]
            (zeros when the tick is not ``ok``).
        status: ``ok``, ``relaxed``, ``infeasible`` or ``solver_failed``.
        message: Why it is not ``ok`` (the binding limit or pair), else empty.
        task_error: Largest position [m] or rotation [rad] gap between the measured tools
            and the target at the tick's start.
        clearance: Smallest clearance of the checked pairs at the tick's start [m], if any.
        active: Joints at their speed limit in the answer (``robot joint`` labels).
        time_s: Wall time of the tick [s].
        free: The free virtual joints' values after the tick (n_free,) [m] or [rad]
            (chain order), or ``None`` without free joints.
        closure_error: A carry by two or more robots: the largest gap [m] or [rad] (as
            ``task_error``) between each measured tool and where the first robot's tool
            and the grasps put it (``tool_0 · grasp_0⁻¹ · grasp_r``: the closure the task
            equality holds), at the tick's start; ``None`` otherwise.
    """

    qd: list[Array]
    status: str
    message: str
    task_error: float
    clearance: float | None
    active: Sequence[str] = ()
    time_s: float = 0.0
    free: Array | None = None
    closure_error: float | None = None


@dataclass(frozen=True)
class Followed:
    """A controller run along a trajectory (:meth:`Controller.follow`).

    Attributes:
        t: Tick times (K,) [s]. q: Joint values at the ticks (K × n_joints).
        qd: Speeds held from each tick (K × n_joints). ticks: One :class:`Tick` per tick.
    """

    t: Array
    q: Array
    qd: Array
    ticks: list[Tick]


def _relaxed_message(slack: float) -> str:
    """The message of a relaxed tick (task slack ``|σ| dt`` [m, rad])."""
    return (f"relaxed: the limits do not let the tick follow the target; task slack "
            f"{slack:.3g} (m, rad) over the tick, the closure kept")


def _with_placeholder(description: dict[str, Any]) -> dict[str, Any]:
    """The description as a plan request: a constant trajectory at the tools' q = 0 poses
    (only the system is built from it) and no ``q0`` (the controller measures the state)."""
    req = copy.deepcopy(description)
    robots = req.get("robots", [])
    for r in robots:
        r.pop("q0", None)
    task = req.get("task", {})

    def hold(robot_name: str, grasp: Any = None) -> dict[str, Any]:
        spec = next((r for r in robots if r.get("name") == robot_name), None)
        if spec is None:
            raise RequestError("task", f"unknown robot {robot_name!r}")
        robot = robot_from_spec(RobotSpec.model_validate(spec), "robots[0]")
        pose = robot.tool_at_zero_in_world
        if grasp is not None:
            pose = pose @ inverse(Pose.model_validate(grasp).matrix())
        doc = Pose.from_matrix(pose).model_dump()
        return {"times": [0.0, 1.0], "poses": [doc, doc]}

    if task.get("kind") == "carry" and "trajectory" not in task:
        first = (task.get("grasps") or [{}])[0]
        task["trajectory"] = hold(first.get("robot", ""), first.get("tool_in_object", {}))
    for tool in task.get("tools", []) if task.get("kind") == "track" else []:
        tool.setdefault("trajectory", hold(tool.get("robot", "")))
    return req


class Controller:
    """Online redundancy resolution of a cooperative system (module docstring).

    Args:
        description: A plan request (dict or :class:`~kdqp.schemas.PlanRequest`) whose
            trajectories may be left out; ``dt`` is the nominal tick [s].
        relax: A tick the limits do not let follow the target is re-solved with the task
            relaxed: the closure of a carry stays exact and the target is missed by the
            least weighted slack (``solver.slack_weight``), status ``relaxed``. Without
            it (or when even the closure cannot hold) the tick is ``infeasible`` with
            zero speeds, and the next tick starts from those. Default: relaxed unless
            the description sets ``solver.relax`` to false.

    Raises:
        RequestError: invalid description, naming the field.
    """

    def __init__(self, description: dict[str, Any] | PlanRequest, *,
                 relax: bool | None = None) -> None:
        doc = description.model_dump(mode="json", exclude_unset=True) \
            if isinstance(description, PlanRequest) else description
        solver = doc.get("solver") if isinstance(doc, dict) else None
        given = solver.get("relax") if isinstance(solver, dict) else None
        #: Whether a tick that cannot follow the target is relaxed (see the class).
        self.relax = relax if relax is not None else given is not False
        self.problem: PlanProblem = compile_request(_with_placeholder(doc))
        system = self.problem.system
        self.planner = planner_of(self.problem)
        tools = [tool_node(r.name) for r in system.robots]
        # Per virtual chain, which target sets its pose (carry: the object's; track: its
        # robot's tool), or None for a chain of constant pose (a grasp).
        self._target_of = [None if c.trajectory is None else
                           0 if system.kind == "carry" else tools.index(c.head)
                           for c in system.chains]
        self._free: Array | None = None
        self._grasps = system.grasp_in_object if system.kind == "carry" else []
        #: Per robot after the first, its tool in the first robot's (grasp_0⁻¹ grasp_r).
        self._closure = None if len(self._grasps) < 2 else np.stack(
            [inverse(self._grasps[0]) @ g for g in self._grasps[1:]])
        self._labels = [f"{r.name} {name}" for r in system.robots for name in r.joint_names]
        planner = self.planner
        #: The compiled tick, or ``None`` (``planner.compiled_reason`` says why).
        self.compiled: CompiledStep | None = None if planner.compiled_reason is not None \
            else CompiledStep(planner.group, planner.equality.layout, self.problem.solver,
                              planner.constraints, planner.objectives, MAX_CORRECTIONS,
                              self._grasps, corrects=planner.corrects, relax=self.relax,
                              slack_columns=planner.slack_columns)
        self._vmax = planner.group.limits[2]
        #: The compiled tick's one velocity damper, also the source of the clearance (its
        #: rows and the clearance in one call).
        self._damper = None if self.compiled is None else sole_damper(
            self.compiled.row_terms, planner.clearance_source)
        if self.compiled is not None and self._damper is not None:  # its rows in the tick
            self.compiled.set_collision(self._damper, planner.slices)
        self.reset()

    @property
    def robots(self) -> list[str]:
        """Robot names, in the order of :attr:`Tick.qd`."""
        return [r.name for r in self.problem.system.robots]

    def reset(self, *, at_rest: bool = True) -> None:
        """Forget the previous ticks (a new start; ``at_rest``: the robots stand still)."""
        rest = np.zeros(self.planner.n_joints) if at_rest else None
        self._speeds: tuple[Array | None, Array | None] = (rest, rest)
        self._predicted: Array | None = None
        self._previous: Array | None = None
        self._previous_dt = 0.0
        self._k = 0
        self._free = None  # the free joints start where the first target puts them
        for con in self.planner.constraints:
            if isinstance(con, Remembers):
                con.reset()
        if self.compiled is not None:
            self.compiled.reset(at_rest)

    def _tools(self, pose: Array | Sequence[Array]) -> Array:
        """Per robot, the tool pose a target asks for (R×4×4)."""
        if self._grasps:
            obj = np.asarray(pose, dtype=float)
            return np.stack([obj @ g for g in self._grasps])
        return np.stack([np.asarray(p, dtype=float) for p in pose])

    def step(self, q_measured: Array, target_pose: Array | Sequence[Array],
             target_twist: Array | Sequence[Array], dt: float,
             qd_previous: Array | None = None) -> Tick:
        """One tick.

        Args:
            q_measured: Joint values of every robot, concatenated (n_joints,) [rad] or [m].
            target_pose: Carry: the object's desired pose (4×4, world); track: one tool
                pose per robot.
            target_twist: Its desired world twist ``[ω; v_O]`` (6,), or one per tool.
            dt: The tick [s].
            qd_previous: The speeds actually held over the previous tick (n_joints,), if
                measured; default: the previous tick's answer.

        Returns:
            The :class:`Tick`; never raises for an infeasible tick, nor for collision terms
            that cannot be evaluated (e.g. non-finite joint values): ``solver_failed``.
        """
        wall = time.perf_counter()
        try:
            return self._step(q_measured, target_pose, target_twist, dt, qd_previous, wall)
        except CollisionError as exc:
            return self._failed_tick(f"the collision terms failed: {exc}", float(dt), wall)

    def _step(self, q_measured: Array, target_pose: Array | Sequence[Array],
              target_twist: Array | Sequence[Array], dt: float, qd_previous: Array | None,
              wall: float) -> Tick:
        """:meth:`step`: the compiled tick, or the Python one where it hands the tick back."""
        if self.compiled is None:
            return self._python_tick(q_measured, target_pose, target_twist, dt, qd_previous,
                                     wall)
        context, kinematics = None, None
        fused = self.compiled.fused  # the tick computes the damper's rows itself
        if self.compiled.row_terms and not fused:  # the rows need the kinematics here
            context, kinematics = self._collision_context(q_measured, float(dt))
        tick = self._compiled_tick(q_measured, target_pose, target_twist, dt, qd_previous,
                                   wall, context)
        if tick is not None:
            return tick
        self._recall()
        if fused:  # the Python tick evaluates the rows, from the damper memory of the C one
            context, kinematics = self._collision_context(q_measured, float(dt))
        state = self._state(q_measured, target_pose, qd_previous, kinematics)
        if context is not None:  # the same context: the damper evaluated its rows once
            context.previous, context.earlier = state.speeds
            context.previous_dt = self._previous_dt
        tick = self._python_tick(q_measured, target_pose, target_twist, dt, qd_previous,
                                 wall, state, context)
        self.compiled.set_state(*self._speeds, self._predicted, self._previous,
                                self._previous_dt)
        if fused and self._damper is not None:  # the rows it evaluated, for the next tick
            self.compiled.set_collision_memory(self._damper.memory(self._k - 1))
        return tick

    def _failed_tick(self, message: str, dt: float, wall: float) -> Tick:
        """A ``solver_failed`` tick answering zero speeds, remembered as a failed tick is
        (:meth:`_remember`)."""
        held = self._speeds[0] if self.compiled is None else self.compiled.state()[0]
        self._stopped(held, dt)
        if self.compiled is not None:
            self.compiled.set_state(*self._speeds, None, None, dt)
        zeros = np.zeros(self.planner.n_joints)
        return Tick([zeros[sl].copy() for sl in self.planner.slices], "solver_failed",
                    message, float("nan"), None, [], time.perf_counter() - wall, None,
                    None if self._closure is None else float("nan"))

    def _compiled_tick(self, q_measured: Array, target_pose: Array | Sequence[Array],
                       target_twist: Array | Sequence[Array], dt: float,
                       qd_previous: Array | None, wall: float,
                       context: StepContext | None) -> Tick | None:
        """The tick in C, or ``None`` (redo it in Python)."""
        compiled = self.compiled
        assert compiled is not None
        qd = np.empty(self.planner.n_joints)
        held = _EMPTY if qd_previous is None else qd_previous
        clearance = None
        g, h = _EMPTY, _EMPTY
        if context is not None:
            if self._damper is not None:  # the usual single damper: its rows at once
                g, h, clearance = self._damper.rows_and_clearance(context)
            else:
                record = self.planner.clearance_at(context)
                clearance = None if record is None else record.clearance
                g, h = stacked_rows(compiled.row_terms, context) or (_EMPTY, _EMPTY)
        try:  # float64 arrays go in as they are
            code, error, active, relaxed, slack, fused_clearance, closure = compiled.tick(
                q_measured, target_pose, target_twist, dt, held, qd, g, h)
        except TypeError:
            code, error, active, relaxed, slack, fused_clearance, closure = compiled.tick(*(
                np.ascontiguousarray(v, dtype=float) for v in (q_measured, target_pose,
                                                               target_twist)), float(dt),
                np.ascontiguousarray(held, dtype=float), qd, g, h)
        if code:
            return None
        if compiled.fused:
            clearance = fused_clearance
        self._k += 1
        labels = [self._labels[i] for i in np.flatnonzero(
            np.abs(qd) >= self._vmax * (1 - 1e-9))] if active else []
        status, message = ("relaxed", _relaxed_message(slack)) if relaxed else ("ok", "")
        return Tick([qd[sl] for sl in self.planner.slices], status, message, error,
                    clearance, labels, time.perf_counter() - wall, None,
                    None if self._closure is None else closure)

    def _recall(self) -> None:
        """Take the compiled tick's memory for a tick redone in Python (with the damper's
        rows of the previous tick when the compiled tick computes them)."""
        assert self.compiled is not None
        speed0, speed1, self._predicted, self._previous, self._previous_dt = \
            self.compiled.state()
        self._speeds = (speed0, speed1)
        if self.compiled.fused and self._damper is not None:
            self._damper.remember(self.compiled.collision_memory(), self._k - 1)

    def _collision_context(self, q_measured: Array, dt: float
                           ) -> tuple[StepContext, Kinematics]:
        """The tick's context for the collision terms (their rows need no speeds: a tick
        redone in Python sets them), and the kinematics at ``q``."""
        planner, compiled = self.planner, self.compiled
        assert compiled is not None
        q = np.ascontiguousarray(q_measured, dtype=float)
        kinematics = compiled.kinematics_at(q) if q.shape == (planner.n_joints,) \
            else planner.group.kinematics(q)  # (which names the wrong size)
        tools, screws, bodies = kinematics
        return StepContext(planner.system.robots, q, screws, tools, dt, planner.n_vars,
                           planner.slices, self._k, bodies, planner.group.limits), kinematics

    def _state(self, q_measured: Array, target_pose: Array | Sequence[Array],
               qd_previous: Array | None, kinematics: Kinematics | None = None) -> StepState:
        """The planner's state of this tick, from the memory of the Python tick (with free
        joints: where they are, or where the first target puts them)."""
        q = np.asarray(q_measured, dtype=float)
        speeds = self._speeds if qd_previous is None else (
            np.asarray(qd_previous, dtype=float), self._speeds[1])
        kin = self.planner.group.kinematics(q) if kinematics is None else kinematics
        system = self.planner.system
        if not system.n_free:
            return StepState(self._k, q, np.zeros(0), kin, self._tools(target_pose),
                             predicted=self._predicted, previous=self._previous,
                             speeds=speeds)
        now = self._chain_poses(target_pose)
        if self._free is None:
            self._free = system.initial_free(now)
        desired, poses, ends = system.desired_for(now, self._free)
        return StepState(self._k, q, self._free, kin, desired, poses, ends, self._predicted,
                         self._previous, speeds)

    def _python_tick(self, q_measured: Array, target_pose: Array | Sequence[Array],
                     target_twist: Array | Sequence[Array], dt: float,
                     qd_previous: Array | None, wall: float, state: StepState | None = None,
                     context: StepContext | None = None) -> Tick:
        """The tick by the planner's Python step (from ``state`` and ``context`` when the
        compiled tick built them). Free virtual joints move with the robots (their speeds
        are variables of the step) and are remembered from tick to tick."""
        if state is None:
            state = self._state(q_measured, target_pose, qd_previous)
        system = self.planner.system
        extra: dict[str, Any] = {}
        if system.n_free:
            after = [None if p is None else exp6(dt * v) @ p for p, v in zip(
                self._chain_poses(target_pose), self._chain_twists(target_twist),
                strict=True)]
            nxt, extra["poses"], extra["ends"] = system.desired_for(after, state.free)
            extra["desired_at"] = functools.partial(system.desired_for, after)
        else:
            twists = [np.asarray(target_twist, dtype=float)] * len(state.desired) \
                if self._grasps else [np.asarray(v, dtype=float) for v in target_twist]
            nxt = np.stack([exp6(dt * v) @ d for v, d in zip(twists, state.desired,
                                                             strict=True)])
        record = self.planner.step_to(state, nxt, float(dt), previous_dt=self._previous_dt,
                                      correct=False, context=context, relax=self.relax,
                                      **extra)
        self._remember(record, state.speeds, float(dt))
        tick = self._tick(record, state.kinematics[0], state.desired, wall)
        return tick if self._free is None else tick._replace(free=self._free.copy())

    def _remember(self, record: StepRecord, speeds: tuple[Array | None, Array | None],
                  dt: float) -> None:
        """Carry a Python tick's state to the next tick: its speeds, or, after a tick
        that failed, the zero speeds it answered (the robot was told to stop)."""
        nxt_state = record.next_state
        if nxt_state is not None:
            self._predicted, self._previous = nxt_state.predicted, nxt_state.previous
            self._speeds = nxt_state.speeds
            if self.planner.system.n_free:
                self._free = nxt_state.free
            self._previous_dt, self._k = dt, self._k + 1
        else:
            self._stopped(speeds[0], dt)

    def _stopped(self, held: Array | None, dt: float) -> None:
        """Carry a failed tick of ``dt`` [s] to the next: the zero speeds it answered (the
        robot was told to stop), after the ``held`` ones."""
        self._speeds = (np.zeros(self.planner.n_joints), held)
        self._predicted = self._previous = None
        self._previous_dt, self._k = dt, self._k + 1

    def _chain_poses(self, target_pose: Array | Sequence[Array]) -> list[Array | None]:
        """Per virtual chain, the task pose its target sets (carry: the object's; track:
        its robot's tool), or ``None`` for a chain of constant pose."""
        poses = [np.asarray(target_pose, dtype=float)] if self.planner.system.kind == \
            "carry" else [np.asarray(p, dtype=float) for p in target_pose]
        return [None if i is None else poses[i] for i in self._target_of]

    def _chain_twists(self, target_twist: Array | Sequence[Array]) -> list[Array]:
        """Per virtual chain, the twist its target moves with (zero for a constant one)."""
        carry = self.planner.system.kind == "carry"
        twists = [np.asarray(target_twist, dtype=float)] if carry else \
            [np.asarray(v, dtype=float) for v in target_twist]
        return [np.zeros(6) if i is None else twists[i] for i in self._target_of]

    @property
    def free_joints(self) -> Array | None:
        """The free virtual joints' values (n_free,), ``None`` before the first tick."""
        return None if self._free is None else self._free.copy()

    def _tick(self, record: Any, tools: Array, desired: Array, wall: float) -> Tick:
        x = record.x[: self.planner.n_joints]
        vmax = self.planner.group.limits[2]
        active = [self._labels[i] for i in np.flatnonzero(np.abs(x) >= vmax * (1 - 1e-9))]
        qd = [x[sl].copy() for sl in self.planner.slices]
        clearance = None if record.clearance is None else record.clearance.clearance
        message = record.message if record.status != "relaxed" else \
            _relaxed_message(record.slack)
        return Tick(qd, record.status, message, sample_error(tools, desired), clearance,
                    active, time.perf_counter() - wall, None, self._closure_error(tools))

    def _closure_error(self, tools: Array) -> float | None:
        """:attr:`Tick.closure_error` of the measured tool poses (R×4×4, world)."""
        if self._closure is None:
            return None
        return sample_error(tools[1:], tools[0] @ self._closure)

    def follow(self, trajectory: PoseTrajectory | Sequence[PoseTrajectory], q0: Array,
               dt: float | None = None) -> Followed:
        """Ticks along a trajectory (one per robot for track tasks) at ``dt`` on a perfect
        robot (``q += dt · qd``): the target is the trajectory's pose at each tick and the
        twist that reaches its next pose within the tick, so the run can be compared with
        a plan of the same trajectory.
        """
        trajectories = [trajectory] if isinstance(trajectory, PoseTrajectory) \
            else list(trajectory)
        step = self.problem.dt if dt is None else dt
        first = trajectories[0]
        times = np.append(np.arange(first.start, first.end - 1e-9 * step, step), first.end)
        poses = [tr.poses(times) for tr in trajectories]
        q = np.asarray(q0, dtype=float).copy()
        qs, qds, ticks = [q.copy()], [], []
        for k in range(times.size - 1):
            h = float(times[k + 1] - times[k])
            now = [p[k] for p in poses]
            twist = [log6(p[k + 1] @ inverse(p[k])) / h for p in poses]
            tick = self.step(q, now[0] if self._grasps else now,
                             twist[0] if self._grasps else twist, h)
            x = np.concatenate(tick.qd)
            q = q + h * x
            qs.append(q.copy())
            qds.append(x)
            ticks.append(tick)
        qds.append(np.zeros_like(q))
        return Followed(times, np.asarray(qs), np.asarray(qds), ticks)
