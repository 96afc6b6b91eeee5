"""The Roboturb of the seed paper (Table 1).

The paper prints ``a1 = 0.150 mm, a2 = 0.300 mm, a3 = 0.300 mm, d4 = 0.089 mm``; those are
metres for a turbine-blade welding robot, and kdqp reads them so. Table 1 lists joints 1
and 2 on the same axis ``(0, −1, 0)`` through the origin: kdqp reads joint 1 as the
**prismatic rail** along that axis and joint 2 as a revolute joint about it (Figure 3 of
the paper shows the robot riding a rail). The tool frame sits where the last two axes
meet, ``(a1 + a2 + a3, 0, −d4)``, with the base orientation. The paper gives no limits;
kdqp uses ±1 m for the rail, ±π for the revolute joints, 0.5 m/s and 2 rad/s.
"""

from __future__ import annotations

import math

from kdqp.schemas import JointSpec, Pose, RobotSpec

A1, A2, A3, D4 = 0.150, 0.300, 0.300, 0.089


def roboturb(name: str = "roboturb", base: Pose | None = None, *, a1: float = A1,
             a2: float = A2, a3: float = A3, d4: float = D4) -> RobotSpec:
    """The Roboturb as a request fragment.

    Args:
        name: Robot name.
        base: Base pose in the world (identity by default).
        a1: Link length [m].
        a2: Link length [m].
        a3: Link length [m].
        d4: Offset [m].

    Returns:
        A 7-joint :class:`~kdqp.schemas.RobotSpec`.
    """
    x3, x5 = a1 + a2, a1 + a2 + a3
    pi = math.pi
    table = [
        ("prismatic", (0.0, -1.0, 0.0), (0.0, 0.0, 0.0), 1.0, 0.5),
        ("revolute", (0.0, -1.0, 0.0), (0.0, 0.0, 0.0), pi, 2.0),
        ("revolute", (0.0, 0.0, 1.0), (a1, 0.0, 0.0), pi, 2.0),
        ("revolute", (0.0, 0.0, 1.0), (x3, 0.0, 0.0), pi, 2.0),
        ("revolute", (1.0, 0.0, 0.0), (x3, 0.0, -d4), pi, 2.0),
        ("revolute", (0.0, 0.0, 1.0), (x5, 0.0, -d4), pi, 2.0),
        ("revolute", (1.0, 0.0, 0.0), (x5, 0.0, -d4), pi, 2.0),
    ]
    joints = [JointSpec(type=kind, axis=list(axis), point=list(point),
                        lower=-lim, upper=lim, max_velocity=vmax, name=f"j{i + 1}")
              for i, (kind, axis, point, lim, vmax) in enumerate(table)]
    return RobotSpec(name=name, base=base or Pose(), joints=joints,
                     tool=Pose(position=[x5, 0.0, -d4]))
