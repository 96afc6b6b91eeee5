"""URDF import against Pinocchio on URDFs kdqp did not write (example-robot-data).

Pinocchio's ``getFrameJacobian(..., WORLD)`` is the spatial Jacobian at the world origin
in ``[v; ω]`` order, so kdqp's current screws ``[ω; v_O]`` are its rows swapped.
"""

from __future__ import annotations

from importlib.metadata import distribution
from pathlib import Path
from typing import Any

import numpy as np
import pinocchio as pin
import pytest
from scipy.spatial import ConvexHull

from kdqp.compile import robot_from_spec
from kdqp.errors import RequestError
from kdqp.models import from_urdf, load_urdf
from kdqp.models.urdf import MAX_URDF_BYTES, URDFError
from kdqp.robot import Robot
from kdqp.schemas import RobotSpec
from kdqp.se3 import adjoint, inverse

ROBOTS = Path(str(distribution("example-robot-data").locate_file(
    "cmeel.prefix/share/example-robot-data/robots")))
PANDA = ROBOTS / "panda_description/urdf/panda.urdf"
PANDA_COLLISION = ROBOTS / "panda_description/urdf/panda_collision.urdf"
UR5 = ROBOTS / "ur_description/urdf/ur5_robot.urdf"
XARM7 = ROBOTS / "xarm_description/urdf/xarm7.urdf"
CONFIGS = 100
TOL = 1e-10


def pin_q(model: pin.Model, spec: RobotSpec, q: np.ndarray) -> np.ndarray:
    """Pinocchio configuration with the chain joints of ``spec`` at ``q``, others neutral."""
    out = pin.neutral(model)
    for value, joint in zip(q, spec.joints, strict=True):
        jm = model.joints[model.getJointId(joint.name)]
        if jm.nq == 2:  # continuous: (cos, sin)
            out[jm.idx_q:jm.idx_q + 2] = [np.cos(value), np.sin(value)]
        else:
            out[jm.idx_q] = value
    return out


def pinocchio_reference(model: pin.Model, data: pin.Data, spec: RobotSpec, base: str,
                        tool: str, q: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Tool pose in the base-link frame and screws ``[ω; v_O]`` in that frame (Pinocchio)."""
    qp = pin_q(model, spec, q)
    pin.computeJointJacobians(model, data, qp)
    pin.updateFramePlacements(model, data)
    fid, bid = model.getFrameId(tool), model.getFrameId(base)
    assert fid < model.nframes and bid < model.nframes
    jac = pin.getFrameJacobian(model, data, fid, pin.ReferenceFrame.WORLD)
    cols = [model.joints[model.getJointId(j.name)].idx_v for j in spec.joints]
    spatial = np.vstack([jac[3:, cols], jac[:3, cols]])  # [v; ω] -> [ω; v_O]
    base_in_world = data.oMf[bid].homogeneous
    tool_in_base = inverse(base_in_world) @ data.oMf[fid].homogeneous
    return tool_in_base, adjoint(inverse(base_in_world)) @ spatial


def compare(path: Path, base: str, tool: str, dof: int, seed: int = 0) -> float:
    text = path.read_text()
    spec = from_urdf(text, base, tool)
    assert len(spec.joints) == dof
    robot = robot_from_spec(spec, "robots[0]")
    model = pin.buildModelFromXML(text)
    data = model.createData()
    rng = np.random.default_rng(seed)
    lo = np.array([-np.pi if j.lower is None else max(j.lower, -np.pi) for j in spec.joints])
    hi = np.array([np.pi if j.upper is None else min(j.upper, np.pi) for j in spec.joints])
    worst = 0.0
    for _ in range(CONFIGS):
        q = rng.uniform(lo, hi)
        tool_ref, screws_ref = pinocchio_reference(model, data, spec, base, tool, q)
        tool_k, screws_k = robot.kinematics(q)
        worst = max(worst, float(np.abs(tool_k - tool_ref).max()),
                    float(np.abs(screws_k - screws_ref).max()))
        assert np.allclose(screws_k, screws_ref, atol=TOL, rtol=0.0)
    assert worst < TOL, worst
    return worst


def test_panda_against_pinocchio() -> None:
    compare(PANDA, "panda_link0", "panda_hand_tcp", 7)


def test_panda_subchain_against_pinocchio() -> None:
    """A chain not starting at the URDF root (base frame = panda_link2 at q = 0)."""
    compare(PANDA, "panda_link2", "panda_link7", 5, seed=1)


def test_ur5_against_pinocchio() -> None:
    """Starts at the 'world' root through a fixed joint; tool0 through a fixed joint."""
    compare(UR5, "world", "tool0", 6, seed=2)


def test_xarm7_against_pinocchio() -> None:
    spec = from_urdf(XARM7.read_text(), "link_base", "link7")
    assert len(spec.joints) == 7
    compare(XARM7, "link_base", "link7", 7, seed=3)


@pytest.mark.parametrize(("path", "base", "tool", "dof", "kinds"), [
    ("kinova_description/robots/kinova.urdf", "base", "j2s6s200_end_effector", 6,
     {"continuous", "revolute"}),
    ("z1_description/urdf/z1.urdf", "world", "gripperMover", 7, {"revolute"}),
    ("so_arm_description/urdf/so100.urdf", "base", "jaw", 6, {"revolute"}),
    ("baxter_description/urdf/baxter.urdf", "base", "left_gripper", 7, {"revolute"}),
    ("tiago_description/robots/tiago.urdf", "base_footprint", "arm_tool_link", 8,
     {"prismatic", "revolute"}),
    ("double_pendulum_description/urdf/double_pendulum.urdf", "base_link", "link2", 2,
     {"revolute"}),
])
def test_more_arms_against_pinocchio(path: str, base: str, tool: str, dof: int,
                                     kinds: set[str]) -> None:
    """Continuous joints (Kinova), a prismatic torso (TIAGo), deep trees (Baxter)."""
    import xml.etree.ElementTree as ET

    spec = from_urdf((ROBOTS / path).read_text(), base, tool)
    root = ET.fromstring((ROBOTS / path).read_text())
    urdf_types = {j.get("name"): j.get("type") for j in root.findall("joint")}
    assert {urdf_types[j.name] for j in spec.joints} == kinds
    compare(ROBOTS / path, base, tool, dof, seed=dof)


def test_exporter_zero_limits_mean_unspecified() -> None:
    """SolidWorks-style <limit lower="0" upper="0" velocity="0"/>: no limits, not a lock."""
    text = (ROBOTS / "double_pendulum_description/urdf/double_pendulum.urdf").read_text()
    for j in from_urdf(text, "base_link", "link2").joints:
        assert (j.lower, j.upper, j.max_velocity) == (None, None, None)
    # Absent lower/upper default to 0 (URDF specification): upper only → [0, upper].
    half = GOOD_JOINT.replace('lower="-1" ', "")
    (joint,) = from_urdf(f'<robot name="r"><link name="a"/><link name="b"/>{half}</robot>',
                         "a", "b").joints
    assert (joint.lower, joint.upper) == (0.0, 1.0)
    neg = GOOD_JOINT.replace('velocity="1"', 'velocity="-1"')
    err = _bad(f'<robot name="r"><link name="a"/><link name="b"/>{neg}</robot>')
    assert err.field == "urdf.joint[j]" and "negative" in err.reason


def test_limits_and_names_from_urdf() -> None:
    spec = from_urdf(PANDA.read_text(), "panda_link0", "panda_link8")
    assert [j.name for j in spec.joints] == [f"panda_joint{i}" for i in range(1, 8)]
    assert spec.joints[3].lower == -3.0718 and spec.joints[3].upper == -0.0698
    assert spec.joints[5].lower == -0.0175 and spec.joints[5].upper == 3.7525
    assert [j.max_velocity for j in spec.joints] == [2.175] * 4 + [2.61] * 3
    assert spec.name == "panda"
    assert from_urdf(PANDA.read_text(), "panda_link0", "panda_link8", name="left").name == "left"
    # The flange is 0.107 m beyond joint 7's frame (axis z of link 7).
    assert np.allclose(spec.tool.position, [0.088, 0.0, 0.333 + 0.316 + 0.384 - 0.107])


def test_request_fragment_round_trip() -> None:
    """The model dumps to a request fragment that validates and plans the same robot."""
    spec = from_urdf(PANDA.read_text(), "panda_link0", "panda_link8")
    again = RobotSpec.model_validate(spec.model_dump())
    q = np.linspace(-0.5, 0.5, 7)
    a, b = robot_from_spec(spec, "r"), robot_from_spec(again, "r")
    assert np.array_equal(a.kinematics(q)[0], b.kinematics(q)[0])
    # An inline URDF in a request entry resolves to the same joints.
    inline = RobotSpec.model_validate({"name": "p", "urdf": PANDA.read_text(),
                                       "base_link": "panda_link0", "tool_link": "panda_link8"})
    c = robot_from_spec(inline, "robots[0]")
    assert np.allclose(c.kinematics(q)[1], a.kinematics(q)[1], atol=1e-15)


def test_continuous_and_prismatic_joints() -> None:
    urdf = """<robot name="toy">
      <link name="a"/><link name="b"/><link name="c"/><link name="d"/>
      <joint name="spin" type="continuous"><parent link="a"/><child link="b"/>
        <origin xyz="0 0 0.5" rpy="0 1.5707963267948966 0"/><axis xyz="0 0 1"/>
        <limit lower="-1" upper="1" velocity="3.0" effort="1"/></joint>
      <joint name="slide" type="prismatic"><parent link="b"/><child link="c"/>
        <origin xyz="0.1 0 0"/><axis xyz="0 2 0"/>
        <limit lower="-0.2" upper="0.3" velocity="0.5" effort="1"/></joint>
      <joint name="tip" type="fixed"><parent link="c"/><child link="d"/>
        <origin xyz="0 0 0.25"/></joint>
    </robot>"""
    spec = from_urdf(urdf, "a", "d")
    spin, slide = spec.joints
    # A continuous joint has no position limits, even if <limit> states some.
    assert spin.type == "revolute" and spin.lower is None and spin.upper is None
    assert spin.max_velocity == 3.0
    assert np.allclose(spin.axis, [1.0, 0.0, 0.0]) and np.allclose(spin.point, [0, 0, 0.5])
    assert slide.type == "prismatic" and (slide.lower, slide.upper) == (-0.2, 0.3)
    assert np.allclose(slide.axis, [0.0, 1.0, 0.0])  # normalised
    model = pin.buildModelFromXML(urdf)
    data = model.createData()
    robot = robot_from_spec(spec, "r")
    rng = np.random.default_rng(4)
    for _ in range(CONFIGS):
        q = rng.uniform([-np.pi, -0.2], [np.pi, 0.3])
        tool_ref, screws_ref = pinocchio_reference(model, data, spec, "a", "d", q)
        tool_k, screws_k = robot.kinematics(q)
        assert np.abs(tool_k - tool_ref).max() < TOL
        assert np.abs(screws_k - screws_ref).max() < TOL


# ------------------------------------------------------------------------ collision shapes


def test_collision_primitives_move_like_pinocchio_geometry() -> None:
    """Every primitive of panda_collision.urdf rides on the right body at the right pose."""
    text = PANDA_COLLISION.read_text()
    spec = from_urdf(text, "panda_link0", "panda_hand")
    robot: Robot = robot_from_spec(spec, "r")
    model = pin.buildModelFromXML(text)
    geom = pin.buildGeomFromUrdfString(model, text, pin.GeometryType.COLLISION)
    data, gdata = model.createData(), geom.createData()
    # Fingers move on joints off the chain and are left out: 33 of 39 primitives.
    on_chain = [g for g in geom.geometryObjects if "finger" not in g.name]
    assert len(spec.links) == len(on_chain) == 33
    kinds = {type(g.geometry).__name__ for g in on_chain}
    assert kinds == {"Cylinder", "Sphere"}
    rng = np.random.default_rng(5)
    for _ in range(20):
        q = rng.uniform(-2.0, 2.0, 7)
        qp = pin_q(model, spec, q)
        pin.updateGeometryPlacements(model, data, geom, gdata, qp)
        base = data.oMf[model.getFrameId("panda_link0")].homogeneous
        _, _, bodies = robot.kinematics_with_bodies(q)
        for shape, g in zip(spec.links, on_chain, strict=True):
            gi = geom.getGeometryId(g.name)
            ref = inverse(base) @ gdata.oMg[gi].homogeneous
            ours = bodies[shape.after_joint + 1] @ shape.pose.matrix()
            assert np.abs(ours - ref).max() < TOL, shape.name
            if shape.shape.type == "sphere":
                assert shape.shape.radius == pytest.approx(g.geometry.radius)
            else:
                assert shape.shape.type == "cylinder"
                assert shape.shape.radius == pytest.approx(g.geometry.radius)
                assert shape.shape.length == pytest.approx(2.0 * g.geometry.halfLength)
    assert spec.links[0].after_joint == -1 and spec.links[-1].after_joint == 6


def test_box_collision_and_fixed_children() -> None:
    urdf = """<robot name="t"><link name="base"><collision><origin xyz="0 0 0.1"/>
      <geometry><box size="0.2 0.3 0.4"/></geometry></collision></link>
      <link name="l1"/><link name="deco"><collision><geometry><sphere radius="0.05"/>
      </geometry></collision></link><link name="tool"/>
      <joint name="j1" type="revolute"><parent link="base"/><child link="l1"/>
        <origin xyz="0 0 0.5"/><axis xyz="0 0 1"/>
        <limit lower="-1" upper="1" velocity="1" effort="1"/></joint>
      <joint name="f" type="fixed"><parent link="l1"/><child link="deco"/>
        <origin xyz="0.3 0 0"/></joint>
      <joint name="t" type="fixed"><parent link="l1"/><child link="tool"/>
        <origin xyz="0 0 0.2"/></joint></robot>"""
    spec = from_urdf(urdf, "base", "tool")
    assert [(s.name, s.after_joint, s.shape.type) for s in spec.links] == [
        ("base", -1, "box"), ("deco", 0, "sphere")]
    assert spec.links[0].shape.size == [0.2, 0.3, 0.4]  # type: ignore[union-attr]
    assert np.allclose(spec.links[1].pose.position, [0.3, 0.0, 0.5])
    assert from_urdf(urdf, "base", "tool", collision=False).links == []


def test_meshes_are_skipped_from_text_and_hulled_from_files() -> None:
    text = PANDA.read_text()
    assert from_urdf(text, "panda_link0", "panda_hand").links == []  # no file access
    spec = load_urdf(PANDA, "panda_link0", "panda_hand", max_hull_vertices=256,
                     package_dirs={"example-robot-data": ROBOTS.parent})
    assert [s.name for s in spec.links] == [f"panda_link{i}" for i in range(8)] + ["panda_hand"]
    import trimesh

    mesh: Any = trimesh.load(ROBOTS / "panda_description/meshes/collision/link3.stl", force="mesh")
    link3 = spec.links[3]
    assert link3.shape.type == "mesh" and link3.after_joint == 2
    ours = ConvexHull(np.asarray(link3.shape.vertices))
    ref = ConvexHull(np.asarray(mesh.vertices))
    assert ours.volume == pytest.approx(ref.volume, rel=1e-9)
    # Placed at link 3's frame at q = 0 (no collision origin on the Panda meshes).
    assert np.allclose(link3.pose.position, [0.0, 0.0, 0.333 + 0.316])


# ----------------------------------------------------------------------------- bad input

GOOD_JOINT = ('<joint name="j" type="revolute"><parent link="a"/><child link="b"/>'
              '<axis xyz="0 0 1"/><limit lower="-1" upper="1" velocity="1" effort="1"/></joint>')


def _bad(urdf: str, base: str = "a", tool: str = "b") -> RequestError:
    with pytest.raises(RequestError) as info:
        from_urdf(urdf, base, tool)
    assert isinstance(info.value, URDFError)
    return info.value


def test_not_xml() -> None:
    err = _bad("<robot name='x'><link name='a'></robot>")
    assert err.field == "urdf" and "well-formed" in err.reason
    assert _bad("<?xml version='1.0'?><model/>").field == "urdf"


def test_missing_links() -> None:
    err = _bad(f'<robot name="r"><link name="a"/>{GOOD_JOINT}</robot>')
    assert err.field == "urdf.joint[j]" and "'b'" in err.reason
    err = _bad(f'<robot name="r"><link name="a"/><link name="b"/>{GOOD_JOINT}</robot>',
               tool="nope")
    assert err.field == "tool_link" and "nope" in err.reason
    err = _bad(f'<robot name="r"><link name="a"/><link name="b"/>{GOOD_JOINT}</robot>',
               base="nope")
    assert err.field == "base_link"


def test_loop() -> None:
    loop = GOOD_JOINT.replace('name="j"', 'name="back"').replace(
        '<parent link="a"/><child link="b"/>', '<parent link="b"/><child link="a"/>')
    err = _bad(f'<robot name="r"><link name="a"/><link name="b"/>{GOOD_JOINT}{loop}</robot>')
    assert err.field == "urdf.joint[back]" and "loop" in err.reason
    two = GOOD_JOINT.replace('name="j"', 'name="j2"').replace('link="a"', 'link="c"')
    err = _bad(f'<robot name="r"><link name="a"/><link name="b"/><link name="c"/>'
               f'{GOOD_JOINT}{two}</robot>')
    assert err.field == "urdf.joint[j2]" and "loop" in err.reason


def test_mimic_joint_on_chain() -> None:
    err = _bad(PANDA.read_text(), base="panda_hand", tool="panda_rightfinger")
    assert err.field == "urdf.joint[panda_finger_joint2]" and "mimic" in err.reason
    # The same URDF is fine when the mimic joint is off the chain.
    assert len(from_urdf(PANDA.read_text(), "panda_hand", "panda_leftfinger").joints) == 1


def test_floating_and_planar_joints() -> None:
    for kind in ("floating", "planar"):
        urdf = GOOD_JOINT.replace('type="revolute"', f'type="{kind}"')
        err = _bad(f'<robot name="r"><link name="a"/><link name="b"/>{urdf}</robot>')
        assert err.field == "urdf.joint[j]" and kind in err.reason


def test_tool_not_below_base() -> None:
    text = PANDA.read_text()
    with pytest.raises(RequestError) as info:
        from_urdf(text, "panda_link5", "panda_link2")
    assert info.value.field == "tool_link" and "not below" in info.value.reason
    with pytest.raises(RequestError) as info:
        from_urdf(UR5.read_text(), "base", "tool0")  # 'base' is a leaf beside the arm
    assert info.value.field == "tool_link"
    with pytest.raises(RequestError) as info:
        from_urdf(text, "panda_link8", "panda_hand_tcp")  # only fixed joints
    assert info.value.field == "tool_link" and "no moving joint" in info.value.reason


def test_zero_axis_and_bad_numbers() -> None:
    zero = GOOD_JOINT.replace('xyz="0 0 1"', 'xyz="0 0 0"')
    err = _bad(f'<robot name="r"><link name="a"/><link name="b"/>{zero}</robot>')
    assert err.field == "urdf.joint[j]" and "zero length" in err.reason
    nan = GOOD_JOINT.replace('xyz="0 0 1"', 'xyz="0 nan 1"')
    assert "finite" in _bad(f'<robot name="r"><link name="a"/><link name="b"/>{nan}</robot>').reason
    word = GOOD_JOINT.replace('lower="-1"', 'lower="low"')
    err = _bad(f'<robot name="r"><link name="a"/><link name="b"/>{word}</robot>')
    assert err.field == "urdf.joint[j]" and "low" in err.reason
    flipped = GOOD_JOINT.replace('lower="-1" upper="1"', 'lower="1" upper="-1"')
    assert "exceeds" in _bad(f'<robot name="r"><link name="a"/><link name="b"/>{flipped}'
                             '</robot>').reason


def test_entity_expansion_and_size_guard() -> None:
    bomb = ('<?xml version="1.0"?><!DOCTYPE r [<!ENTITY a "aaaaaaaaaa">'
            '<!ENTITY b "&a;&a;&a;&a;&a;&a;&a;&a;&a;&a;">]><robot name="&b;"/>')
    err = _bad(bomb)
    assert err.field == "urdf" and "ENTITY" in err.reason
    huge = "<robot>" + " " * (MAX_URDF_BYTES + 1) + "</robot>"
    assert "larger" in _bad(huge).reason


def test_paths_are_not_opened_unless_allowed(tmp_path: Path) -> None:
    """The request path (robot_from_spec) hands over text only; a path is refused."""
    copy = tmp_path / "panda.urdf"
    copy.write_text(PANDA.read_text())
    err = _bad(str(copy), base="panda_link0", tool="panda_link8")
    assert err.field == "urdf" and "allow_files" in err.reason
    spec = RobotSpec.model_validate({"name": "p", "urdf": str(copy), "base_link": "panda_link0",
                                     "tool_link": "panda_link8"})
    with pytest.raises(RequestError):
        robot_from_spec(spec, "robots[0]")
    spec = from_urdf(str(copy), "panda_link0", "panda_link8", allow_files=True, collision=False)
    assert len(spec.joints) == 7
    # With files allowed, unreachable meshes are an error naming the link.
    with pytest.raises(URDFError) as info:
        load_urdf(copy, "panda_link0", "panda_link8")
    assert info.value.field == "urdf.link[panda_link0]" and "not found" in info.value.reason


def _mesh_urdf(filename: str, scale: str = "1 1 1") -> str:
    return f"""<robot name="m"><link name="a"/><link name="b"><collision>
      <origin xyz="0.1 0 0" rpy="0 0 1.5707963267948966"/>
      <geometry><mesh filename="{filename}" scale="{scale}"/></geometry></collision></link>
      {GOOD_JOINT}</robot>"""


def test_obj_relative_path_with_scale(tmp_path: Path) -> None:
    import trimesh

    stl: Any = trimesh.load(ROBOTS / "panda_description/meshes/collision/link2.stl",
                            force="mesh")
    (tmp_path / "meshes").mkdir()
    stl.export(tmp_path / "meshes" / "link2.obj")
    urdf = tmp_path / "arm.urdf"
    urdf.write_text(_mesh_urdf("meshes/link2.obj", "2 2 2"))
    spec = load_urdf(urdf, "a", "b", max_hull_vertices=4096)  # the exact hull
    (shape,) = spec.links
    assert shape.shape.type == "mesh" and shape.after_joint == 0
    ours = ConvexHull(np.asarray(shape.shape.vertices)).volume
    assert ours == pytest.approx(8.0 * ConvexHull(np.asarray(stl.vertices)).volume, rel=1e-6)
    assert np.allclose(shape.pose.position, [0.1, 0.0, 0.0])
    assert np.allclose(shape.pose.quat_xyzw, [0, 0, np.sqrt(0.5), np.sqrt(0.5)])
    # The same URDF as text: the mesh is never opened.
    assert from_urdf(urdf.read_text(), "a", "b").links == []


def test_dae_through_file_uri_is_hulled_conservatively() -> None:
    """A 40k-vertex DAE: the hull is capped at 256 vertices and still encloses the mesh."""
    import trimesh

    dae = ROBOTS / "panda_description/meshes/visual/link1.dae"
    spec = from_urdf(_mesh_urdf(f"file://{dae}"), "a", "b", allow_files=True,
                     max_hull_vertices=256)
    vertices = np.asarray(spec.links[0].shape.vertices)  # type: ignore[union-attr]
    assert 4 <= vertices.shape[0] <= 256
    mesh: Any = trimesh.load(dae, force="mesh")
    hull = ConvexHull(vertices)
    inside = mesh.vertices @ hull.equations[:, :3].T + hull.equations[:, 3]
    assert inside.max() <= 1e-12  # every mesh vertex inside ours
    full = ConvexHull(np.asarray(mesh.vertices)).volume
    assert full <= hull.volume <= 1.15 * full  # ≈ 3 % linear growth at 256 vertices


def test_bad_meshes(tmp_path: Path) -> None:
    flat = tmp_path / "flat.obj"
    flat.write_text("v 0 0 0\nv 1 0 0\nv 0 1 0\nv 1 1 0\nf 1 2 3\nf 2 4 3\n")
    with pytest.raises(URDFError) as info:
        from_urdf(_mesh_urdf(str(flat)), "a", "b", allow_files=True)
    assert info.value.field == "urdf.link[b]" and "hull" in info.value.reason
    with pytest.raises(URDFError) as info:
        from_urdf(_mesh_urdf("http://example.com/x.stl"), "a", "b", allow_files=True)
    assert info.value.field == "urdf.link[b]" and "scheme" in info.value.reason
    with pytest.raises(URDFError) as info:
        from_urdf(_mesh_urdf(str(tmp_path / "missing.stl")), "a", "b", allow_files=True)
    assert info.value.field == "urdf.link[b]" and "not found" in info.value.reason


def _track_request(robot: dict[str, Any], start: np.ndarray) -> dict[str, Any]:
    from kdqp.schemas import Pose

    end = start.copy()
    end[:3, 3] += [0.0, 0.05, 0.05]
    return {"robots": [robot],
            "task": {"kind": "track", "tools": [{
                "robot": robot["name"],
                "trajectory": {"times": [0.0, 0.5],
                               "poses": [Pose.from_matrix(start).model_dump(),
                                         Pose.from_matrix(end).model_dump()]}}]},
            "dt": 0.05, "solver": {"method": "qp", "backend": "daqp"}}


def test_plan_with_inline_urdf_matches_plan_with_joints() -> None:
    """A request carrying the URDF text plans exactly like one carrying its joints."""
    import kdqp

    text = PANDA.read_text()
    spec = from_urdf(text, "panda_link0", "panda_hand_tcp", name="arm")
    q0 = [0.0, -0.785, 0.0, -2.356, 0.0, 1.571, 0.785]
    start = robot_from_spec(spec, "r").tool_in_world(q0)
    inline = {"name": "arm", "urdf": text, "base_link": "panda_link0",
              "tool_link": "panda_hand_tcp", "q0": q0}
    # Its collision meshes cannot be read from the text: refused, never dropped silently.
    with pytest.raises(RequestError) as info:
        kdqp.plan(_track_request(inline, start))
    assert info.value.field == "robots[0].urdf.link[panda_link0]"
    assert "kdqp.Client" in info.value.reason
    from kdqp.compile import compile_request  # a viewer may leave them out instead

    assert compile_request(_track_request(inline, start),
                           skip_urdf_meshes=True).request.robots[0].links == []
    a = kdqp.plan(_track_request(inline, start) | {"collision": {"enabled": False}}).arrays()
    b = kdqp.plan(_track_request(spec.model_dump(exclude_defaults=True) | {"q0": q0},
                                 start)).arrays()
    assert a.status == b.status == "ok"
    assert np.allclose(a.robots[0].q, b.robots[0].q, atol=1e-12)
    assert np.ptp(a.robots[0].q, axis=0).max() > 0.01
    # The same request with a path instead of text is refused, the file is never read.
    with pytest.raises(RequestError) as info:
        kdqp.plan(_track_request(inline | {"urdf": str(PANDA)}, start)
                  | {"collision": {"enabled": False}})
    assert str(info.value.field).endswith("urdf") and "allow_files" in str(info.value)


def test_long_chains_and_long_loops() -> None:
    """Iterative tree walks: a 3000-joint chain declared leaf-first, and a 3000-link loop."""
    n = 3000
    links = "".join(f'<link name="l{i}"/>' for i in reversed(range(n)))
    joints = "".join(f'<joint name="j{i}" type="revolute"><parent link="l{i}"/>'
                     f'<child link="l{i + 1}"/><origin xyz="0 0 0.001"/><axis xyz="0 0 1"/>'
                     '</joint>' for i in reversed(range(n - 1)))
    spec = from_urdf(f'<robot name="long">{links}{joints}</robot>', "l0", f"l{n - 1}")
    assert len(spec.joints) == n - 1
    assert spec.tool.position[2] == pytest.approx(0.001 * (n - 1))
    back = ('<joint name="back" type="revolute"><parent link="l2999"/><child link="l0"/>'
            '<axis xyz="0 0 1"/></joint>')
    err = _bad(f'<robot name="loop">{links}{joints}{back}</robot>', "l0", "l5")
    assert "loop" in err.reason and err.field is not None and err.field.startswith("urdf.joint[")


def _two_links(joint: str, extra: str = "") -> str:
    return f'<robot name="r"><link name="a"/><link name="b">{extra}</link>{joint}</robot>'


def _no_pydantic_text(err: RequestError) -> None:
    text = err.message.lower()
    assert "pydantic" not in text and "http" not in text and "input_value" not in text


@pytest.mark.parametrize(("old", "new", "what"), [
    ('<axis xyz="0 0 1"/>', '<axis xyz="0 0 1"/><origin xyz="1e308 0 0"/>', "origin xyz"),
    ('<axis xyz="0 0 1"/>', '<axis xyz="0 0 1"/><origin xyz="0 0 0" rpy="0 1e300 0"/>',
     "origin rpy"),
    ('<axis xyz="0 0 1"/>', '<axis xyz="1e200 0 1"/>', "axis xyz"),
    ('lower="-1"', 'lower="-1e308"', "limit lower"),
    ('upper="1"', 'upper="1e300"', "limit upper"),
])
def test_out_of_bounds_numbers_name_the_joint(old: str, new: str, what: str) -> None:
    """Issue 15 item 7: a 1e308 origin raised a pydantic ValidationError (503)."""
    assert old in GOOD_JOINT
    err = _bad(_two_links(GOOD_JOINT.replace(old, new)))
    assert err.field == "urdf.joint[j]" and what in err.reason and "bounds" in err.reason
    _no_pydantic_text(err)


def test_speed_limits_are_bounded_on_the_chain_only() -> None:
    fast = GOOD_JOINT.replace('velocity="1"', 'velocity="1e9"')
    err = _bad(_two_links(fast))
    assert err.field == "urdf.joint[j]" and "velocity" in err.reason
    slow = GOOD_JOINT.replace('velocity="1"', 'velocity="1e-300"')
    err = _bad(_two_links(slow))
    assert err.field == "urdf.joint[j]" and "max_velocity" in err.reason
    _no_pydantic_text(err)
    off = GOOD_JOINT.replace('name="j"', 'name="off"').replace('link="b"', 'link="c"').replace(
        'velocity="1"', 'velocity="1e9"')
    spec = from_urdf(f'<robot name="r"><link name="a"/><link name="b"/><link name="c"/>'
                     f'{GOOD_JOINT}{off}</robot>', "a", "b")
    assert [j.name for j in spec.joints] == ["j"]


def test_composed_origins_beyond_the_coordinate_bound() -> None:
    """Each origin is in bounds, the chain they compose is not."""
    n = 4
    links = "".join(f'<link name="l{i}"/>' for i in range(n))
    joints = "".join(f'<joint name="j{i}" type="revolute"><parent link="l{i}"/>'
                     f'<child link="l{i + 1}"/><origin xyz="900 0 0"/><axis xyz="0 0 1"/>'
                     '</joint>' for i in range(n - 1))
    with pytest.raises(URDFError) as info:
        from_urdf(f'<robot name="far">{links}{joints}</robot>', "l0", f"l{n - 1}")
    assert info.value.field == "urdf.joint[j1]" and "point" in info.value.reason
    _no_pydantic_text(info.value)


@pytest.mark.parametrize(("geometry", "what"), [
    ('<box size="1e155 1 1"/>', "size"),
    ('<cylinder radius="1e160" length="1e160"/>', "radius"),
    ('<sphere radius="1e-300"/>', "radius"),
])
def test_collision_sizes_out_of_bounds(geometry: str, what: str) -> None:
    col = f"<collision><geometry>{geometry}</geometry></collision>"
    err = _bad(_two_links(GOOD_JOINT, col))
    assert err.field == "urdf.link[b]" and what in err.reason and "collision 0" in err.reason
    _no_pydantic_text(err)


def test_long_names_and_attributes_are_not_echoed() -> None:
    name = "n" * 100_000
    err = _bad(_two_links(GOOD_JOINT.replace('type="revolute"', f'type="{name}"')))
    assert err.field == "urdf.joint[j]" and len(err.message) < 300
    err = _bad(_two_links(GOOD_JOINT.replace('name="j"', f'name="{name}"')
                          .replace('xyz="0 0 1"', 'xyz="0 0 0"')))
    assert err.field is not None and len(err.field) < 200 and len(err.message) < 400
    err = _bad(_two_links(GOOD_JOINT.replace('xyz="0 0 1"', f'xyz="{"1 " * 50_000}"')))
    assert "needs 3 numbers" in err.reason and len(err.message) < 300
    err = _bad(_two_links(GOOD_JOINT), tool=name)
    assert err.field == "tool_link" and len(err.message) < 300
