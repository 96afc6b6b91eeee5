"""Trajectory planning: one reusable step, and the plan as a loop over it.

At each sample ``t_k`` the planner evaluates the robots' tool poses and current screws,
forms for every circuit the Kirchhoff–Davies equality (the paper's eq. 14, ``A = N_s``;
built by :class:`kdqp.equality.StepEquality`)::

    σ_r J_i q̇_i + Σ_e B_re C_e θ̇_e  =  σ_r · ε_i / h            (λ rows per circuit)

(``J_i``: robot ``i``'s current screws; ``C_e θ̇_e``: the free joints of virtual chain
``e``; ``h = t_{k+1} − t_k``) and solves it for the secondary speeds, by the paper's
pseudo-inverse (eq. 26) or by the QP of :mod:`kdqp.qp`. The right-hand side is the
prescribed virtual-joint motion (``−N_p q̇_p``) **plus closed-loop feedback**: ``ε_i`` is
the world twist carrying robot ``i``'s tool from where it is to where the task wants it at
``t_{k+1}``. With ``feedback_gain = 1`` the closure error left at a sample is only what a
linear step cannot represent; the second-order (Lie bracket) part of the step's
displacement is predicted from the speeds of the last two steps (linear extrapolation) and
removed too. A step whose next sample still misses the task by more than
``sample_tolerance`` is Newton-corrected (up to :data:`MAX_CORRECTIONS` times; if the
limits forbid it, the step is reported infeasible), and ``corrector_iterations`` corrects
every step. ``feedback_gain = 0`` is the open-loop integration of the paper's eq. 29.

:meth:`Planner.step` takes a :class:`StepState` and returns a :class:`StepRecord` (speeds,
status, residual, times, clearance, and the next state); :meth:`Planner.run` loops over it.
Where it applies (:attr:`Planner.compiled_reason` is ``None``), the step runs compiled in
one C call (:mod:`kdqp.tick`) and the Python step here redoes only the steps that call
cannot solve (and stays the tested reference). With a velocity damper whose pairs the
collision C kernels handle (no cylinders) that call also computes the damper's rows and
the step's clearance record (:meth:`kdqp.tick.CompiledStep.set_collision`; the damper's
memory handed to and from the Python damper for the steps redone in Python); with
cylinders the collision kernels evaluate the rows from Python just before it.
Joint values integrate exactly as ``q_{k+1} = q_k + h q̇_k``: ``q̇_k`` is held over the
step, and the last sample's speed follows the trajectory's exact derivative.
"""

from __future__ import annotations

import functools
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field

import numpy as np

from kdqp.collision.damper import MemorySource, VelocityDamper
from kdqp.config import SolverConfig
from kdqp.constraints import AccelerationLimit, JerkLimit, PositionLimit, VelocityLimit
from kdqp.equality import StepEquality
from kdqp.errors import InfeasibleError, KdqpError, SolverError
from kdqp.interpolation import sample_times
from kdqp.network import pinv_speeds
from kdqp.objectives import JointCentering, Manipulability, SlackPenalty, SpeedNorm
from kdqp.qp.problem import QPBuilder
from kdqp.qp.solve import solve
from kdqp.robot import RobotGroup
from kdqp.se3 import Array, exp6, inverse, log6
from kdqp.system import System, tool_node
from kdqp.terms import (
    ClearanceRecord,
    Constraint,
    Cost,
    Diagnoses,
    Explains,
    Objective,
    StepContext,
    zero_cost,
)
from kdqp.tick import CompiledStep, sole_damper, stacked_rows, unsupported

__all__ = ["MAX_CORRECTIONS", "PlanOutput", "Planner", "ProgressCallback", "StepRecord",
           "StepState", "sample_times"]

ProgressCallback = Callable[[int, int], None]

#: Newton corrections allowed per step when its next sample misses the tolerance.
MAX_CORRECTIONS = 3
#: Kinematics of the robots at one state: tool poses (R×4×4), screws and bodies per robot.
Kinematics = tuple[Array, list[Array], list[Array]]
#: Desired tool poses (R×4×4), body poses and chain ends for given free joint values.
DesiredAt = Callable[[Array], tuple[Array, dict[str, Array], list[Array]]]


@dataclass(slots=True)
class StepState:
    """What one step starts from: the system at sample ``k``.

    Attributes:
        k: Sample index.
        q: Joint values of every robot, concatenated (n_joints,) [rad] or [m].
        free: Free virtual joint values (n_free,).
        kinematics: Tool poses (R×4×4, world), screws ``[ω; v_O]`` (6×n_i, world) and body
            displacements per robot, at ``q``.
        desired: Desired tool poses at sample ``k`` (R×4×4, world).
        poses: World pose of every body of the desired configuration (free joints only).
        ends: Desired chain end poses (free joints only).
        predicted: Speeds predicting the step's second-order term (n_vars,), or ``None``.
        previous: The previous step's speeds (n_vars,), or ``None``.
        speeds: Robot joint speeds of the previous step and of the one before (n_joints,
            each, or ``None``; zeros when the task starts at rest), for the acceleration
            and jerk limits.
    """

    k: int
    q: Array
    free: Array
    kinematics: Kinematics
    desired: Array
    poses: dict[str, Array] = field(default_factory=dict)
    ends: list[Array] = field(default_factory=list)
    predicted: Array | None = None
    previous: Array | None = None
    speeds: tuple[Array | None, Array | None] = (None, None)


@dataclass(slots=True)
class StepRecord:
    """What one step did.

    Attributes:
        k: Sample index the step starts from.
        status: ``ok``, ``relaxed``, ``infeasible`` or ``solver_failed``.
        message: Why it failed (empty when it did not).
        x: Secondary speeds held over the step (n_vars,): robot joints [rad/s] or [m/s],
            then free virtual joints; zeros when it failed.
        residual: Equality residual ``‖A x − b‖∞`` of the solution.
        condition: Condition number of ``N_s N_sᵀ`` (pseudo-inverse only, else 0).
        slack: Task slack over the step (relaxed steps) [m, rad].
        solve_time: Wall time of the QP build and solve (or pseudo-inverse), with the
            ``corrector_iterations`` corrections [s].
        wall_time: Wall time of the whole step [s].
        corrections: Newton corrections made.
        clearance: The collision terms' record at the step's start, if any.
        next_state: The state at sample ``k + 1`` (``None`` when the step failed; a plan
            run hands it on and drops it from the record it keeps).
    """

    k: int
    status: str
    message: str
    x: Array
    residual: float = 0.0
    condition: float = 0.0
    slack: float = 0.0
    solve_time: float = 0.0
    wall_time: float = 0.0
    corrections: int = 0
    clearance: ClearanceRecord | None = None
    next_state: StepState | None = None

    @property
    def solved(self) -> bool:
        """Whether the step reached its next sample (``ok`` or ``relaxed``)."""
        return self.status in ("ok", "relaxed")


@dataclass
class PlanOutput:
    """Raw planner output: arrays over the K returned samples and one record per step.

    Attributes:
        status: ``ok``, ``infeasible`` or ``solver_failed``.
        message: Why the plan stopped early (empty when it did not).
        times: Sample times (K,) [s].
        q: Joint values (K × n_joints).
        qd: Joint speeds held from each sample (K × n_joints).
        failed_step: The failed step, or ``None``.
        tools: Actual tool poses (K × R × 4 × 4, world).
        desired: Desired tool poses (K × R × 4 × 4, world).
        records: One :class:`StepRecord` per step taken.
        final_clearance: The collision record of the last sample of a complete plan.
        plan_time: Wall time of the run [s].
        at_rest: Whether the task starts at rest (the speeds before the first sample are 0).
        ends_at_rest: Whether the returned trajectory ends at rest (a complete plan of a
            task that ends at rest).
    """

    status: str
    message: str
    times: Array
    q: Array
    qd: Array
    failed_step: int | None
    tools: Array
    desired: Array
    records: list[StepRecord]
    final_clearance: ClearanceRecord | None = None
    plan_time: float = 0.0
    at_rest: bool = False
    ends_at_rest: bool = False


@dataclass(slots=True)
class _Solved:
    """A step's resolution: speeds, status, residual, condition, slack."""

    x: Array
    status: str
    residual: float
    condition: float = 0.0
    slack: float = 0.0


class Planner:
    """Resolves a :class:`~kdqp.system.System` along its task.

    Args:
        system: Robots, chains and circuits.
        settings: Solver settings.
        times: Sample times (K,) [s] (:func:`kdqp.interpolation.sample_times`).
        weights: Per robot, joint weights of the speed norm.
        constraints: Extra constraint terms (e.g. collision avoidance).
        objectives: Extra objective terms.
    """

    def __init__(self, system: System, settings: SolverConfig, times: Array,
                 weights: Sequence[Array] | None = None,
                 constraints: Sequence[Constraint] = (),
                 objectives: Sequence[Objective] = ()) -> None:
        self.system = system
        self.settings = settings
        self.times = np.asarray(times, dtype=float)
        self.group = RobotGroup(system.robots)
        self.slices: list[slice] = self.group.slices
        self.n_joints = sum(r.dof for r in system.robots)
        self.n_vars = self.n_joints + system.n_free
        #: The step's Kirchhoff–Davies equality ``A x = b`` (:mod:`kdqp.equality`).
        self.equality = StepEquality(system, self.group)
        self.weights = np.ones(self.n_vars)
        for sl, wi in zip(self.slices, weights or [], strict=False):
            self.weights[sl] = wi
        self.constraints: list[Constraint] = [*self._limits(), *constraints]
        self.objectives = self._objectives(objectives)
        self._builder = QPBuilder(self.objectives, self.constraints)
        # Newton corrections: the speeds nearest the step's previous ones.
        self._reference = _Reference(self.weights, np.zeros(self.n_vars))
        self._correction_builder = QPBuilder([SpeedNorm(self.weights), self._reference],
                                             self.constraints)
        self._explainers = [c for c in self.constraints if isinstance(c, Explains)]
        # The collision term that records each QP step's clearance (the pseudo-inverse asks
        # no term: its clearance is measured after the plan).
        diagnosers = [c for c in self.constraints if isinstance(c, Diagnoses)]
        self._diagnoser: Diagnoses | None = diagnosers[0] if diagnosers and \
            settings.method == "qp" else None
        self._slack = self._slack_columns()
        # Task poses of every chain at every sample, evaluated once (vectorised).
        self._task = [c.trajectory.poses(self.times) if c.trajectory is not None else None
                      for c in system.chains]
        self._has_free = system.n_free > 0
        # Step lengths [s] as floats, the one before each (0 at the start), the last index.
        self._steps: list[float] = np.diff(self.times).tolist()
        self._steps_before = [0.0, *self._steps[:-1]]
        self._last_step = self.times.size - 2
        self._starts_at_rest = self._at_rest(float(self.times[0]))
        self._ends_at_rest = self._at_rest(float(self.times[-1]))
        # The damped pseudo-inverse trades accuracy on purpose and open loop drifts: their
        # samples are not corrected to the tolerance (their error is reported instead).
        #: Whether samples are Newton-corrected to the tolerance.
        self.corrects = settings.feedback_gain > 0.0 and not (
            settings.method == "pinv" and settings.damping > 0.0)
        if not self._has_free:
            self._desired_all = np.ascontiguousarray(self._desired_batch())
        #: Why the compiled step (:mod:`kdqp.tick`) does not run this planner's steps
        #: (``None``: it does, and the Python step redoes only the steps it cannot solve).
        self.compiled_reason = unsupported(settings, system.n_free, self.equality.kernels,
                                           self.constraints, self.objectives, self.n_vars)
        self._compiled = None if self.compiled_reason is not None else CompiledStep(
            self.group, self.equality.layout, settings, self.constraints, self.objectives,
            MAX_CORRECTIONS, corrects=self.corrects, slack_columns=self._slack)
        self._damper, self._lend = self._fuse_collision()

    def _fuse_collision(self) -> tuple[VelocityDamper | None, MemorySource | None]:
        """Let the compiled step compute the velocity damper's rows itself when the
        damper is its one row term and the clearance source, and the C kernels handle
        every pair (:meth:`kdqp.tick.CompiledStep.set_collision`): that damper and the
        compiled step's memory source (:meth:`VelocityDamper.lend`), else ``None``."""
        compiled = self._compiled
        damper = None if compiled is None else sole_damper(compiled.row_terms,
                                                            self._diagnoser)
        if compiled is None or damper is None or not compiled.set_collision(damper,
                                                                            self.slices):
            return None, None
        return damper, compiled.lent_memory

    def _limits(self) -> list[Constraint]:
        """Speed and position limits, and acceleration and jerk limits where joints have
        them."""
        robots = self.system.robots
        accel = np.concatenate([r.max_acceleration for r in robots])
        jerk = np.concatenate([r.max_jerk for r in robots])
        has_accel = bool(np.isfinite(accel).any())
        limits: list[Constraint] = [VelocityLimit(), PositionLimit(
            self.settings.position_limit_gain, accel if has_accel else None)]
        if has_accel:
            limits.append(AccelerationLimit(accel))
        if np.isfinite(jerk).any():
            limits.append(JerkLimit(jerk))
        return limits

    def _objectives(self, extra: Sequence[Objective]) -> list[Objective]:
        s = self.settings
        objs: list[Objective] = [SpeedNorm(self.weights)]
        if s.joint_centering_weight > 0.0:
            objs.append(JointCentering(s.joint_centering_weight))
        if s.manipulability_weight > 0.0:
            objs.append(Manipulability(s.manipulability_weight))
        return objs + list(extra)

    # -- desired poses -----------------------------------------------------------------
    def _desired_batch(self) -> Array:
        """Desired tool poses at every sample (no free joints): K×R×4×4."""
        ends: list[Array] = []
        for task, chain in zip(self._task, self.system.chains, strict=True):
            pose = task if task is not None else chain.constant
            assert pose is not None
            ends.append(pose)
        poses = self.system.node_poses(ends)  # broadcasts over the sample axis
        k = self.times.size
        return np.stack([np.broadcast_to(poses[tool_node(r.name)], (k, 4, 4))
                         for r in self.system.robots], axis=1)

    def desired_tools(self, k: int, free: Array) -> tuple[Array, dict[str, Array],
                                                          list[Array]]:
        """Desired tool poses at sample ``k`` (R×4×4), the body poses and the chain ends."""
        if not self._has_free:
            return self._desired_all[k], {}, []
        return self.system.desired_for([None if task is None else task[k]
                                        for task in self._task], free)

    def initial_state(self, q0: Array) -> StepState:
        """The state at the first sample from joint values ``q0`` (n_joints,)."""
        q = np.array(q0, dtype=float)
        free = self.system.initial_free()
        desired, poses, ends = self.desired_tools(0, free)
        rest = np.zeros(self.n_joints) if self.starts_at_rest() else None
        return StepState(0, q, free, self.group.kinematics(q), desired, poses, ends,
                         speeds=(rest, rest))

    def starts_at_rest(self) -> bool:
        """Whether every task trajectory starts at rest (e.g. a ``clamped`` boundary)."""
        return self._starts_at_rest

    def _at_rest(self, t: float) -> bool:
        return all(c.trajectory is None or
                   float(np.abs(c.trajectory.twists(t)).max()) <= 1e-12
                   for c in self.system.chains)

    # -- resolution ----------------------------------------------------------------------
    def _slack_columns(self) -> Array:
        """Slack columns: a twist deviation of every task chain, per circuit row."""
        lam = self.system.lam
        task_chains = [i for i, c in enumerate(self.system.chains) if c.is_task]
        cols = np.zeros((lam * len(self.system.circuits), lam * len(task_chains)))
        for r, circ in enumerate(self.system.circuits):
            for ci, s in circ.chains:
                if ci in task_chains:
                    j = task_chains.index(ci)
                    cols[r * lam:(r + 1) * lam, j * lam:(j + 1) * lam] = s * np.eye(lam)
        return cols

    def _pinv(self, a: Array, b: Array, step: int) -> _Solved:
        """The paper's eq. 26 (damped when ``solver.damping`` > 0)."""
        try:
            x, cond = pinv_speeds(a, b, self.settings.damping)
        except np.linalg.LinAlgError:
            raise SolverError(f"N_s is singular at step {step}; set solver.damping",
                              backend="pinv", status="singular", step=step) from None
        residual = float(np.abs(a @ x - b).max())
        if not np.isfinite(residual):
            raise SolverError(f"the pseudo-inverse gave non-finite speeds at step {step}",
                              backend="pinv", status="non_finite", step=step)
        return _Solved(x, "ok", residual, cond)

    def resolve(self, context: StepContext, a: Array, b: Array, step: int,
                reference: Array | None = None, relax: bool | None = None) -> _Solved:
        """Solve one step's equality ``a x = b`` under the terms.

        Args:
            relax: Re-solve an infeasible step with the task relaxed (default:
                ``solver.relax``).

        Raises:
            InfeasibleError, SolverError: from the QP (only for method ``qp``).
        """
        s = self.settings
        if s.method == "pinv":
            return self._pinv(a, b, step)
        if reference is None:
            builder = self._builder
        else:
            builder = self._correction_builder
            self._reference.reference = reference
        qp = builder.build(context, a, b)
        try:
            sol = solve(qp, s.backend, tolerance=s.equality_tolerance, step=step)
        except InfeasibleError:
            if not (s.relax if relax is None else relax):
                raise
            return self._relaxed(context, builder, a, b, step)
        return _Solved(sol.x, "ok", sol.equality_residual)

    def _relaxed(self, context: StepContext, builder: QPBuilder, a: Array, b: Array,
                 step: int) -> _Solved:
        """The step with a weighted task slack (``solver.relax``)."""
        s, n, m = self.settings, self.n_vars, self._slack.shape[1]
        wide = context.widened(n + m)
        objectives = [*builder.objectives, SlackPenalty(s.slack_weight, m, n)]
        qp = QPBuilder(objectives, self.constraints).build(wide, np.hstack([a, self._slack]), b)
        sol = solve(qp, s.backend, tolerance=s.equality_tolerance, step=step)
        slack = float(np.linalg.norm(sol.x[n:])) * context.dt
        return _Solved(sol.x[:n], "relaxed", sol.equality_residual, 0.0, slack)

    # -- one step ----------------------------------------------------------------------
    def step(self, state: StepState) -> StepRecord:
        """Resolve the step from sample ``state.k`` to ``state.k + 1`` of the task.

        Returns:
            The step's record; ``next_state`` is the state at ``k + 1`` unless it failed.
            An infeasible or failed step has zero speeds and a message (never raises for
            an infeasible step).
        """
        k = state.k
        poses: dict[str, Array] | None = None
        ends: list[Array] | None = None
        if self._has_free:
            nxt, poses, ends = self.desired_tools(k + 1, state.free)
        else:  # tabulated targets
            nxt = self._desired_all[k + 1]
        return self.step_to(state, nxt, self._steps[k], previous_dt=self._steps_before[k],
                            stops=k == self._last_step and self._ends_at_rest,
                            poses=poses, ends=ends)

    def step_to(self, state: StepState, nxt: Array, h: float, *, previous_dt: float = 0.0,
                stops: bool = False, poses: dict[str, Array] | None = None,
                ends: list[Array] | None = None, correct: bool = True,
                context: StepContext | None = None,
                desired_at: DesiredAt | None = None, relax: bool | None = None
                ) -> StepRecord:
        """Resolve one step of ``h`` [s] that brings every tool to ``nxt`` (R×4×4, world):
        the step of :meth:`step`, with the target given (the online controller's tick).

        Args:
            state: Where the step starts.
            nxt: Desired tool poses at the step's end.
            h: Step length [s].
            previous_dt: Length of the previous step [s] (0: from rest).
            stops: Whether the motion must end at rest after this step.
            poses, ends: Body poses and chain ends of ``nxt`` (free joints only).
            correct: Newton-correct the step while it misses ``nxt`` by more than the
                sample tolerance (a plan does; a controller's tick leaves the rest to
                the next tick's feedback).
            context: The step's context (:meth:`context_of`) when the caller built it
                already (its collision rows are evaluated once per context, and the
                damper remembers them; the compiled step is given them); default: built
                here where the rows are evaluated in Python (the compiled step computes
                them itself where it can, without a context).
            desired_at: With free joints, the desired tool poses, body poses and chain
                ends at the step's end for given free joint values (the controller's
                target); default: the task's next sample (:meth:`desired_tools`).
            relax: Re-solve an infeasible step with the task relaxed (the closure kept
                exact; status ``relaxed``); default: ``solver.relax``.
        """
        wall = time.perf_counter()
        k, s = state.k, self.settings
        targets = nxt if s.feedback_gain == 1.0 else self._partial_targets(nxt, state)
        clearance: ClearanceRecord | None = None
        if context is not None:
            clearance = self.clearance_at(context)
        if self._compiled is not None:
            # The rows in Python, evaluated once for both paths, unless the compiled step
            # computes them itself (the context is not given).
            if self._compiled.row_terms and context is None and self._damper is None:
                context, clearance = self._context(state, h, previous_dt, stops)
            record = self._compiled_step(state, targets, nxt, h, previous_dt, stops, correct,
                                         context, clearance)
            if record is not None:
                record.wall_time = time.perf_counter() - wall
                return record
        if context is None:
            context, clearance = self._context(state, h, previous_dt, stops)
        tic = time.perf_counter()
        try:
            solved = self._solve_first(context, state, targets, h, poses or {}, ends or [],
                                       relax)
        except _InfeasibleStepError as exc:
            return self._failed(state, "infeasible", self._explain(exc, context),
                                tic, wall, clearance)
        except KdqpError as exc:  # a solver failure, or a constraint term's (e.g. fcl)
            return self._failed(state, "solver_failed", str(exc), tic, wall, clearance)
        x, q_next, free_next = solved.x, state.q + h * solved.x[: self.n_joints], \
            state.free + h * solved.x[self.n_joints:]
        ends_at = desired_at if desired_at is not None else \
            functools.partial(self.desired_tools, state.k + 1)
        for _ in range(s.corrector_iterations):
            x, q_next, free_next = self._correct(context, x, state, h,
                                                 None if self._has_free else nxt, ends_at)
        record = StepRecord(k, solved.status, "", x, solved.residual, solved.condition,
                            solved.slack, time.perf_counter() - tic, 0.0, 0, clearance)
        self._finish(record, context, state, h, q_next, free_next, nxt, correct, ends_at)
        record.wall_time = time.perf_counter() - wall
        return record

    def context_of(self, state: StepState, h: float, previous_dt: float = 0.0,
                   stops: bool = False) -> StepContext:
        """The context of a step of ``h`` [s] from ``state`` (the terms' view of it)."""
        tools, screws, bodies = state.kinematics
        return StepContext(self.system.robots, state.q, screws, tools, h, self.n_vars,
                           self.slices, state.k, bodies, self.group.limits, *state.speeds,
                           previous_dt, stops)

    @property
    def slack_columns(self) -> Array:
        """The task slacks' columns beside the equality of a relaxed step (λc × m)."""
        return self._slack

    @property
    def clearance_source(self) -> Diagnoses | None:
        """The collision term whose record each QP step keeps (``None``: none)."""
        return self._diagnoser

    def clearance_at(self, context: StepContext) -> ClearanceRecord | None:
        """The collision record of a step's context (``None`` without collision terms or
        for the pseudo-inverse)."""
        return None if self._diagnoser is None else self._diagnoser.diagnose(context)

    def _context(self, state: StepState, h: float, previous_dt: float, stops: bool
                 ) -> tuple[StepContext, ClearanceRecord | None]:
        """The step's context and the collision record at its start."""
        context = self.context_of(state, h, previous_dt, stops)
        return context, self.clearance_at(context)

    def _compiled_step(self, state: StepState, targets: Array, nxt: Array, h: float,
                       previous_dt: float, stops: bool, correct: bool,
                       context: StepContext | None, clearance: ClearanceRecord | None
                       ) -> StepRecord | None:
        """The step by :class:`kdqp.tick.CompiledStep`, or ``None`` (redo it in Python).

        Without a ``context`` and with :attr:`_damper` set, the compiled step computes the
        damper's rows and the clearance record itself, from the damper's memory in C:
        the Python damper's is handed to it first unless the newest is there already, and
        after a solved step the damper is lent the compiled step's (it takes it back when
        it evaluates next, e.g. in a step redone in Python)."""
        compiled = self._compiled
        assert compiled is not None
        damper, lend = self._damper, self._lend
        index = None
        if context is not None:
            rows = stacked_rows(compiled.row_terms, context)
        else:
            rows = None
            if damper is not None and lend is not None:
                index = state.k
                if not damper.lent_to(lend):
                    compiled.set_collision_memory(damper.memory(index - 1), index - 1)
        reference = compiled.reference
        linear = None if reference is None else reference.linear(state.k, state.q, h)
        done = compiled.step(state.q, targets, nxt, h, previous_dt=previous_dt, stops=stops,
                             correct=correct, previous=state.speeds[0],
                             earlier=state.speeds[1], predicted=state.predicted, rows=rows,
                             linear=linear, index=index)
        if done is None:
            return None
        if damper is not None and index is not None:
            damper.lend(lend)  # the C memory is of this step now
            names = damper.model.names
            clearance = ClearanceRecord(done.clearance, None if done.closest < 0 else
                                        names[done.closest], done.rows, done.held)
        if done.kinematics is None:
            return None
        x = done.x
        record = StepRecord(state.k, "relaxed" if done.relaxed else "ok", "", x,
                            done.residual, done.condition, done.slack,
                            solve_time=done.solve_time, corrections=done.corrections,
                            clearance=clearance)
        record.next_state = StepState(state.k + 1, done.q_next, state.free, done.kinematics,
                                      nxt, {}, [],
                                      _prediction(x, done.corrections, state.previous), x,
                                      (x, state.speeds[0]))
        return record

    def _solve_first(self, context: StepContext, state: StepState, targets: Array,
                     h: float, poses: dict[str, Array], ends: list[Array],
                     relax: bool | None = None) -> _Solved:
        """The step's solution; the first step predicts its second-order term from itself."""
        predicted = state.predicted if self.settings.second_order else None
        tools, screws, _ = state.kinematics
        a, b = self.equality(screws, tools, targets, h, state.free, poses, ends, predicted)
        try:
            solved = self.resolve(context, a, b, state.k, relax=relax)
            if state.predicted is None and self.settings.second_order:
                a, b = self.equality(screws, tools, targets, h, state.free, poses, ends,
                                     solved.x)
                solved = self.resolve(context, a, b, state.k, relax=relax)
        except InfeasibleError as exc:
            raise _InfeasibleStepError(str(exc), a, b) from exc
        return solved

    def _finish(self, record: StepRecord, context: StepContext, state: StepState, h: float,
                q_next: Array, free_next: Array, nxt: Array, correct: bool,
                ends_at: DesiredAt) -> None:
        """Newton-correct the step while its next sample misses the task, then set the
        record's speeds and next state (or mark it infeasible)."""
        s = self.settings
        x = record.x
        kin = self.group.kinematics(q_next)
        desired, poses, ends = (nxt, {}, []) if not self._has_free else ends_at(free_next)
        targets = None if self._has_free else nxt
        gap = self.equality._kernels.pose_gap
        error = gap(kin[0], desired)
        while (correct and error > s.sample_tolerance and self.corrects
               and record.status == "ok"
               and record.corrections < MAX_CORRECTIONS):
            x, q_next, free_next = self._correct(context, x, state, h, targets, ends_at)
            if self._has_free:
                desired, poses, ends = ends_at(free_next)
            kin = self.group.kinematics(q_next)
            record.corrections += 1
            error = gap(kin[0], desired)
        if correct and record.corrections and error > 10.0 * s.sample_tolerance:
            # The limits do not let this step follow the task.
            record.status, record.x = "infeasible", np.zeros_like(x)
            record.message = (f"step {state.k}: the task cannot be followed within the limits "
                              f"(error {error:.3g} left after Newton corrections)")
            return
        record.x = x
        predicted = _prediction(x, record.corrections, state.previous)
        record.next_state = StepState(state.k + 1, q_next, free_next, kin, desired, poses,
                                      ends, predicted, x,
                                      (x[: self.n_joints], state.speeds[0]))

    def _failed(self, state: StepState, status: str, message: str, tic: float, wall: float,
                clearance: ClearanceRecord | None) -> StepRecord:
        now = time.perf_counter()
        return StepRecord(state.k, status, message, np.zeros(self.n_vars), solve_time=now - tic,
                          wall_time=now - wall, clearance=clearance)

    def _partial_targets(self, nxt: Array, state: StepState) -> Array:
        """``exp(target) = D_{k+1} D_k⁻¹ exp(α ε_k)``: a share α of the error fed back."""
        alpha = self.settings.feedback_gain
        return np.stack([n_ @ inverse(d) @ _exp_partial(d @ inverse(t), alpha) @ t
                         for n_, d, t in zip(nxt, state.desired, state.kinematics[0],
                                             strict=True)])

    def _explain(self, failure: _InfeasibleStepError, context: StepContext) -> str:
        """Name the binding constraint family and member of an infeasible step: the first
        family without which the step is feasible names the member that solution breaks."""
        s = self.settings
        for con in self.constraints:
            others = [c for c in self.constraints if c is not con]
            qp = QPBuilder(self.objectives, others).build(context, failure.a, failure.b)
            try:
                x = solve(qp, s.backend, tolerance=s.equality_tolerance, step=context.step).x
            except KdqpError:
                continue
            note = con.explain(context, x) if isinstance(con, Explains) else None
            return f"{failure}; binding: {note or _family(con)}"
        notes = [note for con in self._explainers if (note := con.explain(context, None))]
        families = ", ".join(_family(c) for c in self.constraints)
        return "; ".join([str(failure), f"binding: no one family alone ({families})", *notes])

    def _correct(self, context: StepContext, x: Array, state: StepState, h: float,
                 targets: Array | None, ends_at: DesiredAt) -> tuple[Array, Array, Array]:
        """One Newton correction of the step: re-solve its speeds at the new linearisation."""
        q_next = state.q + h * x[: self.n_joints]
        free_next = state.free + h * x[self.n_joints:]
        if targets is None:
            targets, poses, ends = ends_at(free_next)
        else:
            poses, ends = {}, []
        tools, screws, _ = self.group.kinematics(q_next)
        a, b = self.equality(screws, tools, targets, h, free_next, poses, ends, None)
        # A (x' − x) h = ε  →  A x' = A x + ε/h
        b = a @ x + b
        try:
            x_new = self.resolve(context, a, b, state.k, reference=x).x
        except KdqpError:
            return x, q_next, free_next
        return (x_new, state.q + h * x_new[: self.n_joints],
                state.free + h * x_new[self.n_joints:])

    # -- the plan ----------------------------------------------------------------------
    def run(self, q0: Array, progress: ProgressCallback | None = None) -> PlanOutput:
        """Plan from ``q0`` (n_joints,) along the whole task.

        Returns:
            The raw output; on an infeasible or failed step, the partial trajectory up to
            and including that step's sample (held at rest).
        """
        start_clock = time.perf_counter()
        k_total = self.times.size
        trace = _Trace(k_total, self.n_joints, len(self.system.robots))
        state = self.initial_state(q0)
        records: list[StepRecord] = []
        failed: StepRecord | None = None
        q_trace, tools_trace, desired_trace = trace.q, trace.tools, trace.desired
        for k in range(k_total - 1):
            q_trace[k], tools_trace[k], desired_trace[k] = (state.q, state.kinematics[0],
                                                            state.desired)
            record = self.step(state)
            records.append(record)
            trace.qd[k] = record.x[: self.n_joints]
            if record.next_state is None:
                failed = record
                break
            # The plan keeps the records, not every state (their kinematics) they lead to.
            state, record.next_state = record.next_state, None
            if progress is not None and k % 25 == 0:
                progress(k + 1, k_total)
        final: ClearanceRecord | None = None
        if failed is None:
            trace.keep(state)
            trace.qd[-1], final = self._final_speeds(state)
        count = k_total if failed is None else failed.k + 1
        if progress is not None:
            progress(count, k_total)
        status, message = ("ok", "") if failed is None else (failed.status, failed.message)
        return PlanOutput(status, message, self.times[:count], trace.q[:count],
                          trace.qd[:count], None if failed is None else failed.k,
                          trace.tools[:count], trace.desired[:count], records, final,
                          time.perf_counter() - start_clock, self.starts_at_rest(),
                          failed is None and self._ends_at_rest)

    def _final_twists(self, state: StepState) -> list[Array]:
        """World twist of every robot's desired tool at the last sample (exact derivative)."""
        sysm, t_end = self.system, self.times[-1]
        if self._has_free:
            delta = 1e-6
            back = [c.chain.end_pose(c.task_pose(t_end - delta),
                                     state.free[c.free_offset: c.free_offset + c.chain.n_free])
                    for c in sysm.chains]
            before = sysm.node_poses(back)
            return [log6(d @ inverse(before[tool_node(r.name)])) / delta
                    for d, r in zip(state.desired, sysm.robots, strict=True)]
        twists = []
        for i, _ in enumerate(sysm.robots):
            circ = next(c for c in sysm.circuits if c.robot == i)
            tw = np.zeros(6)
            for ci, _s in circ.chains:
                ch = sysm.chains[ci]
                if ch.trajectory is not None:
                    tw = ch.trajectory.twists(t_end)[0]
            twists.append(tw)
        return twists

    def _final_speeds(self, state: StepState) -> tuple[Array, ClearanceRecord | None]:
        """Speeds at the last sample, from the trajectory's exact derivative, and the
        collision record there."""
        h = float(self.times[-1] - self.times[-2])
        tools, screws, bodies = state.kinematics
        targets = np.stack([exp6(tw * h) @ d for tw, d in
                            zip(self._final_twists(state), state.desired, strict=True)])
        a, b = self.equality(screws, tools, targets, h, state.free, state.poses, state.ends,
                             None)
        context = StepContext(self.system.robots, state.q, screws, tools, h, self.n_vars,
                              self.slices, state.k, bodies, self.group.limits)
        clearance = None if self._diagnoser is None else self._diagnoser.diagnose(context)
        try:
            x = self.resolve(context, a, b, state.k).x
        except KdqpError:
            return np.zeros(self.n_joints), clearance
        return x[: self.n_joints], clearance


def _prediction(x: Array, corrections: int, previous: Array | None) -> Array:
    """The speeds predicting the next step's second-order term: linear extrapolation of
    the last two steps, or the step itself after Newton corrections or at the start."""
    return x if corrections or previous is None else 2.0 * x - previous


def _family(term: Constraint) -> str:
    """A constraint family's name for messages: ``VelocityLimit`` → ``velocity limit``."""
    name = type(term).__name__
    return "".join(f" {c.lower()}" if c.isupper() else c for c in name).strip()


class _InfeasibleStepError(KdqpError):
    """An infeasible step, with the equality ``a x = b`` it could not meet."""

    def __init__(self, message: str, a: Array, b: Array) -> None:
        super().__init__(message)
        self.a, self.b = a, b


class _Trace:
    """Preallocated per-sample arrays of a run."""

    def __init__(self, k_total: int, n_joints: int, n_robots: int) -> None:
        self.q = np.zeros((k_total, n_joints))
        self.qd = np.zeros((k_total, n_joints))
        self.tools = np.zeros((k_total, n_robots, 4, 4))
        self.desired = np.zeros((k_total, n_robots, 4, 4))

    def keep(self, state: StepState) -> None:
        """Store the state of sample ``state.k``."""
        self.q[state.k] = state.q
        self.tools[state.k] = state.kinematics[0]
        self.desired[state.k] = state.desired


def _exp_partial(pose: Array, alpha: float) -> Array:
    """``exp(α log(pose))``: a share of a rigid displacement."""
    return exp6(alpha * log6(pose))


class _Reference(Objective):
    """Linear part ``−W x_ref`` so that the speed norm becomes ``½‖x − x_ref‖²_W``."""

    def __init__(self, weights: Array, reference: Array) -> None:
        self.weights = weights
        self.reference = reference

    def cost(self, context: StepContext) -> Cost:
        """``P = 0``, ``c = −W x_ref`` on the covered variables."""
        p, c = zero_cost(context.n_vars)
        n = self.weights.size
        c[:n] -= self.weights * self.reference[:n]
        return Cost(p, c)

