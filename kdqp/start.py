"""The start configuration of a plan: given joint values refined, or inverse kinematics."""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np

from kdqp.ik import solve_ik
from kdqp.se3 import Array
from kdqp.system import System


def start_configuration(system: System, q0: Sequence[Array | None]) -> Array:
    """Joint values of every robot at the first sample, concatenated (n_joints,).

    Args:
        system: The system.
        q0: Per robot, a given start (already checked by :mod:`kdqp.compile`: within the
            limits and closing the task within its tolerance) or ``None``.

    Returns:
        A given start refined to full precision, or one solved by inverse kinematics
        within the limits.

    Raises:
        UnreachableError: no start within the limits reaches the task (field
            ``robots[i].q0``).
    """
    desired = system.desired_tools(system.start, system.initial_free())
    out = []
    for i, (robot, given) in enumerate(zip(system.robots, q0, strict=True)):
        field = f"robots[{i}].q0"
        if given is not None:
            q = solve_ik(robot, desired[i], rows=system.rows, seed=given, attempts=1,
                         field=field)
        else:
            q = solve_ik(robot, desired[i], rows=system.rows, field=field)
        out.append(q)
    return np.concatenate(out)
