"""Shipped models: registry, published figures, FK against URDFs of the same robots."""

from __future__ import annotations

import math
from importlib.metadata import distribution
from pathlib import Path

import numpy as np
import pinocchio as pin
import pytest

from kdqp.compile import robot_from_spec
from kdqp.errors import RequestError
from kdqp.models import MODELS, from_urdf, load, names
from kdqp.models.iiwa import iiwa7
from kdqp.models.panda import panda
from kdqp.schemas import RobotSpec
from kdqp.se3 import adjoint, inverse

ROBOTS = Path(str(distribution("example-robot-data").locate_file(
    "cmeel.prefix/share/example-robot-data/robots")))
PANDA = ROBOTS / "panda_description/urdf/panda.urdf"
PANDA_COLLISION = ROBOTS / "panda_description/urdf/panda_collision.urdf"
CONFIGS = 100
TOL = 1e-10

#: The LBR iiwa 7 R800 as a kinematic URDF, transcribed by kdqp from KUKA's dimension
#: drawing (axis heights 0.340, 0.740, 1.140 m, flange at 1.266 m; joint directions
#: z, y, z, −y, z, y, z at the straight-up configuration). Not a DH parametrisation.
IIWA7_URDF = """<robot name="iiwa7_drawing">
  <link name="base"/><link name="l1"/><link name="l2"/><link name="l3"/><link name="l4"/>
  <link name="l5"/><link name="l6"/><link name="l7"/><link name="flange"/>
  <joint name="a1" type="revolute"><parent link="base"/><child link="l1"/>
    <origin xyz="0 0 0.1575"/><axis xyz="0 0 1"/>
    <limit lower="-2.9671" upper="2.9671" velocity="1.71" effort="176"/></joint>
  <joint name="a2" type="revolute"><parent link="l1"/><child link="l2"/>
    <origin xyz="0 0 0.1825"/><axis xyz="0 1 0"/>
    <limit lower="-2.0944" upper="2.0944" velocity="1.71" effort="176"/></joint>
  <joint name="a3" type="revolute"><parent link="l2"/><child link="l3"/>
    <origin xyz="0 0 0.2045"/><axis xyz="0 0 1"/>
    <limit lower="-2.9671" upper="2.9671" velocity="1.75" effort="110"/></joint>
  <joint name="a4" type="revolute"><parent link="l3"/><child link="l4"/>
    <origin xyz="0 0 0.1955"/><axis xyz="0 -1 0"/>
    <limit lower="-2.0944" upper="2.0944" velocity="2.27" effort="110"/></joint>
  <joint name="a5" type="revolute"><parent link="l4"/><child link="l5"/>
    <origin xyz="0 0 0.1845"/><axis xyz="0 0 1"/>
    <limit lower="-2.9671" upper="2.9671" velocity="2.44" effort="110"/></joint>
  <joint name="a6" type="revolute"><parent link="l5"/><child link="l6"/>
    <origin xyz="0 0 0.2155"/><axis xyz="0 1 0"/>
    <limit lower="-2.0944" upper="2.0944" velocity="3.14" effort="40"/></joint>
  <joint name="a7" type="revolute"><parent link="l6"/><child link="l7"/>
    <origin xyz="0 0 0.081"/><axis xyz="0 0 1"/>
    <limit lower="-3.0543" upper="3.0543" velocity="3.14" effort="40"/></joint>
  <joint name="a7_flange" type="fixed"><parent link="l7"/><child link="flange"/>
    <origin xyz="0 0 0.045"/></joint>
</robot>"""


def pin_compare(spec: RobotSpec, text: str, base: str, tool: str, seed: int,
                names_in_urdf: list[str] | None = None) -> None:
    """Tool pose and screws of ``spec`` against Pinocchio on ``text`` at random q."""
    model = pin.buildModelFromXML(text)
    data = model.createData()
    robot = robot_from_spec(spec, "robots[0]")
    joint_names = names_in_urdf or [j.name for j in spec.joints]
    ids = [model.getJointId(n) for n in joint_names]
    assert all(i < model.njoints for i in ids)
    fid, bid = model.getFrameId(tool), model.getFrameId(base)
    rng = np.random.default_rng(seed)
    lo = np.array([j.lower for j in spec.joints], dtype=float)
    hi = np.array([j.upper for j in spec.joints], dtype=float)
    for _ in range(CONFIGS):
        q = rng.uniform(lo, hi)
        qp = pin.neutral(model)
        for value, jid in zip(q, ids, strict=True):
            qp[model.joints[jid].idx_q] = value
        pin.computeJointJacobians(model, data, qp)
        pin.updateFramePlacements(model, data)
        jac = pin.getFrameJacobian(model, data, fid, pin.ReferenceFrame.WORLD)
        cols = [model.joints[i].idx_v for i in ids]
        base_in_world = data.oMf[bid].homogeneous
        ref_tool = inverse(base_in_world) @ data.oMf[fid].homogeneous
        ref_screws = adjoint(inverse(base_in_world)) @ np.vstack([jac[3:, cols], jac[:3, cols]])
        tool_k, screws_k = robot.kinematics(q)
        assert np.abs(tool_k - ref_tool).max() < TOL
        assert np.abs(screws_k - ref_screws).max() < TOL


def test_registry() -> None:
    assert {"roboturb", "panda", "iiwa7"} <= set(names())
    for name in ("panda", "iiwa7"):
        spec = load(name)
        assert isinstance(spec, RobotSpec) and spec.name == name and len(spec.joints) == 7
        assert RobotSpec.model_validate(spec.model_dump()) == spec
        assert MODELS[name](name="left").name == "left"
    with pytest.raises(RequestError) as info:
        load("ur5e")
    assert info.value.field == "model"


@pytest.mark.parametrize("hand", [True, False])
def test_panda_fk_against_franka_urdf(hand: bool) -> None:
    """The DH-built Panda against franka_description's panda.urdf (example-robot-data)."""
    tool = "panda_hand_tcp" if hand else "panda_link8"
    pin_compare(panda(hand=hand), PANDA.read_text(), "panda_link0", tool, seed=int(hand))


def test_panda_limits_match_urdf() -> None:
    ours = panda()
    theirs = from_urdf(PANDA.read_text(), "panda_link0", "panda_link8")
    for a, b in zip(ours.joints, theirs.joints, strict=True):
        assert (a.name, a.lower, a.upper, a.max_velocity) == (b.name, b.lower, b.upper,
                                                                b.max_velocity)


def test_panda_capsules_are_franka_ros_collision_model() -> None:
    """Each capsule = a cylinder of panda_collision.urdf plus its two end spheres, moving
    with the same body (checked at random q against Pinocchio's geometry placements)."""
    text = PANDA_COLLISION.read_text()
    model = pin.buildModelFromXML(text)
    geom = pin.buildGeomFromUrdfString(model, text, pin.GeometryType.COLLISION)
    data, gdata = model.createData(), geom.createData()
    spec = panda(hand=True)
    robot = robot_from_spec(spec, "r")
    cylinders = [g for g in geom.geometryObjects
                 if type(g.geometry).__name__ == "Cylinder" and "finger" not in g.name]
    spheres = [g for g in geom.geometryObjects
               if type(g.geometry).__name__ == "Sphere" and "finger" not in g.name]
    assert len(spec.links) == len(cylinders) == 11
    rng = np.random.default_rng(7)
    for _ in range(20):
        q = rng.uniform(np.array([j.lower for j in spec.joints], dtype=float),
                        np.array([j.upper for j in spec.joints], dtype=float))
        qp = pin.neutral(model)
        qp[:7] = q
        pin.updateGeometryPlacements(model, data, geom, gdata, qp)
        _, _, bodies = robot.kinematics_with_bodies(q)
        for shape, cyl in zip(spec.links, cylinders, strict=True):
            pose = bodies[shape.after_joint + 1] @ shape.pose.matrix()
            ref = gdata.oMg[geom.getGeometryId(cyl.name)].homogeneous
            assert np.abs(pose - ref).max() < TOL, shape.name
            assert shape.shape.type == "capsule"
            assert shape.shape.radius == pytest.approx(cyl.geometry.radius)
            half = shape.shape.length / 2.0
            assert half == pytest.approx(cyl.geometry.halfLength)
            for end in (-half, half):
                centre = pose[:3, :3] @ [0.0, 0.0, end] + pose[:3, 3]
                hits = [s for s in spheres
                        if np.allclose(gdata.oMg[geom.getGeometryId(s.name)].translation,
                                       centre, atol=1e-4)  # rpy 1.57 for π/2: 6e-5 m
                        and s.geometry.radius == pytest.approx(shape.shape.radius)]
                assert hits, (shape.name, end)


def test_iiwa7_published_figures() -> None:
    spec = iiwa7()
    deg = [math.degrees(j.upper) for j in spec.joints]  # type: ignore[arg-type]
    assert deg == pytest.approx([170, 120, 170, 120, 170, 120, 175])
    assert all(j.lower == -j.upper for j in spec.joints)  # type: ignore[operator]
    speeds = [math.degrees(j.max_velocity) for j in spec.joints]  # type: ignore[arg-type]
    assert speeds == pytest.approx([98, 98, 100, 130, 140, 180, 180])
    assert np.allclose(spec.tool.position, [0.0, 0.0, 0.34 + 0.4 + 0.4 + 0.126])
    assert np.allclose(spec.tool.quat_xyzw, [0.0, 0.0, 0.0, 1.0])


def test_iiwa7_dh_against_drawing_urdf() -> None:
    """The standard-DH iiwa against a URDF written from KUKA's dimension drawing.

    example-robot-data 6.0 ships no iiwa; this URDF is kdqp's transcription (a
    different parametrisation: joint heights and axis directions, not DH)."""
    spec = iiwa7()
    urdf_spec = from_urdf(IIWA7_URDF, "base", "flange")
    assert [j.upper for j in urdf_spec.joints] == pytest.approx(
        [j.upper for j in spec.joints], abs=1e-4)
    pin_compare(spec, IIWA7_URDF, "base", "flange", seed=3,
                names_in_urdf=[f"a{i}" for i in range(1, 8)])


def test_iiwa7_capsules_enclose_the_joint_centres() -> None:
    """Sized to the links: every joint centre at q = 0 lies inside a capsule of a body it
    joins, and the capsules stay within the 1.266 m arm (plus their radius)."""
    spec = iiwa7()
    heights = [0.0, 0.34, 0.34, 0.74, 0.74, 1.14, 1.14, 1.266]  # joint centres (and flange)
    for i, z in enumerate(heights[:7]):
        inside = []
        for s in spec.links:
            if s.after_joint not in (i - 1, i):
                continue
            assert s.shape.type == "capsule"
            c = s.pose.position[2]
            half = s.shape.length / 2.0
            gap = max(abs(z - c) - half, 0.0)
            inside.append(gap <= s.shape.radius)
        assert any(inside), i
    for s in spec.links:
        assert s.shape.type == "capsule" and 0.04 <= s.shape.radius <= 0.11
        assert s.pose.position[2] + s.shape.length / 2.0 <= 1.266
