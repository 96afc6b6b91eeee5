"""KUKA LBR iiwa 7 R800, 7 DOF, tool frame at the media flange.

Sources of every figure:

* **Kinematics**: KUKA's dimension drawing of the LBR iiwa 7 R800 (spec sheet "LBR iiwa",
  KUKA Roboter GmbH): shoulder height 0.340 m (A1 to A2), upper arm 0.400 m (A2 to A4),
  forearm 0.400 m (A4 to A6), A6 to flange 0.126 m; all link offsets a_i are zero. As a
  standard DH table (as used by e.g. the ``iiwa_stack`` and Drake models)::

      joint   a    d       α
      1       0    0.340   −π/2
      2       0    0       π/2
      3       0    0.400   π/2
      4       0    0       −π/2
      5       0    0.400   −π/2
      6       0    0       π/2
      7       0    0.126   0

  At ``q = 0`` the arm stands straight up along the base z axis.
* **Position limits** (same spec sheet): A1, A3, A5 ±170°; A2, A4, A6 ±120°; A7 ±175°.
* **Speed limits** (same spec sheet, iiwa 7 R800): A1 98°/s, A2 98°/s, A3 100°/s,
  A4 130°/s, A5 140°/s, A6 180°/s, A7 180°/s.
* **Collision capsules**: an approximate envelope estimated by kdqp (not a KUKA
  collision model): one capsule per link along the segment between consecutive joint
  centres, radii 0.10 m (base) to 0.05 m (flange).
"""

from __future__ import annotations

import math

import numpy as np

from kdqp.models.dh import DHRow, from_dh
from kdqp.schemas import LinkShape, Pose, RobotSpec

PI_2 = math.pi / 2.0
D1, D3, D5, D7 = 0.340, 0.400, 0.400, 0.126
#: Standard DH rows (a [m], α [rad], d [m]).
DH_STANDARD = [(0.0, -PI_2, D1), (0.0, PI_2, 0.0), (0.0, PI_2, D3), (0.0, -PI_2, 0.0),
               (0.0, -PI_2, D5), (0.0, PI_2, 0.0), (0.0, 0.0, D7)]
Q_MAX_DEG = (170.0, 120.0, 170.0, 120.0, 170.0, 120.0, 175.0)
QD_MAX_DEG = (98.0, 98.0, 100.0, 130.0, 140.0, 180.0, 180.0)
#: A comfortable configuration inside the limits [rad].
Q_READY = (0.0, math.pi / 6.0, 0.0, -math.pi / 2.0, 0.0, math.pi / 3.0, 0.0)
#: Capsules on the straight arm at q = 0: (moving joint index, z from [m], z to [m], radius [m]).
#: The base capsule ends 0.04 m below the upper arm's (0.34 − 0.12 − 0.10 − 0.08): the
#: upper arm's capsule starts on joint 2's axis, so that gap holds at every q2, clear of
#: the default safety distance (0.01 m).
CAPSULES = [(-1, 0.0, 0.12, 0.10), (0, 0.17, 0.34, 0.08), (1, 0.34, 0.55, 0.08),
            (2, 0.57, 0.74, 0.075), (3, 0.74, 0.95, 0.075), (4, 0.97, 1.14, 0.07),
            (5, 1.14, 1.18, 0.07), (6, 1.20, 1.266, 0.05)]


def iiwa7(name: str = "iiwa7", base: Pose | None = None, *,
          collision: bool = True) -> RobotSpec:
    """The KUKA LBR iiwa 7 R800 as a request fragment.

    Args:
        name: Robot name.
        base: Base pose in the world; identity by default.
        collision: Whether to include the collision capsules.

    Returns:
        A 7-joint :class:`~kdqp.schemas.RobotSpec` (joints ``iiwa_joint_1..7``), tool
        frame at the flange.
    """
    rows = [DHRow(a=a, alpha=alpha, d=d, lower=-math.radians(lim), upper=math.radians(lim),
                  max_velocity=math.radians(v), name=f"iiwa_joint_{i + 1}")
            for i, ((a, alpha, d), lim, v) in enumerate(zip(DH_STANDARD, Q_MAX_DEG,
                                                            QD_MAX_DEG, strict=True))]
    links = []
    if collision:
        for k, (joint, z0, z1, radius) in enumerate(CAPSULES):
            links.append(LinkShape(
                name=f"iiwa_link_{k}", after_joint=joint,
                shape={"type": "capsule", "radius": radius, "length": z1 - z0},
                pose=Pose(position=[0.0, 0.0, 0.5 * (z0 + z1)])))
    return from_dh(rows, "standard", name=name, base=base, tool=np.eye(4), links=links)
