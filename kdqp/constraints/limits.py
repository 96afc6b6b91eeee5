"""Joint limits as speed bounds over a step: speed, position (with braking room),
acceleration and jerk.

A step holds the speeds ``q̇`` over ``dt``. Bounds of a step, per robot joint:

* speed: ``|q̇| ≤ v_max``;
* position: ``gain (lower − q)/dt ≤ q̇ ≤ gain (upper − q)/dt``, and with an acceleration
  limit the viability bound ``q̇ ≤ −a dt + √(a² dt² + 2 a (upper − q))`` (likewise below):
  after the step the joint can still brake to rest at ``a`` before the limit, so a
  bound never becomes unsatisfiable one step later;
* acceleration: ``|q̇ − q̇_prev| ≤ a_max (dt_prev + dt)/2`` (held speeds are averages over
  their steps, whose centres lie that far apart; ``dt_prev = 0`` from rest), and
  ``|q̇| ≤ a_max dt/2`` on a step that ends the task at rest;
* jerk: ``|q̇ − 2 q̇_prev + q̇_earlier| ≤ j_max dt²``.

The acceleration and jerk bounds need the previous steps' speeds (``StepContext.previous``
and ``earlier``; zeros when the task starts at rest, none before the first step otherwise).
"""

from __future__ import annotations

import numpy as np

from kdqp.se3 import Array
from kdqp.terms import Bounds, Constraint, StepContext


def _padded(lb: Array, ub: Array, n_vars: int) -> Bounds:
    """Robot-joint bounds widened to every variable (unbounded beyond the joints)."""
    extra = n_vars - lb.size
    if not extra:
        return Bounds(lb, ub)
    return Bounds(np.concatenate([lb, np.full(extra, -np.inf)]),
                  np.concatenate([ub, np.full(extra, np.inf)]))


def _worst(context: StepContext, excess: Array, what: str, limit: Array, per: str
           ) -> str | None:
    """A note naming the joint with the largest positive ``excess`` and its limit
    (``per``: the unit's time part, e.g. ``/s²``)."""
    if not excess.size or not np.max(excess) > 0.0:
        return None
    j = int(np.argmax(excess))
    label, unit = context.joint_label(j)
    return f"{what} limit of {label} ({limit[j]:.6g} {unit}{per})"


class VelocityLimit(Constraint):
    """``−v_max ≤ q̇ ≤ v_max`` for every robot joint [rad/s] or [m/s]."""

    constant = True

    def bounds(self, context: StepContext) -> Bounds:
        """``±v_max`` on the robot joints' speeds, unbounded elsewhere."""
        vmax = context.joint_limits()[2]
        return _padded(-vmax, vmax.copy(), context.n_vars)

    def explain(self, context: StepContext, x: Array | None) -> str | None:
        """The joint whose speed the step without this term needs most beyond its limit."""
        if x is None:
            return None
        vmax = context.joint_limits()[2]
        with np.errstate(invalid="ignore"):
            excess = np.where(np.isfinite(vmax), np.abs(x[: vmax.size]) - vmax, -np.inf)
        return _worst(context, excess, "the speed", vmax, "/s")


class PositionLimit(Constraint):
    """Keep ``lower ≤ q + q̇ dt ≤ upper`` closing at most ``gain`` of the margin per step,
    and leave room to brake within the acceleration limits (module docstring).

    Args:
        gain: Share of the distance to a limit allowed per step, in (0, 1].
        max_acceleration: Per robot joint, the acceleration limit (n_joints,) [rad/s²] or
            [m/s²] (``inf``: no braking bound); ``None``: none at all.
    """

    def __init__(self, gain: float = 0.95, max_acceleration: Array | None = None) -> None:
        if not 0.0 < gain <= 1.0:
            raise ValueError("gain must lie in (0, 1]")
        self.gain = gain
        self.max_acceleration = max_acceleration
        #: Whether the braking (viability) bound applies: some joint has an acceleration limit.
        self.braking = max_acceleration is not None and bool(
            np.isfinite(max_acceleration).any())

    def bounds(self, context: StepContext) -> Bounds:
        """Speed bounds keeping the joints inside their position limits over the step."""
        lower, upper, _ = context.joint_limits()
        scale = self.gain / context.dt
        lb = np.minimum((lower - context.q) * scale, 0.0)
        ub = np.maximum((upper - context.q) * scale, 0.0)
        if self.braking:
            assert self.max_acceleration is not None
            ub = np.minimum(ub, _braking_speed(upper - context.q, self.max_acceleration,
                                               context.dt))
            lb = np.maximum(lb, -_braking_speed(context.q - lower, self.max_acceleration,
                                                context.dt))
        return _padded(lb, ub, context.n_vars)

    def explain(self, context: StepContext, x: Array | None) -> str | None:
        """The joint the step without this term drives furthest past a position bound."""
        if x is None:
            return None
        bounds = self.bounds(context)
        n = context.n_joints
        excess = np.maximum(x[:n] - bounds.upper[:n], bounds.lower[:n] - x[:n])
        lower, upper, _ = context.joint_limits()
        near = np.where(x[:n] > 0.0, upper, lower)
        return _worst(context, excess, "the position", near, "")


def _braking_speed(distance: Array, acceleration: Array, dt: float) -> Array:
    """Largest speed held over ``dt`` after which a joint ``distance`` from its limit can
    still stop at ``acceleration``: ``−a dt + √(a² dt² + 2 a d)`` (``inf`` where ``a`` is)."""
    d = np.maximum(distance, 0.0)
    with np.errstate(invalid="ignore", over="ignore"):
        speed = -acceleration * dt + np.sqrt((acceleration * dt) ** 2 + 2.0 * acceleration * d)
    return np.where(np.isfinite(acceleration), speed, np.inf)


class AccelerationLimit(Constraint):
    """``|q̇ − q̇_prev| ≤ a_max (dt_prev + dt)/2`` for every robot joint with an acceleration
    limit (module docstring), and ``|q̇| ≤ a_max dt/2`` before a stop.

    Args:
        max_acceleration: Per robot joint (n_joints,) [rad/s²] or [m/s²], ``inf`` where none.
    """

    def __init__(self, max_acceleration: Array) -> None:
        self.max_acceleration = np.asarray(max_acceleration, dtype=float)

    def bounds(self, context: StepContext) -> Bounds | None:
        """``q̇_prev ± a_max (dt_prev + dt)/2``; nothing before the first step of a task not
        at rest (but the stop bound)."""
        half = 0.5 * self.max_acceleration * context.dt
        if context.previous is None:
            return _padded(-half, half, context.n_vars) if context.stops else None
        step = 0.5 * self.max_acceleration * (context.previous_dt + context.dt)
        lb, ub = context.previous - step, context.previous + step
        if context.stops:
            lb, ub = np.maximum(lb, -half), np.minimum(ub, half)
        return _padded(lb, ub, context.n_vars)

    def explain(self, context: StepContext, x: Array | None) -> str | None:
        """The joint whose acceleration the step without this term needs most beyond its
        limit."""
        if x is None or context.previous is None:
            return None
        n = context.n_joints
        spacing = 0.5 * (context.previous_dt + context.dt)
        excess = np.abs(x[:n] - context.previous) / spacing - self.max_acceleration
        return _worst(context, excess, "the acceleration", self.max_acceleration,
                      "/s²")


class JerkLimit(Constraint):
    """``|q̇ − 2 q̇_prev + q̇_earlier| ≤ j_max dt²`` for every robot joint with a jerk limit.

    Args:
        max_jerk: Per robot joint (n_joints,) [rad/s³] or [m/s³], ``inf`` where none.
    """

    def __init__(self, max_jerk: Array) -> None:
        self.max_jerk = np.asarray(max_jerk, dtype=float)

    def bounds(self, context: StepContext) -> Bounds | None:
        """``2 q̇_prev − q̇_earlier ± j_max dt²``; nothing without two earlier steps."""
        if context.previous is None or context.earlier is None:
            return None
        centre = 2.0 * context.previous - context.earlier
        step = self.max_jerk * context.dt ** 2
        return _padded(centre - step, centre + step, context.n_vars)

    def explain(self, context: StepContext, x: Array | None) -> str | None:
        """The joint whose jerk the step without this term needs most beyond its limit."""
        if x is None or context.previous is None or context.earlier is None:
            return None
        n = context.n_joints
        change = x[:n] - 2.0 * context.previous + context.earlier
        excess = np.abs(change) / context.dt ** 2 - self.max_jerk
        return _worst(context, excess, "the jerk", self.max_jerk, "/s³")
