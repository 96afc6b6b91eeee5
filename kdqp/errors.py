"""The kdqp exception hierarchy.

Every error kdqp raises on purpose derives from :class:`KdqpError`. Subclasses carry
the data a caller needs to react (the offending field, joint, value and bound; the
step index; the solver status), so that the HTTP service can map them to structured
responses without parsing messages.
"""

from __future__ import annotations

from typing import Any


class KdqpError(Exception):
    """Root of every kdqp error.

    Attributes:
        field: Dotted path of the request field at fault (``robots[0].joints[2].axis``),
            or ``None`` when no single field is to blame.
    """

    field: str | None = None

    def __init__(self, message: str, *, field: str | None = None) -> None:
        super().__init__(message)
        self.message = message
        if field is not None:
            self.field = field

    def to_dict(self) -> dict[str, Any]:
        """JSON-compatible description: ``{"type", "message", "field"}``."""
        return {"type": type(self).__name__, "message": self.message, "field": self.field}


class RequestError(KdqpError, ValueError):
    """The input is invalid; ``field`` names where and the message says why.

    Attributes:
        reason: Why ``field`` is invalid.
        errors: Every invalid field found, ``[{"field": ..., "reason": ...}]``; the first
            is ``field`` and ``reason``.
    """

    def __init__(self, field: str, reason: str, *,
                 errors: list[dict[str, str]] | None = None) -> None:
        super().__init__(f"{field}: {reason}", field=field)
        self.reason = reason
        self.errors = list(errors) if errors else [{"field": field, "reason": reason}]


class JointLimitError(RequestError):
    """A joint value lies outside its limits (e.g. a given ``q0``).

    Attributes:
        joint: Index of the joint within its robot.
        value: The offending value [rad] or [m].
        bound: The bound it breaks [rad] or [m].
    """

    def __init__(self, field: str, joint: int, value: float, bound: float,
                 name: str = "") -> None:
        side = "below the lower" if value < bound else "above the upper"
        label = name or f"joint_{joint + 1}"  # 1-based, as in results and plots
        super().__init__(field, f"{label} value {value:.6g} is {side} limit {bound:.6g}")
        self.joint = joint
        self.value = value
        self.bound = bound


class LimitError(RequestError):
    """The request asks for more than a configured limit allows (HTTP 413).

    Attributes:
        limit: Name of the limit (``max_samples``; the service's setting is
            ``KDQP_<LIMIT>``).
        count: What the request asks for.
        maximum: The limit.
    """

    def __init__(self, field: str, what: str, count: int, limit: str, maximum: int) -> None:
        super().__init__(field, f"{count} {what} exceed the limit {limit} = {maximum}")
        self.limit = limit
        self.count = count
        self.maximum = maximum


class UnreachableError(KdqpError):
    """The task cannot be reached (e.g. no start configuration closes every circuit).

    Attributes:
        residual: Remaining closure error norm (twist units) at the best configuration found.
    """

    def __init__(self, message: str, *, residual: float, field: str | None = None) -> None:
        super().__init__(message, field=field)
        self.residual = residual


class SolverError(KdqpError):
    """A QP backend failed or returned a solution that does not pass kdqp's checks.

    Attributes:
        backend: qpsolvers name of the backend.
        status: Short machine-readable reason (``"not_found"``, ``"non_finite"``,
            ``"equality_residual"``, ``"bound_violation"``).
        step: Index of the planning step, when known.
    """

    def __init__(self, message: str, *, backend: str, status: str, step: int | None = None) -> None:
        super().__init__(message, field="solver.backend" if status == "unknown_backend" else None)
        self.backend = backend
        self.status = status
        self.step = step


class InfeasibleError(KdqpError):
    """A step has no solution: the limits cannot hold together with the task.

    Attributes:
        step: Index of the planning step that failed.
        reason: Which constraints are in conflict, when known.
    """

    def __init__(self, message: str, *, step: int | None = None, reason: str = "") -> None:
        super().__init__(message)
        self.step = step
        self.reason = reason


#: Most characters of user input an error message repeats (see :func:`abbreviate`).
ECHO_LIMIT = 100


def abbreviate(text: object, limit: int = ECHO_LIMIT) -> str:
    """Text of user input cut to at most ``limit`` characters for an error message.

    Longer text keeps its head and says how long it was: ``abbreviate("x" * 10**6)`` is
    99 ``x``, then ``… (1000000 characters)``.

    Args:
        text: The input (converted with ``str``).
        limit: Largest number of input characters kept (≥ 1).

    Returns:
        ``text`` unchanged when short enough, else its first ``limit − 1`` characters,
        ``…`` and the original length.
    """
    out = str(text)
    if len(out) <= limit:
        return out
    return f"{out[:max(limit - 1, 0)]}… ({len(out)} characters)"
