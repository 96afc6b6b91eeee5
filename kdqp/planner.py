"""Trajectory planning: step the system, resolve each step, integrate, correct drift.

At each sample ``t_k`` the planner evaluates the robots' tool poses and current screws,
forms for every circuit the Kirchhoff–Davies equality (the paper's eq. 14; built by
:class:`kdqp.equality.StepEquality`)::

    σ_r J_i q̇_i + Σ_e B_re C_e θ̇_e  =  σ_r · ε_i / h            (λ rows per circuit)

(``J_i``: robot ``i``'s current screws; ``C_e θ̇_e``: the free joints of virtual chain
``e``; ``h = t_{k+1} − t_k``) and solves it for the secondary speeds, by the paper's
pseudo-inverse (eq. 26) or by the QP of :mod:`kdqp.qp`. The right-hand side is the
prescribed virtual-joint motion (``−N_p q̇_p``) **plus closed-loop feedback**: ``ε_i`` is
the world twist carrying robot ``i``'s tool from where it is to where the task wants it at
``t_{k+1}``. With ``feedback_gain = 1`` the closure error left at a sample is only what a
linear step cannot represent; the second-order (Lie bracket) part of the step's
displacement, ``½ Σ_{a<b} [$_a Δ_a, $_b Δ_b]``, is predicted from the speeds of the last
two steps (linear extrapolation) and removed too. A sample whose error still exceeds
``sample_tolerance`` has its step Newton-corrected (up to :data:`MAX_CORRECTIONS` times;
if the limits forbid it, that step is reported infeasible), and ``corrector_iterations``
corrects every step. ``feedback_gain = 0`` is the open-loop integration of the paper's
eq. 29.

The QP of each step is assembled by a :class:`~kdqp.qp.problem.QPBuilder` from the speed
norm, the joint limits and the extra terms (collision avoidance), and solved by
:func:`kdqp.qp.solve.solve`.

Joint values integrate exactly as ``q_{k+1} = q_k + h q̇_k``: ``q̇_k`` is held over the
step, and the last sample's speed follows the trajectory's exact derivative.
"""

from __future__ import annotations

import math
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field

import numpy as np

from kdqp.constraints import Constraint, PositionLimit, VelocityLimit
from kdqp.equality import StepEquality, sample_error
from kdqp.errors import InfeasibleError, KdqpError, SolverError
from kdqp.network import pinv_speeds
from kdqp.objectives import JointCentering, Manipulability, Objective, SlackPenalty, SpeedNorm
from kdqp.qp.problem import QPBuilder, StepContext, build_qp
from kdqp.qp.solve import solve
from kdqp.robot import RobotGroup
from kdqp.schemas import SolverSettings
from kdqp.se3 import Array, exp6, inverse, log6
from kdqp.system import System, tool_node

ProgressCallback = Callable[[int, int], None]


def sample_times(start: float, end: float, dt: float) -> Array:
    """Sample times from ``start`` to ``end`` every ``dt``, ending exactly at ``end``."""
    count = math.floor((end - start) / dt + 1e-9) + 1
    times = start + dt * np.arange(count)
    if end - times[-1] > 1e-9 * dt:
        times = np.append(times, end)
    else:
        times[-1] = end
    return np.asarray(times, dtype=float)


#: Newton corrections allowed per sample when its error exceeds the tolerance.
MAX_CORRECTIONS = 3


@dataclass
class PlanOutput:
    """Raw planner output, before it becomes a :class:`~kdqp.schemas.PlanResult`."""

    status: str
    message: str
    times: Array
    q: Array  # K×n_joints
    qd: Array  # K×n_joints
    failed_step: int | None
    tools: Array  # K×R×4×4 actual tool poses
    desired: Array  # K×R×4×4 desired tool poses
    step_status: list[str] = field(default_factory=list)
    step_time: list[float] = field(default_factory=list)
    max_residual: float = 0.0
    max_condition: float = 0.0
    max_slack: float = 0.0
    solve_time: float = 0.0
    extra: dict[str, object] = field(default_factory=dict)


class Planner:
    """Resolves a :class:`~kdqp.system.System` along its task.

    Args:
        system: Robots, chains and circuits.
        settings: Solver settings of the request.
        dt: Step [s].
        weights: Per robot, joint weights of the speed norm.
        constraints: Extra constraint terms (e.g. collision avoidance).
        objectives: Extra objective terms.
    """

    def __init__(self, system: System, settings: SolverSettings, dt: float,
                 weights: Sequence[Array] | None = None,
                 constraints: Sequence[Constraint] = (),
                 objectives: Sequence[Objective] = ()) -> None:
        self.system = system
        self.settings = settings
        self.dt = dt
        robots = system.robots
        self.group = RobotGroup(robots)
        self.slices: list[slice] = self.group.slices
        start = sum(r.dof for r in robots)
        self.n_joints = start
        self.n_vars = start + system.n_free
        self.lam = system.lam
        #: The step's Kirchhoff–Davies equality ``A x = b`` (:mod:`kdqp.equality`).
        self.equality = StepEquality(system, self.group)
        w = np.ones(self.n_vars)
        if weights is not None:
            for sl, wi in zip(self.slices, weights, strict=True):
                w[sl] = wi
        self.weights = w
        self.constraints: list[Constraint] = [
            VelocityLimit(), PositionLimit(settings.position_limit_gain), *constraints]
        objs: list[Objective] = [SpeedNorm(w)]
        if settings.joint_centering_weight > 0.0:
            objs.append(JointCentering(settings.joint_centering_weight))
        if settings.manipulability_weight > 0.0:
            objs.append(Manipulability(settings.manipulability_weight))
        self.objectives = objs + list(objectives)
        self._builder = QPBuilder(self.objectives, self.constraints)
        # Newton corrections: the speeds nearest the step's previous ones.
        self._reference = _Reference(w, np.zeros(self.n_vars))
        self._correction_builder = QPBuilder([SpeedNorm(w), self._reference], self.constraints)
        self.times = sample_times(system.start, system.end, dt)
        # Task poses of every chain at every sample, evaluated once (vectorised).
        self._task = [c.trajectory.poses(self.times) if c.trajectory is not None else None
                      for c in system.chains]
        self._has_free = system.n_free > 0
        if not self._has_free:
            self._desired_all = np.ascontiguousarray(self._desired_batch())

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

    def _ends(self, k: int, free: Array) -> list[Array]:
        out = []
        for c, task in zip(self.system.chains, self._task, strict=True):
            pose = task[k] if task is not None else c.constant
            assert pose is not None
            f = free[c.free_offset: c.free_offset + c.chain.n_free]
            out.append(c.chain.end_pose(pose, f))
        return out

    def desired_tools(self, k: int, free: Array) -> tuple[Array, dict[str, Array],
                                                          list[Array]]:
        """Desired tool poses at sample ``k`` (R×4×4), the body poses and the chain ends."""
        if not self._has_free:
            return self._desired_all[k], {}, []
        ends = self._ends(k, free)
        poses = self.system.node_poses(ends)
        return np.stack([poses[tool_node(r.name)] for r in self.system.robots]), poses, ends

    # -- one step ----------------------------------------------------------------------
    def _slack_columns(self) -> Array:
        """Slack columns: a twist deviation of every task chain, per circuit row."""
        lam = self.lam
        task_chains = [i for i, c in enumerate(self.system.chains) if c.is_task]
        cols = np.zeros((lam * len(self.system.circuits), lam * len(task_chains)))
        for r, circ in enumerate(self.system.circuits):
            for ci, s in circ.chains:
                if ci in task_chains:
                    j = task_chains.index(ci)
                    cols[r * lam:(r + 1) * lam, j * lam:(j + 1) * lam] = s * np.eye(lam)
        return cols

    def resolve(self, context: StepContext, a: Array, b: Array, step: int,
                reference: Array | None = None) -> tuple[Array, str, float, float]:
        """Solve one step: ``(x, status, equality residual, condition number)``.

        Raises:
            InfeasibleError, SolverError: from the QP (only for method ``qp``).
        """
        s = self.settings
        if s.method == "pinv":
            try:
                x, cond = pinv_speeds(a, b, s.damping)
            except np.linalg.LinAlgError:
                raise SolverError(f"N_s is singular at step {step}; set solver.damping",
                                  backend="pinv", status="singular", step=step) from None
            residual = float(np.abs(a @ x - b).max())
            if not np.isfinite(residual):
                raise SolverError(f"the pseudo-inverse gave non-finite speeds at step {step}",
                                  backend="pinv", status="non_finite", step=step)
            return x, "ok", residual, cond
        if reference is None:
            builder = self._builder
        else:
            builder = self._correction_builder
            self._reference.reference = reference
        qp = builder.build(context, a, b)
        try:
            sol = solve(qp, s.backend, tolerance=s.equality_tolerance, step=step)
            return sol.x, "ok", sol.equality_residual, 0.0
        except InfeasibleError:
            if not s.relax:
                raise
        slack = self._slack_columns()
        m = slack.shape[1]
        n = self.n_vars
        wide = StepContext(context.robots, context.q, context.screws, context.tools,
                           context.dt, n + m, context.robot_slices, step, context.bodies,
                           context.limits)
        qp = build_qp(wide, [*builder.objectives, SlackPenalty(s.slack_weight, m, n)],
                      self.constraints, np.hstack([a, slack]), b)
        sol = solve(qp, s.backend, tolerance=s.equality_tolerance, step=step)
        self._last_slack = float(np.linalg.norm(sol.x[n:]))
        return sol.x[:n], "relaxed", sol.equality_residual, 0.0

    # -- the plan ----------------------------------------------------------------------
    def run(self, q0: Array, progress: ProgressCallback | None = None) -> PlanOutput:
        """Plan from ``q0`` (n_joints,) along the whole task.

        Returns:
            The raw output; on an infeasible or failed step, the partial trajectory up to
            and including that step's sample (held at rest).
        """
        sysm, s = self.system, self.settings
        times = self.times
        k_total = times.size
        n_r = len(sysm.robots)
        q_hist = np.zeros((k_total, self.n_joints))
        qd_hist = np.zeros((k_total, self.n_joints))
        tools_hist = np.zeros((k_total, n_r, 4, 4))
        desired_hist = np.zeros((k_total, n_r, 4, 4))
        status_hist: list[str] = []
        time_hist: list[float] = []
        q = np.array(q0, dtype=float)
        free = sysm.initial_free()
        predicted: Array | None = None
        previous: Array | None = None
        max_res = max_cond = max_slack = 0.0
        alpha = s.feedback_gain
        failed: int | None = None
        status, message = "ok", ""
        start_clock = time.perf_counter()
        desired, poses, ends = self.desired_tools(0, free)
        k = 0
        step_wall: list[float] = []
        last: tuple[StepContext, Array, Array, Array, float, Array | None] | None = None
        tolerance = s.sample_tolerance
        total_corrections = 0
        for k in range(k_total):
            wall = time.perf_counter()
            tools, screws, bodies = self.group.kinematics(q)
            corrections = 0
            while (last is not None and alpha > 0.0 and status_hist[-1] == "ok"
                   and corrections < MAX_CORRECTIONS
                   and sample_error(tools, desired) > tolerance):
                # The linear step left more than the tolerance: Newton-correct it.
                context, x, q_prev, free_prev, h, targets = last
                x, q, free = self._correct(context, x, q_prev, free_prev, h, k - 1, targets)
                qd_hist[k - 1] = x[: self.n_joints]
                previous = predicted = x
                if self._has_free:
                    desired, poses, ends = self.desired_tools(k, free)
                tools, screws, bodies = self.group.kinematics(q)
                corrections += 1
            total_corrections += corrections
            if corrections and sample_error(tools, desired) > 10.0 * tolerance:
                # The limits do not let step k − 1 follow the task: it is the failed one.
                k -= 1
                failed, status = k, "infeasible"
                message = (f"step {k}: the task cannot be followed within the limits (error "
                           f"{sample_error(tools, desired):.3g} left after Newton corrections)")
                status_hist[-1] = "infeasible"
                qd_hist[k] = 0.0
                break
            q_hist[k] = q
            tools_hist[k] = tools
            desired_hist[k] = desired
            if k == k_total - 1:
                break
            h = float(times[k + 1] - times[k])
            nxt, nposes, nends = self.desired_tools(k + 1, free)
            if alpha == 1.0:
                targets = nxt
            else:  # exp(target) = D_{k+1} D_k⁻¹ exp(α ε_k)
                targets = np.stack([n_ @ inverse(d) @ _exp_partial(d @ inverse(t), alpha) @ t
                                    for n_, d, t in zip(nxt, desired, tools, strict=True)])
            # Free columns at the step's target: there a free joint's motion is exact.
            a, b = self.equality(screws, tools, targets, h, free, nposes, nends,
                                 predicted if s.second_order else None)
            context = StepContext(sysm.robots, q, screws, tools, h, self.n_vars, self.slices,
                                  k, bodies, self.group.limits)
            tic = time.perf_counter()
            self._last_slack = 0.0
            try:
                x, st, res, cond = self.resolve(context, a, b, k)
                if predicted is None and s.second_order:
                    # No previous step predicts the second-order term: use this one's.
                    a, b = self.equality(screws, tools, targets, h, free, nposes, nends, x)
                    x, st, res, cond = self.resolve(context, a, b, k)
            except InfeasibleError as exc:
                failed, status, message = k, "infeasible", self._explain(str(exc), context)
                status_hist.append("infeasible")
                time_hist.append(time.perf_counter() - tic)
                break
            except KdqpError as exc:  # a solver failure, or a constraint term's (e.g. fcl)
                failed, status, message = k, "solver_failed", str(exc)
                status_hist.append("solver_failed")
                time_hist.append(time.perf_counter() - tic)
                break
            q_next = q + h * x[: self.n_joints]
            free_next = free + h * x[self.n_joints:]
            for _ in range(s.corrector_iterations):
                x, q_next, free_next = self._correct(context, x, q, free, h, k, nxt if not
                                                     self._has_free else None)
            time_hist.append(time.perf_counter() - tic)
            status_hist.append(st)
            max_res, max_cond = max(max_res, res), max(max_cond, cond)
            max_slack = max(max_slack, self._last_slack * h)
            qd_hist[k] = x[: self.n_joints]
            last = (context, x, q, free, h, None if self._has_free else nxt)
            # Linear extrapolation of the speeds predicts the next step's second-order term.
            predicted = x if previous is None else 2.0 * x - previous
            previous = x
            q, free = q_next, free_next
            if self._has_free:
                desired, poses, ends = self.desired_tools(k + 1, free)
            else:
                desired = nxt
            step_wall.append(time.perf_counter() - wall)
            if progress is not None and (k % 25 == 0):
                progress(k + 1, k_total)
        if failed is None:
            qd_hist[-1] = self._final_speeds(q, screws, tools, bodies, desired, free, poses,
                                             ends)
            count = k_total
        else:
            count = failed + 1
        if progress is not None:
            progress(count, k_total)
        out = PlanOutput(status, message, times[:count], q_hist[:count], qd_hist[:count],
                         failed, tools_hist[:count], desired_hist[:count], status_hist,
                         time_hist, max_res, max_cond, max_slack, float(sum(time_hist)))
        out.extra["plan_time"] = time.perf_counter() - start_clock
        out.extra["step_wall"] = step_wall
        out.extra["corrections"] = total_corrections
        return out

    def _explain(self, message: str, context: StepContext) -> str:
        """Append what the constraint terms say about an infeasible step (e.g. the pair)."""
        notes = []
        for con in self.constraints:
            explain = getattr(con, "explain", None)
            note = explain(context) if explain is not None else None
            if note:
                notes.append(str(note))
        return "; ".join([message, *notes])

    def _correct(self, context: StepContext, x: Array, q: Array, free: Array, h: float,
                 k: int, targets: Array | None) -> tuple[Array, Array, Array]:
        """One Newton correction of step ``k``: re-solve its speeds at the new linearisation."""
        q_next = q + h * x[: self.n_joints]
        free_next = free + h * x[self.n_joints:]
        if targets is None:
            targets, poses, ends = self.desired_tools(k + 1, free_next)
        else:
            poses, ends = {}, []
        tools, screws, _ = self.group.kinematics(q_next)
        a, b = self.equality(screws, tools, targets, h, free_next, poses, ends, None)
        # A (x' − x) h = ε  →  A x' = A x + ε/h
        b = a @ x + b
        try:
            x_new, _, _, _ = self.resolve(context, a, b, k, reference=x)
        except KdqpError:
            return x, q_next, free_next
        return x_new, q + h * x_new[: self.n_joints], free + h * x_new[self.n_joints:]

    def _final_speeds(self, q: Array, screws: list[Array], tools: Array | Sequence[Array],
                      bodies: list[Array], desired: Array, free: Array, poses: dict[str, Array],
                      ends: list[Array]) -> Array:
        """Speeds at the last sample, from the trajectory's exact derivative."""
        sysm = self.system
        t_end = self.times[-1]
        h = self.times[-1] - self.times[-2]
        if self._has_free:
            delta = 1e-6
            back = [c.chain.end_pose(c.task_pose(t_end - delta),
                                     free[c.free_offset: c.free_offset + c.chain.n_free])
                    for c in sysm.chains]
            before = sysm.node_poses(back)
            twists = [log6(d @ inverse(before[tool_node(r.name)])) / delta
                      for d, r in zip(desired, sysm.robots, strict=True)]
        else:
            twists = []
            for i, _ in enumerate(sysm.robots):
                circ = next(c for c in sysm.circuits if c.robot == i)
                tw = np.zeros(6)
                for ci, _s in circ.chains:
                    ch = sysm.chains[ci]
                    if ch.trajectory is not None:
                        tw = ch.trajectory.twists(t_end)[0]
                twists.append(tw)
        targets = np.stack([exp6(tw * h) @ d for tw, d in zip(twists, desired, strict=True)])
        a, b = self.equality(screws, tools, targets, h, free, poses, ends, None)
        context = StepContext(sysm.robots, q, screws, tools, h, self.n_vars, self.slices,
                              self.times.size - 1, bodies, self.group.limits)
        try:
            x, _, _, _ = self.resolve(context, a, b, self.times.size - 1)
        except KdqpError:
            return np.zeros(self.n_joints)
        return x[: self.n_joints]


def _exp_partial(pose: Array, alpha: float) -> Array:
    """``exp(α log(pose))``: a share of a rigid displacement."""
    return exp6(alpha * log6(pose))


class _Reference(Objective):
    """Linear part ``−W x_ref`` so that the speed norm becomes ``½‖x − x_ref‖²_W``."""

    def __init__(self, weights: Array, reference: Array) -> None:
        self.weights = weights
        self.reference = reference

    def add_to(self, context: StepContext, p: Array, c: Array) -> None:
        n = self.weights.size
        c[:n] -= self.weights * self.reference[:n]
