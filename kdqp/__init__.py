"""kdqp: redundancy resolution of cooperating robots by Kirchhoff–Davies networks and QPs.

Conventions (owned by :mod:`kdqp.se3`): SI units, twists ``[ω; v_O]``, quaternions
``[x, y, z, w]``.
"""

from __future__ import annotations

from typing import TYPE_CHECKING, Any

from kdqp.api import plan, run_problem
from kdqp.batch import BatchResult, batch
from kdqp.compile import PlanProblem, RequestLimits, compile_request
from kdqp.controller import Controller, Tick
from kdqp.diagnostics import clearance_along
from kdqp.errors import (
    InfeasibleError,
    JointLimitError,
    KdqpError,
    LimitError,
    RequestError,
    SolverError,
    UnreachableError,
)
from kdqp.kinematics_api import fk, ik
from kdqp.robot import Joint, JointType, Robot
from kdqp.schemas import PlanRequest, PlanResult, parse_request

__version__ = "0.1.0"

if TYPE_CHECKING:
    from kdqp.client import AsyncClient, Client

__all__ = [
    "AsyncClient",
    "BatchResult",
    "Client",
    "Controller",
    "InfeasibleError",
    "Joint",
    "JointLimitError",
    "JointType",
    "KdqpError",
    "LimitError",
    "PlanProblem",
    "PlanRequest",
    "PlanResult",
    "RequestError",
    "RequestLimits",
    "Robot",
    "SolverError",
    "Tick",
    "UnreachableError",
    "__version__",
    "batch",
    "clearance_along",
    "compile_request",
    "fk",
    "ik",
    "parse_request",
    "plan",
    "run_problem",
]


def __getattr__(name: str) -> Any:
    """Load the HTTP client lazily (it needs httpx)."""
    if name in ("Client", "AsyncClient"):
        from kdqp import client

        return getattr(client, name)
    raise AttributeError(f"module 'kdqp' has no attribute {name!r}")
