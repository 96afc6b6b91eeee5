"""Shared pieces of the benchmarks against other IK libraries (pink, PlaCo, mink).

* :func:`panda_urdf`: Franka's ``panda.urdf`` shipped by example-robot-data.
* :func:`pandas_urdf`: one URDF holding several Pandas, each placed by its base pose in
  the world, with the fingers welded (7 joints per arm), no meshes (so MuJoCo loads it
  as is) and kdqp's Panda limits (:mod:`kdqp.models.panda`) written into its joints, so
  every library sees the same kinematics and the same position and speed limits.

Names in the combined URDF: ``{arm}_{name}`` for every link and joint of arm ``arm``
(e.g. ``left_panda_joint3``, ``left_panda_hand_tcp``), under one root link ``world_root``.
"""

from __future__ import annotations

import copy
import xml.etree.ElementTree as ET
from importlib.metadata import distribution
from pathlib import Path

import numpy as np
from scipy.spatial.transform import Rotation

from kdqp.models.panda import Q_MAX, Q_MIN, QD_MAX
from kdqp.se3 import Array

#: The Franka Hand TCP frame of Franka's URDF.
TOOL_FRAME = "panda_hand_tcp"
#: The root link of a combined URDF (world frame).
ROOT_LINK = "world_root"
#: The seven arm joints of one Panda, in kdqp's order.
ARM_JOINTS = tuple(f"panda_joint{i + 1}" for i in range(7))


def panda_urdf() -> Path:
    """Franka's panda.urdf shipped by example-robot-data."""
    root = distribution("example-robot-data").locate_file(
        "cmeel.prefix/share/example-robot-data/robots")
    return Path(str(root)) / "panda_description/urdf/panda.urdf"


def _origin(pose: Array) -> dict[str, str]:
    """URDF ``<origin>`` attributes of a 4×4 pose (rpy: fixed-axis x, y, z)."""
    rpy = Rotation.from_matrix(pose[:3, :3]).as_euler("xyz")
    return {"xyz": " ".join(repr(float(v)) for v in pose[:3, 3]),
            "rpy": " ".join(repr(float(v)) for v in rpy)}


def _arm_elements(template: ET.Element, arm: str) -> list[ET.Element]:
    """One arm's links and joints, renamed ``{arm}_…``, fingers welded, no geometry,
    kdqp's limits on the seven arm joints."""
    out = []
    for element in template:
        if element.tag not in ("link", "joint"):
            continue
        e = copy.deepcopy(element)
        e.set("name", f"{arm}_{e.get('name')}")
        if e.tag == "link":
            for geometry in e.findall("visual") + e.findall("collision"):
                e.remove(geometry)
        else:
            for ref in ("parent", "child"):
                node = e.find(ref)
                assert node is not None
                node.set("link", f"{arm}_{node.get('link')}")
            name = element.get("name", "")
            if name in ARM_JOINTS:
                j = ARM_JOINTS.index(name)
                limit = e.find("limit")
                assert limit is not None
                limit.set("lower", repr(Q_MIN[j]))
                limit.set("upper", repr(Q_MAX[j]))
                limit.set("velocity", repr(QD_MAX[j]))
            elif e.get("type") != "fixed":  # the fingers: welded at zero opening
                e.set("type", "fixed")
                for tag in ("axis", "limit", "mimic", "dynamics", "safety_controller"):
                    for node in e.findall(tag):
                        e.remove(node)
        out.append(e)
    return out


def pandas_urdf(bases: dict[str, Array]) -> str:
    """A URDF of several Pandas standing at the given base poses.

    Args:
        bases: Arm name → pose of its ``panda_link0`` in the world (4×4).

    Returns:
        The URDF text (module docstring for the names); it also carries MuJoCo's
        ``<compiler fusestatic="false">`` so MuJoCo keeps the TCP frames as bodies.
    """
    template = ET.parse(panda_urdf()).getroot()
    robot = ET.Element("robot", {"name": "pandas"})
    mujoco = ET.SubElement(robot, "mujoco")
    ET.SubElement(mujoco, "compiler", {"fusestatic": "false", "discardvisual": "true"})
    ET.SubElement(robot, "link", {"name": ROOT_LINK})
    for arm, base in bases.items():
        joint = ET.SubElement(robot, "joint", {"name": f"{arm}_base_joint", "type": "fixed"})
        ET.SubElement(joint, "origin", _origin(np.asarray(base, dtype=float)))
        ET.SubElement(joint, "parent", {"link": ROOT_LINK})
        ET.SubElement(joint, "child", {"link": f"{arm}_panda_link0"})
        robot.extend(_arm_elements(template, arm))
    return ET.tostring(robot, encoding="unicode")


def joint_names(arms: list[str]) -> list[str]:
    """The combined URDF's joint names in kdqp's order (arm by arm, joints 1–7)."""
    return [f"{arm}_{j}" for arm in arms for j in ARM_JOINTS]
