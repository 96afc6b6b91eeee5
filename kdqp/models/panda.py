"""Franka Emika Panda (FER), 7 DOF, with the Franka Hand.

Sources of every figure:

* **Kinematics**: the modified (Craig) DH table of Franka's "Robot and interface
  specifications" (frankaemika.github.io/docs/control_parameters.html), in metres::

      joint   a        d       α
      1       0        0.333   0
      2       0        0       −π/2
      3       0        0.316   π/2
      4       0.0825   0       π/2
      5      −0.0825   0.384   −π/2
      6       0        0       π/2
      7       0.088    0       π/2
      flange  0        0.107   0

  The link frames of Franka's URDF (``franka_description``) are these DH frames, so
  the model matches ``panda.urdf`` (``panda_link0`` → ``panda_link8`` / the hand TCP).
* **Position limits** [rad] (same page): q_max = (2.8973, 1.7628, 2.8973, −0.0698,
  2.8973, 3.7525, 2.8973), q_min = (−2.8973, −1.7628, −2.8973, −3.0718, −2.8973,
  −0.0175, −2.8973).
* **Speed limits** [rad/s] (same page): 2.1750 for joints 1–4, 2.6100 for joints 5–7.
* **Franka Hand TCP** (Franka Hand product manual and ``franka_description``): the hand
  frame is the flange turned by −π/4 about z; the TCP lies 0.1034 m along its z axis.
* **Collision capsules**: the coarse collision model of ``franka_ros``
  (``panda_collision.urdf`` in ``example-robot-data``), whose every part is a cylinder
  with two spheres of its radius on its end faces, i.e. a capsule; kdqp ships them as
  capsules in the link (DH) frames.
"""

from __future__ import annotations

import math

import numpy as np

from kdqp.models.dh import DHRow, dh_frames, from_dh
from kdqp.models.urdf import rpy_matrix
from kdqp.schemas import LinkShape, Pose, RobotSpec
from kdqp.se3 import Array

PI_2 = math.pi / 2.0
#: Modified DH rows (a_{i−1} [m], α_{i−1} [rad], d_i [m]).
DH_MODIFIED = [(0.0, 0.0, 0.333), (0.0, -PI_2, 0.0), (0.0, PI_2, 0.316), (0.0825, PI_2, 0.0),
               (-0.0825, -PI_2, 0.384), (0.0, PI_2, 0.0), (0.088, PI_2, 0.0)]
#: Flange offset along z of frame 7 [m].
FLANGE = 0.107
#: TCP of the Franka Hand along the hand z axis [m], and the hand's turn about z [rad].
HAND_TCP = 0.1034
HAND_YAW = -math.pi / 4.0
Q_MIN = (-2.8973, -1.7628, -2.8973, -3.0718, -2.8973, -0.0175, -2.8973)
Q_MAX = (2.8973, 1.7628, 2.8973, -0.0698, 2.8973, 3.7525, 2.8973)
QD_MAX = (2.1750, 2.1750, 2.1750, 2.1750, 2.6100, 2.6100, 2.6100)
#: Franka's published joint acceleration [rad/s²] and jerk [rad/s³] limits.
QDD_MAX = (15.0, 7.5, 10.0, 12.5, 15.0, 20.0, 20.0)
QDDD_MAX = (7500.0, 3750.0, 5000.0, 6250.0, 7500.0, 10000.0, 10000.0)
#: A comfortable configuration inside the limits (Franka's "ready" pose) [rad].
Q_READY = (0.0, -math.pi / 4.0, 0.0, -3.0 * math.pi / 4.0, 0.0, math.pi / 2.0, math.pi / 4.0)

#: Capsules (link index 0..7 or 8 for the hand, xyz [m], rpy [rad], radius [m], length
#: [m]) in the link frames, from franka_ros' coarse collision model.
CAPSULES: list[tuple[int, tuple[float, float, float], tuple[float, float, float], float, float]] = [
    (0, (-0.075, 0.0, 0.06), (0.0, PI_2, 0.0), 0.09, 0.03),
    (1, (0.0, 0.0, -0.1915), (0.0, 0.0, 0.0), 0.09, 0.283),
    (2, (0.0, 0.0, 0.0), (0.0, 0.0, 0.0), 0.09, 0.12),
    (3, (0.0, 0.0, -0.145), (0.0, 0.0, 0.0), 0.09, 0.15),
    (4, (0.0, 0.0, 0.0), (0.0, 0.0, 0.0), 0.09, 0.12),
    (5, (0.0, 0.0, -0.26), (0.0, 0.0, 0.0), 0.09, 0.1),
    (5, (0.0, 0.08, -0.13), (0.0, 0.0, 0.08), 0.055, 0.14),
    (6, (0.0, 0.0, -0.03), (0.0, 0.0, 0.0), 0.08, 0.08),
    (7, (0.0, 0.0, 0.01), (0.0, 0.0, 0.0), 0.07, 0.14),
    (7, (0.04, 0.04, 0.09), (1.57, 0.0, -0.785), 0.045, 0.01),
    (8, (0.0, 0.0, 0.03), (1.57, 0.0, 0.0), 0.05, 0.15),
]


def _pose(xyz: tuple[float, float, float], rpy: tuple[float, float, float]) -> Array:
    out = np.eye(4)
    out[:3, :3] = rpy_matrix(rpy)
    out[:3, 3] = xyz
    return out


def flange_to_tcp() -> Array:
    """TCP of the Franka Hand in the flange frame (4×4)."""
    out = _pose((0.0, 0.0, 0.0), (0.0, 0.0, HAND_YAW))
    out[:3, 3] = [0.0, 0.0, HAND_TCP]
    return out


def panda(name: str = "panda", base: Pose | None = None, *, hand: bool = True,
          collision: bool = True) -> RobotSpec:
    """The Franka Emika Panda as a request fragment.

    Args:
        name: Robot name.
        base: Base (``panda_link0``) pose in the world; identity by default.
        hand: Tool frame at the Franka Hand TCP (``panda_hand_tcp``) if true, else at
            the flange (``panda_link8``); the hand capsule is included only with it.
        collision: Whether to include the collision capsules.

    Returns:
        A 7-joint :class:`~kdqp.schemas.RobotSpec` with joints ``panda_joint1..7``, with
        Franka's position, speed, acceleration and jerk limits.
    """
    rows = [DHRow(a=a, alpha=alpha, d=d, lower=lo, upper=hi, max_velocity=v,
                  name=f"panda_joint{i + 1}")
            for i, ((a, alpha, d), lo, hi, v) in enumerate(zip(DH_MODIFIED, Q_MIN, Q_MAX,
                                                               QD_MAX, strict=True))]
    flange = np.eye(4)
    flange[2, 3] = FLANGE
    tool = flange @ flange_to_tcp() if hand else flange
    frames = dh_frames(rows, "modified")
    frames.append(frames[7] @ flange @ _pose((0.0, 0.0, 0.0), (0.0, 0.0, HAND_YAW)))
    links = []
    if collision:
        count: dict[int, int] = {}
        for link, xyz, rpy, radius, length in CAPSULES:
            if link == 8 and not hand:
                continue
            label = "panda_hand" if link == 8 else f"panda_link{link}"
            k = count.get(link, 0)
            count[link] = k + 1
            links.append(LinkShape(
                name=label if k == 0 else f"{label}:{k}", after_joint=min(link, 7) - 1,
                shape={"type": "capsule", "radius": radius, "length": length},
                pose=Pose.from_matrix(frames[link] @ _pose(xyz, rpy))))
    spec = from_dh(rows, "modified", name=name, base=base, tool=tool, links=links)
    joints = [j.model_copy(update={"max_acceleration": a, "max_jerk": jerk})
              for j, a, jerk in zip(spec.joints, QDD_MAX, QDDD_MAX, strict=True)]
    return spec.model_copy(update={"joints": joints})
