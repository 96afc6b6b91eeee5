"""The term interface of the step QP: the step context, typed records and the term bases.

Each step solves, over the secondary speeds ``x`` (robot joint speeds, then free virtual
joint speeds, then task slacks when relaxing)::

    minimise    ½ xᵀ P x + cᵀ x
    subject to  A x = b              (Kirchhoff–Davies: N_s q̇_s = −N_p q̇_p + feedback)
                G x ≤ h              (e.g. collision velocity dampers)
                lb ≤ x ≤ ub          (speed limits, position limits over the step)

A **constraint** term (:class:`Constraint`, family :mod:`kdqp.constraints`, and the
collision damper of :mod:`kdqp.collision`) returns :class:`Bounds` and/or
:class:`Inequalities`, named tuples as in mink; an **objective** term (:class:`Objective`, family
:mod:`kdqp.objectives`) returns a :class:`Cost`. Terms read the step's state from one
:class:`StepContext`, where the kinematics is evaluated once and shared; a term that needs
a costly evaluation of its own (the collision distances) stores it in the context with
:meth:`StepContext.shared`, so the other terms and the Newton corrections of that step
reuse it. Optional protocols: :class:`Explains` (a note on why a step was infeasible),
:class:`Diagnoses` (a :class:`ClearanceRecord` per step for the diagnostics) and
:class:`Remembers` (memory across steps, which a new start resets).

:mod:`kdqp.qp.problem` stacks the records into a QP; :mod:`kdqp.qp.solve` solves it.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from typing import TYPE_CHECKING, Any, NamedTuple, Protocol, TypeVar, runtime_checkable

import numpy as np

from kdqp.se3 import Array

if TYPE_CHECKING:
    from kdqp.robot import Robot

T = TypeVar("T")


@dataclass(slots=True)
class StepContext:
    """What objective and constraint terms may read at one step.

    Attributes:
        robots: The robots, in variable order.
        q: Joint values of every robot, concatenated (n_joints,) [rad] or [m].
        screws: Per robot, current joint screws ``[ω; v_O]`` in the world frame (6×n_i).
        tools: Per robot, the tool pose in the world (4×4).
        dt: Step length [s].
        n_vars: Number of QP variables.
        robot_slices: Per robot, its slice of ``q`` and of the variables.
        step: Step index.
        bodies: Per robot, the body displacements ((n_i+1)×4×4) of
            :meth:`kdqp.robot.Robot.kinematics_with_bodies` (may be empty).
        limits: ``(lower, upper, max_velocity)`` of all robot joints, concatenated;
            derived from ``robots`` when not given.
        previous: Robot joint speeds of the previous step (n_joints,), or ``None`` (no
            previous step; zeros when the task starts at rest).
        earlier: Robot joint speeds of the step before that (n_joints,), or ``None``.
        previous_dt: Length of the previous step [s] (0 when the task starts at rest
            there: a rest is a point, not a held interval).
        stops: Whether the task ends at rest right after this step.
    """

    robots: Sequence[Robot]
    q: Array
    screws: Sequence[Array]
    tools: Array | Sequence[Array]
    dt: float
    n_vars: int
    robot_slices: Sequence[slice]
    step: int = 0
    bodies: Sequence[Array] = ()
    limits: tuple[Array, Array, Array] | None = None
    previous: Array | None = None
    earlier: Array | None = None
    previous_dt: float = 0.0
    stops: bool = False
    _shared: dict[int, Any] | None = field(default=None, repr=False, compare=False)

    def joint_limits(self) -> tuple[Array, Array, Array]:
        """``(lower, upper, max_velocity)`` of every robot joint (n_joints,) each."""
        if self.limits is None:
            self.limits = (np.concatenate([r.lower for r in self.robots]),
                           np.concatenate([r.upper for r in self.robots]),
                           np.concatenate([r.max_velocity for r in self.robots]))
        return self.limits

    @property
    def n_joints(self) -> int:
        """Number of robot joints (the first variables)."""
        return int(self.q.size)

    def shared(self, owner: object, compute: Callable[[StepContext], T]) -> T:
        """``compute(self)``, evaluated once per context and ``owner`` and then shared.

        Args:
            owner: The object the evaluation belongs to (e.g. a collision model).
            compute: The evaluation.
        """
        if self._shared is None:
            self._shared = {}
        entry = self._shared.get(id(owner))
        if entry is None or entry[0] is not owner:  # (an id may be reused after a del)
            entry = self._shared[id(owner)] = (owner, compute(self))
        value: T = entry[1]
        return value

    def widened(self, n_vars: int) -> StepContext:
        """The same state over ``n_vars`` variables (e.g. with task slacks), sharing the
        evaluations already made."""
        if self._shared is None:
            self._shared = {}
        return StepContext(self.robots, self.q, self.screws, self.tools, self.dt, n_vars,
                           self.robot_slices, self.step, self.bodies, self.limits,
                           self.previous, self.earlier, self.previous_dt, self.stops,
                           self._shared)

    def joint_label(self, index: int) -> tuple[str, str]:
        """``("robot joint", unit)`` of a robot joint's index in ``q``: its name, else
        ``joint_<j>`` (1-based, as in results and plots), and ``m`` (prismatic) or
        ``rad``."""
        for robot, sl in zip(self.robots, self.robot_slices, strict=True):
            if sl.start <= index < sl.stop:
                joint = robot.joints[index - sl.start]
                name = robot.joint_names[index - sl.start]
                return f"{robot.name} {name}", "m" if joint.type.value == "prismatic" else "rad"
        return f"variable {index}", ""


class Bounds(NamedTuple):
    """Box constraints ``lower ≤ x ≤ upper`` (n_vars,) each, ``±inf`` where unbounded."""

    lower: Array
    upper: Array


class Inequalities(NamedTuple):
    """Rows ``G x ≤ h``: ``G`` (m × n_vars), ``h`` (m,)."""

    G: Array
    h: Array

    @property
    def rows(self) -> int:
        """Number of rows ``m``."""
        return int(self.h.shape[0])


class Cost(NamedTuple):
    """A cost ``½ xᵀ P x + cᵀ x``: ``P`` (n_vars × n_vars), ``c`` (n_vars,)."""

    P: Array
    c: Array


@dataclass(frozen=True)
class ClearanceRecord:
    """Clearance of one step, from the collision terms.

    Attributes:
        clearance: Smallest signed distance over the checked pairs [m]: exact inside the
            influence distance, otherwise a lower bound above it.
        pair: Names of the pair attaining it, or ``None`` when no pair is inside.
        rows: Number of inequality rows the term gave.
        held: Rows of the previous step that its solution held tight.
    """

    clearance: float
    pair: tuple[str, str] | None
    rows: int
    held: int = 0


class Constraint:
    """A family of hard constraints on the step's variables ``x``.

    Subclasses override :meth:`bounds` and/or :meth:`inequalities`; both default to
    ``None`` (nothing).

    Attributes:
        constant: Whether the bounds depend on no step state but the variable count (a
            :class:`~kdqp.qp.problem.QPBuilder` then evaluates them once); such a term has
            no inequalities.
    """

    constant: bool = False

    def bounds(self, context: StepContext) -> Bounds | None:
        """Box constraints over the variables, or ``None``."""
        return None

    def inequalities(self, context: StepContext) -> Inequalities | None:
        """Rows ``G x ≤ h``, or ``None``."""
        return None

    def labels(self, context: StepContext) -> list[str] | None:
        """Optional name of each inequality row (for diagnostics)."""
        return None


class Objective:
    """A term of the step cost ``½ xᵀ P x + cᵀ x``.

    Attributes:
        constant: Whether the term depends on no step state (a
            :class:`~kdqp.qp.problem.QPBuilder` then evaluates it once).
    """

    constant: bool = False

    def cost(self, context: StepContext) -> Cost:
        """The term's Hessian and linear part over ``context.n_vars`` variables."""
        raise NotImplementedError


@runtime_checkable
class Explains(Protocol):
    """A term that can say which of its members made a step infeasible."""

    def explain(self, context: StepContext, x: Array | None) -> str | None:
        """A short note naming the binding member (the joint and its limit, the pair and
        its distance), or ``None``.

        Args:
            context: The step.
            x: The step's solution without this term (so the member it breaks most is the
                binding one), or ``None`` when the step is infeasible without it too.
        """


@runtime_checkable
class Remembers(Protocol):
    """A term that carries memory from step to step (the damper's previous rows)."""

    def reset(self) -> None:
        """Forget the previous steps (a new start)."""


@runtime_checkable
class Diagnoses(Protocol):
    """A term that reports a :class:`ClearanceRecord` for every step."""

    def diagnose(self, context: StepContext) -> ClearanceRecord:
        """The step's clearance record."""


def zero_cost(n_vars: int) -> tuple[Array, Array]:
    """Empty ``(P, c)`` arrays for ``n_vars`` variables."""
    return np.zeros((n_vars, n_vars)), np.zeros(n_vars)
