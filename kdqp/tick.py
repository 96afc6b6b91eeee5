"""The planner's step compiled in C (``kdqp._tick``), and when it applies.

:class:`CompiledStep` does in one C call what :meth:`kdqp.planner.Planner.step_to` does in
Python for one system: kinematics at ``q``, the limit terms' bounds
(:mod:`kdqp.constraints.limits`), the cost (speed norm, joint centering), the
Kirchhoff–Davies equality of every circuit (:mod:`kdqp.equality`, with its second-order
term), daqp on the step QP with kdqp's checks (:mod:`kdqp.qp.solve`), and the Newton
corrections of the sample (``kdqp/_tick.c`` states each part). daqp is called through its
C entry point ``daqp_quadprog``, found in the installed ``daqp`` module (the same solver,
settings and problem as :func:`kdqp.qp.solve.call_daqp`), so the two paths give the same
speeds to rounding; ``tests/test_tick.py`` holds them to 1e-12.

It applies (:func:`unsupported` returns ``None``) to a QP step with the ``daqp`` backend,
or the paper's pseudo-inverse (eq. 26, by Cholesky, with the condition number of
``N_s N_sᵀ`` from Jacobi eigenvalues), on the ``native`` kernels (:mod:`kdqp.kernels`)
of a system without free virtual joints, whose terms are the planner's own limits
(speed, position, acceleration, jerk), the velocity damper of the collision terms, and
the objectives speed norm, joint centering and a path reference
(:class:`~kdqp.objectives.PathReference`, whose Hessian joins the first solve's and whose
linear part the caller gives with each step): no repulsion or manipulability cost.

The damper's rows ``G x ≤ h`` (:class:`~kdqp.collision.damper.VelocityDamper`) are
stacked into the QP and checked. Once :meth:`CompiledStep.set_collision` has given it the
collision model's tables, for scenes whose pairs the C kernels handle whole (capsules,
spheres, boxes and convex meshes: no cylinders, whose pair distances may need fcl, from
Python), the step computes them itself, the controller's tick and the planner's step
alike: the shapes placed from the kinematics at ``q``, the broad phase, the exact closest
points and feature rows (the polytope cores for the pairs of boxes and meshes), the
distance-rate rows and the damper's bounds with its memory of the previous step, kept in
C as the Python damper keeps it (``kdqp/collision/_kernels.h``, the same kernels as
``kdqp.collision._native``), so a step with collision is one C call too. A planner step
gives its index ``k`` (:meth:`CompiledStep.step`): the memory links only when it is of
step ``k − 1`` (as the Python damper links it), and the step answers what its
:class:`~kdqp.terms.ClearanceRecord` holds (clearance, closest pair, rows, rows of the
previous step held tight) from the same evaluation. Otherwise (cylinders) the caller
passes the rows, evaluated by the collision C kernels from Python before the step.

The damper memory goes over to Python with a step redone there: a tick handed back takes
it into the Python damper (:meth:`CompiledStep.collision_memory`) and gives the damper's
back after (:meth:`CompiledStep.set_collision_memory`); the planner lends the Python
damper the compiled step's memory after each solved step
(:meth:`VelocityDamper.lend <kdqp.collision.damper.VelocityDamper.lend>`, taken back
when the damper next evaluates) and hands the damper's to the compiled step before a
step unless the newest is there already.

With ``solver.relax`` (or a relaxing controller), an infeasible step is re-solved here
over the speeds and the task slacks, as :meth:`Planner.resolve
<kdqp.planner.Planner.resolve>` does. A step it cannot finish as solved (infeasible and
not relaxed, a failed check, a rotation error near π, a sample the corrections cannot
reach, an infeasible correction of a relaxing step) returns ``None`` and writes nothing:
the Python step redoes it and explains it. The numpy/Python step stays
the tested reference.
"""

from __future__ import annotations

import importlib
import importlib.metadata
from collections.abc import Sequence
from dataclasses import dataclass
from types import ModuleType

import numpy as np

from kdqp import kernels as _kernels
from kdqp.collision.damper import DamperMemory, VelocityDamper
from kdqp.config import SolverConfig
from kdqp.constraints import AccelerationLimit, JerkLimit, PositionLimit, VelocityLimit
from kdqp.kernels import EqualityLayout, Index
from kdqp.objectives import JointCentering, PathReference, SpeedNorm
from kdqp.qp.problem import stacked_inequalities
from kdqp.qp.solve import daqp_settings
from kdqp.robot import RobotGroup
from kdqp.se3 import Array
from kdqp.terms import Constraint, Objective, StepContext

__all__ = ["CompiledStep", "Stepped", "available", "sole_damper", "stacked_rows",
           "unsupported"]

#: The daqp release whose C records ``kdqp/_tick.c`` declares (major, minor).
DAQP_ABI = (0, 11)
_EMPTY = np.zeros(0)
_NO_INTS = np.zeros(0, dtype=np.int64)

_extension: ModuleType | bool | None = False  # False: not looked up yet


def _daqp_version() -> tuple[int, int] | None:
    try:
        parts = importlib.metadata.version("daqp").split(".")
        return int(parts[0]), int(parts[1])
    except (importlib.metadata.PackageNotFoundError, ValueError, IndexError):
        return None


def _self_check(lib: ModuleType) -> bool:
    """Whether the bound daqp solves a small QP as its Python binding does (same ABI)."""
    import daqp

    h = np.diag([2.0, 1.0, 3.0])
    f = np.array([1.0, -1.0, 0.5])
    a = np.array([[1.0, 1.0, 1.0]])
    upper = np.array([0.2, 1.0, 1.0, 1.0])
    lower = np.array([-1.0, -1.0, -1.0, 1.0])
    sense = np.array([0, 0, 0, 5], dtype=np.intc)
    x_c = np.zeros(3)
    flag = lib.quadprog(h.copy(), f, a, upper, lower, sense.copy(), x_c)
    x_py, _, flag_py, _ = daqp.solve(h, f, a, upper, lower, sense.copy(), **daqp_settings())
    return bool(flag == flag_py and flag > 0 and np.array_equal(x_c, np.asarray(x_py)))


def _load() -> ModuleType | None:
    """``kdqp._tick`` with daqp bound, or None (not built, another daqp ABI, no symbol)."""
    global _extension
    if _extension is False:
        _extension = None
        try:
            lib = importlib.import_module("kdqp._tick")
            import daqp
        except ImportError:
            return None
        path = getattr(daqp, "__file__", None)
        if (_daqp_version() == DAQP_ABI and path and
                lib.bind_daqp(path, daqp_settings()["primal_tol"]) and _self_check(lib)):
            _extension = lib
    return _extension if isinstance(_extension, ModuleType) else None


def available() -> bool:
    """Whether the compiled step is built and bound to the installed daqp."""
    return _load() is not None


@dataclass(frozen=True)
class _Terms:
    """The limit and cost terms the compiled step reproduces, and the terms whose rows
    the caller evaluates (collision)."""

    gain: float
    acceleration: Array | None  # the acceleration limit term's (and braking bound's)
    jerk: Array | None
    braking: bool
    weights: Array
    centering: float
    reference: PathReference | None
    rows: tuple[Constraint, ...]


def _terms(constraints: Sequence[Constraint], objectives: Sequence[Objective],
           n_vars: int) -> _Terms | str:
    """The terms' parameters, or why the compiled step cannot reproduce them."""
    kinds = [type(c) for c in constraints]
    limits = [k for k in kinds if k is not VelocityDamper]
    if limits[:2] != [VelocityLimit, PositionLimit] or any(
            k not in (AccelerationLimit, JerkLimit) for k in limits[2:]) or \
            len(set(limits)) != len(limits) or kinds[:len(limits)] != limits:
        return "constraint terms beyond the joint limits and the velocity damper"
    position = constraints[1]
    assert isinstance(position, PositionLimit)
    accel = next((c.max_acceleration for c in constraints if isinstance(c, AccelerationLimit)),
                 None)
    jerk = next((c.max_jerk for c in constraints if isinstance(c, JerkLimit)), None)
    if position.braking and (accel is None or position.max_acceleration is None or
                             not np.array_equal(accel, position.max_acceleration)):
        return "a braking bound without the same acceleration limit"
    speed = objectives[0] if objectives else None
    rest = list(objectives[1:])
    kinds_rest = [type(o) for o in rest]
    if not isinstance(speed, SpeedNorm) or speed.offset or speed.weights.size != n_vars or \
            any(k not in (JointCentering, PathReference) for k in kinds_rest) or \
            len(set(kinds_rest)) != len(kinds_rest):
        return ("objective terms beyond the speed norm, joint centering and a path reference "
                "(e.g. repulsion)")
    centering = next((o.gain for o in rest if isinstance(o, JointCentering)), 0.0)
    reference = next((o for o in rest if isinstance(o, PathReference)), None)
    if reference is not None and reference.weights.size != n_vars:
        return "a path reference over other variables than the joints"
    return _Terms(position.gain, accel, jerk, position.braking, speed.weights.copy(), centering,
                  reference, tuple(constraints[len(limits):]))


def unsupported(settings: SolverConfig, n_free: int, kernels: str,
                constraints: Sequence[Constraint], objectives: Sequence[Objective],
                n_vars: int) -> str | None:
    """Why the compiled step does not apply to a planner's step (``None``: it does)."""
    if settings.method == "qp" and settings.backend != "daqp":
        return "only the QP with the daqp backend (and the pseudo-inverse) is compiled"
    if n_free:
        return "free virtual joints are not compiled"
    if kernels != _kernels.NATIVE:
        return "the numpy kernels were chosen"
    if not available():
        return "the compiled step is not built, or daqp is not the release it binds"
    terms = _terms(constraints, objectives, n_vars)
    return terms if isinstance(terms, str) else None


def stacked_rows(terms: Sequence[Constraint], context: StepContext
                 ) -> tuple[Array, Array] | None:
    """The rows ``(G, h)`` of ``terms`` at a step as the QP stacks them
    (:func:`kdqp.qp.problem.stacked_inequalities`), C-contiguous float64 for the compiled
    step, or ``None`` when there are none."""
    g, h, _ = stacked_inequalities(terms, context)
    if g is None or h is None:
        return None
    return np.ascontiguousarray(g, dtype=float), np.ascontiguousarray(h, dtype=float)


def sole_damper(row_terms: Sequence[Constraint], clearance_source: object
                ) -> VelocityDamper | None:
    """The compiled step's one row term when it is a velocity damper that is also the
    clearance record's source (:attr:`kdqp.planner.Planner.clearance_source`): the damper
    whose rows and clearance come from one evaluation, and which
    :meth:`CompiledStep.set_collision` may let the C code compute; else ``None``."""
    damper = row_terms[0] if len(row_terms) == 1 else None
    return damper if isinstance(damper, VelocityDamper) and damper is clearance_source \
        else None


@dataclass(slots=True)
class Stepped:
    """A solved compiled step.

    Attributes:
        x: Joint speeds held over the step (n_joints,) [rad/s] or [m/s].
        q_next: Joint values at the step's end (n_joints,).
        kinematics: Tool poses, screws and bodies at ``q_next`` (as
            :meth:`kdqp.robot.RobotGroup.kinematics`), or ``None`` when not asked for.
        residual: Equality residual ``‖A x − b‖∞`` of the first solve.
        corrections: Newton corrections made.
        error: The sample's pose gap at ``q_next`` [m] or [rad].
        solve_time: Wall time of the solves and ``corrector_iterations`` corrections [s].
        condition: Condition number of ``N_s N_sᵀ`` (pseudo-inverse only, else 0).
        relaxed: Whether the step is the relaxed one (the task missed by ``slack``).
        slack: Task slack over the step ``|σ| h`` [m, rad] (relaxed steps).
        clearance: A step that computed the damper's rows itself (``index`` given to
            :meth:`CompiledStep.step`): the smallest distance at ``q`` [m] (a lower bound
            when no pair is inside ``d_i``), else NaN.
        closest: The pair of that distance (index into the model's pairs; −1: no row).
        rows: The damper's rows of the step.
        held: The rows of the damper's previous step held tight (as
            :meth:`VelocityDamper.diagnose` counts them).
    """

    x: Array
    q_next: Array
    kinematics: tuple[Array, list[Array], list[Array]] | None
    residual: float
    corrections: int
    error: float
    solve_time: float
    condition: float
    relaxed: bool
    slack: float
    clearance: float = float("nan")
    closest: int = -1
    rows: int = 0
    held: int = 0


class CompiledStep:
    """One system's compiled planner step (check :func:`unsupported` first).

    Args:
        group: The robots' batched kinematics (native kernels).
        layout: The step equality's layout (:attr:`kdqp.equality.StepEquality.layout`).
        settings: Solver settings.
        constraints, objectives: The planner's terms (:func:`unsupported` accepted them).
        max_corrections: Newton corrections allowed per step.
        corrects: Whether the samples are corrected to the tolerance (not in open loop,
            nor for the damped pseudo-inverse: :attr:`kdqp.planner.Planner.corrects`).
        relax: Whether an infeasible step is relaxed (default ``solver.relax``): re-solved
            over the speeds and task slacks (:meth:`kdqp.planner.Planner.resolve`); an
            infeasible correction is handed back (the Python step relaxes it).
        slack_columns: The task slacks' columns beside the equality (λc × m,
            :attr:`kdqp.planner.Planner.slack_columns`); none: no relaxed step here.
        grasps: For the controller's tick of a carry task: per robot, the tool pose in the
            object frame (4×4); empty for a track task or a plan.

    Attributes:
        tick: The controller's tick, ``tick(q, pose, twist, dt, qd_previous, qd_out, G,
            h) -> (code, task_error, active, relaxed, slack, clearance, closure)``: the
            step from ``q``
            (n_joints,) towards
            ``exp(dt · twist) · pose · grasp_r`` (carry: ``pose`` 4×4 and ``twist`` (6,);
            track: one pose (R×4×4) and twist (R×6) per tool), with the previous speeds,
            the prediction and the previous tick's length remembered in C; ``qd_previous``
            (n_joints,) or empty: the speeds actually held over the previous tick; ``G``,
            ``h``: the rows of :attr:`row_terms` (empty arrays: none; always empty after
            :meth:`set_collision`, when the tick computes them and answers the clearance
            [m] as a sixth value, else NaN). Writes
            the speeds to ``qd_out`` and returns code 0, the task error at ``q``, the
            count of joints at their speed limit and (a carry by two or more robots, else
            NaN) the closure error at ``q`` (:attr:`kdqp.controller.Tick.closure_error`);
            code 1 (nothing written or remembered): redo the tick in Python
            (:meth:`state` and :meth:`set_state` carry the memory across). Bound to the C
            method itself, so a tick costs one call.
    """

    def __init__(self, group: RobotGroup, layout: EqualityLayout, settings: SolverConfig,
                 constraints: Sequence[Constraint], objectives: Sequence[Objective],
                 max_corrections: int, grasps: Sequence[Array] = (), *,
                 corrects: bool = True, relax: bool | None = None,
                 slack_columns: Array | None = None) -> None:
        lib = _load()
        terms = _terms(constraints, objectives, layout.n_vars)
        if lib is None or isinstance(terms, str):
            raise ValueError(f"the compiled step does not apply: {terms or 'not built'}")
        self.group = group
        n_j = layout.n_vars
        inf = np.full(n_j, np.inf)
        lower, upper, vmax = group.limits
        self._step = lib.Step(
            n_r=len(group.robots), n=group.n_max, lam=layout.lam, rows=layout.rows,
            flat=group.flat_index, col=layout.col_start,
            dof=np.array(group.dofs, dtype=np.int64), c_robot=layout.circuit_robot,
            c_sign=layout.circuit_sign, basis=group.basis, s0=group.screws_at_zero,
            tool0=group.tools_at_zero, lower=lower, upper=upper, vmax=vmax,
            amax=inf if terms.acceleration is None else terms.acceleration,
            jmax=inf if terms.jerk is None else terms.jerk, weights=terms.weights,
            gain=terms.gain, centering=terms.centering,
            eq_tol=settings.equality_tolerance, sample_tol=settings.sample_tolerance,
            braking=terms.braking, accel=terms.acceleration is not None,
            jerk=terms.jerk is not None, second_order=settings.second_order,
            corrects=corrects,
            corrector_iterations=settings.corrector_iterations,
            max_corrections=max_corrections,
            grasps=np.ascontiguousarray(np.stack(grasps), dtype=float) if len(grasps)
            else _EMPTY, alpha=settings.feedback_gain, pinv=settings.method == "pinv",
            damping=settings.damping, relax=settings.relax if relax is None else relax,
            slack_cols=_EMPTY if slack_columns is None else
            np.ascontiguousarray(slack_columns, dtype=float),
            slack_weight=settings.slack_weight)
        self.tick = self._step.tick
        #: The path reference cost whose linear part each :meth:`step` takes (or ``None``).
        self.reference = terms.reference
        if terms.reference is not None:
            self._step.set_reference(np.ascontiguousarray(terms.reference.weights, dtype=float))
        #: The constraint terms whose rows ``G x ≤ h`` the caller evaluates at each step
        #: and passes in (the velocity damper: its distances come from the collision
        #: kernels, called from Python before the step), unless :meth:`set_collision`
        #: lets the tick (and a step given its index) compute them.
        self.row_terms = () if settings.method == "pinv" else terms.rows  # pinv: no limits
        self._n_joints = n_j
        n, n_r = group.n_max, len(group.robots)
        self._shapes = ((n_r, 4, 4), (n, n_r, 6), (n + 1, n_r, 4, 4))
        self._kinematics_buffers = tuple(np.zeros(shape) for shape in self._shapes)
        self._kinematics_views = group.unpack(*self._kinematics_buffers)
        #: Whether each :attr:`tick`, and each :meth:`step` given its ``index``, computes
        #: the velocity damper's rows itself (:meth:`set_collision`).
        self.fused = False

    def set_collision(self, damper: VelocityDamper, slices: Sequence[slice]) -> bool:
        """Let every :attr:`tick` (and every :meth:`step` given its ``index``) compute
        ``damper``'s rows in C: the shapes placed from the kinematics at ``q``, the exact
        phase, the rows ``J`` and the damper's bounds with its memory of the previous tick
        (step), kept in C (:meth:`collision_memory`). The tick is then passed no rows and
        answers the clearance; the step answers its clearance record's numbers too.

        Args:
            damper: The step's one row term (:attr:`row_terms` is ``(damper,)``).
            slices: Each robot's joints in ``q`` (:attr:`kdqp.planner.Planner.slices`).

        Returns:
            Whether it does: not when the damper is not the one row term, or its model
            runs on numpy or pairs a cylinder (:meth:`VelocityDamper.kernel_tables`), or
            it was set already; the caller then passes the rows.
        """
        tables = damper.kernel_tables() if self.row_terms == (damper,) else None
        if self.fused or tables is None:
            return False
        starts = np.array([sl.start or 0 for sl in slices], dtype=np.int64)
        self._step.set_collision(starts=starts, **tables)
        self.fused = True
        return True

    def collision_memory(self) -> DamperMemory | None:
        """The compiled tick's memory of the previous tick's damper rows, as
        :meth:`VelocityDamper.memory` gives it, or ``None`` (none: after a reset)."""
        got = self._step.collision_state()
        if got is None:
            return None
        keys, d, rows, q, h, dt, local = got
        n = self._n_joints
        return (np.frombuffer(keys, dtype=np.int64).copy(), np.frombuffer(d).copy(),
                np.frombuffer(rows).reshape(-1, n).copy(), np.frombuffer(q).copy(),
                np.frombuffer(h).copy(), float(dt), np.frombuffer(local).reshape(-1, 3).copy())

    def collision_step(self) -> int | None:
        """The planner step the damper memory in C is of (−1: a tick's; ``None``: none)."""
        got: int | None = self._step.collision_step()
        return got

    def set_collision_memory(self, memory: DamperMemory | None, step: int = -1) -> None:
        """Set the compiled tick's damper memory (as :meth:`collision_memory` gives it;
        e.g. the Python damper's after a tick redone in Python), of planner step ``step``
        (−1: a tick's)."""
        if memory is None:
            self._step.set_collision_state(False, _NO_INTS, _EMPTY, _EMPTY, _EMPTY, _EMPTY,
                                           0.0, _EMPTY)
            return
        keys, d, rows, q, h, dt, local = memory
        f64 = np.ascontiguousarray
        self._step.set_collision_state(
            True, f64(keys, dtype=np.int64), f64(d, dtype=float),
            f64(rows[:, : self._n_joints], dtype=float), f64(q, dtype=float),
            f64(h, dtype=float), float(dt), f64(local, dtype=float), int(step))

    def lent_memory(self) -> tuple[DamperMemory | None, int]:
        """The damper memory in C and the step it is of, for
        :meth:`VelocityDamper.lend` (the Python damper takes it when it evaluates next)."""
        step = self.collision_step()
        return self.collision_memory(), -2 if step is None else step

    def collision_rows(self, q: Array, dt: float
                       ) -> tuple[Array, Array, Index, Array, float] | None:
        """The rows ``G x ≤ h`` a tick at ``q`` (n_joints,) of ``dt`` [s] would compute
        (:meth:`set_collision`), from the memory, which stays as it was: ``(G (m ×
        n_joints), h (m,), keys (m,), distances (m,) [m], clearance [m])``, or ``None``
        when the tick would leave them to Python (for tests and diagnostics)."""
        got = self._step.collision_rows(np.ascontiguousarray(q, dtype=float), float(dt))
        if got is None:
            return None
        g, h, keys, d, clearance = got
        return (np.frombuffer(g).reshape(-1, self._n_joints).copy(), np.frombuffer(h).copy(),
                np.frombuffer(keys, dtype=np.int64).copy(), np.frombuffer(d).copy(),
                float(clearance))

    def step(self, q: Array, targets: Array, nxt: Array, h: float, *,
             previous_dt: float = 0.0, stops: bool = False, correct: bool = True,
             previous: Array | None = None, earlier: Array | None = None,
             predicted: Array | None = None, rows: tuple[Array, Array] | None = None,
             linear: Array | None = None, kinematics: bool = True,
             index: int | None = None) -> Stepped | None:
        """One step of ``h`` [s] from ``q`` (n_joints,) towards ``nxt`` (R×4×4, world).

        Args:
            q: Joint values at the step's start.
            targets: The tool poses the equality aims at (``nxt``, or a share of the error
                fed back when ``feedback_gain < 1``), R×4×4.
            nxt: The desired tool poses at the step's end, R×4×4.
            h: Step length [s].
            previous_dt: Length of the previous step [s] (0 from rest).
            stops: Whether the motion must end at rest after this step.
            correct: Newton-correct the sample (a plan does, a controller tick not).
            previous, earlier: The two previous steps' speeds (n_joints,), or ``None``.
            predicted: Speeds predicting the second-order term (n_joints,), or ``None``.
            rows: The step's rows ``(G, h)`` with ``G x ≤ h`` of :attr:`row_terms`
                (m × n_joints, m), evaluated by the caller; ``None``: none.
            linear: The linear part of the path reference cost at this step (n_joints,;
                :meth:`kdqp.objectives.PathReference.linear`), ``None`` without one.
            kinematics: Return the kinematics at ``q_next`` too.
            index: After :meth:`set_collision`: the step's index ``k`` ≥ 0; the step then
                computes the damper's rows itself (``rows`` must be ``None``), with the
                memory in C linked when it is of step ``k − 1`` (as
                :meth:`VelocityDamper.memory` links it), and remembers them as step ``k``
                once solved; ``None``: the rows are given.

        Returns:
            The solved step, or ``None``: the Python step must redo it (the damper memory
            in C left as it was).
        """
        x, q_next = np.empty(self._n_joints), np.empty(self._n_joints)
        if kinematics:
            outs = tuple(np.empty(shape) for shape in self._shapes)
        else:
            outs = (_EMPTY, _EMPTY, _EMPTY)
        (code, residual, corrections, error, solve_time, condition, relaxed, slack,
         clearance, closest, n_rows, held) = self._step.step(
            q, targets, nxt, h, previous_dt, stops, correct,
            _EMPTY if previous is None else previous, _EMPTY if earlier is None else earlier,
            _EMPTY if predicted is None else predicted, *(rows or (_EMPTY, _EMPTY)),
            _EMPTY if linear is None else linear, x, q_next, *outs,
            -1 if index is None else index)
        if code:
            return None
        kin = self.group.unpack(*outs) if kinematics else None
        return Stepped(x, q_next, kin, residual, corrections, error, solve_time, condition,
                       bool(relaxed), slack, clearance, closest, n_rows, held)

    def kinematics_at(self, q: Array) -> tuple[Array, list[Array], list[Array]]:
        """The kinematics at ``q`` (n_joints,) as :meth:`kdqp.robot.RobotGroup.kinematics`
        gives them, in buffers this object owns and overwrites at the next call (for a
        tick's collision rows, which use them within the tick only)."""
        buffers = self._kinematics_buffers
        self._step.kinematics(q, *buffers)
        return self._kinematics_views

    def reset(self, at_rest: bool) -> None:
        """Forget the ticks' memory (``at_rest``: the previous speeds are zero)."""
        self._step.reset(at_rest)

    def state(self) -> tuple[Array | None, Array | None, Array | None, Array | None, float]:
        """The ticks' memory: the previous speeds and the one before, the prediction and
        the previous speeds of the step (each (n_joints,) or ``None``), and the previous
        tick's length [s]."""
        *arrays, previous_dt = self._step.state()
        a, b, c, d = (None if v is None else np.frombuffer(v).copy() for v in arrays)
        return a, b, c, d, float(previous_dt)

    def set_state(self, speed0: Array | None, speed1: Array | None, predicted: Array | None,
                  previous: Array | None, previous_dt: float) -> None:
        """Set the ticks' memory (as :meth:`state` returns it)."""
        self._step.set_state(*(_EMPTY if v is None else np.ascontiguousarray(v, dtype=float)
                               for v in (speed0, speed1, predicted, previous)), previous_dt)
