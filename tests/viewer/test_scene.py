"""The viewer's page data: geometry per sample from kdqp's kinematics, clearance, checks."""

from __future__ import annotations

import copy
import json
from typing import Any

import numpy as np
import pytest

import kdqp
import kdqp.models
import kdqp.schemas
from kdqp.se3 import quat_to_matrix
from kdqp.viewer import MeshFiles, ViewerError, page_html, scene_data
from kdqp.viewer.page import _script_json
from tests.viewer.conftest import ARM_URDF


def pose_matrix(p: list[float]) -> Any:
    out = np.eye(4)
    out[:3, :3] = quat_to_matrix(p[3:])
    out[:3, 3] = p[:3]
    return out


def test_link_poses_follow_the_robot(plans: Any) -> None:
    request, result = plans["pillar"]
    data = scene_data(request, result)
    names = [s["name"] for s in data["shapes"]]
    spec = kdqp.parse_request(request).robots[0]  # rebuild the left robot from its joints
    joints = [kdqp.Joint(kdqp.JointType(j.type), tuple(j.axis), tuple(j.point))  # type: ignore[arg-type]
              for j in spec.joints]
    base = spec.base.matrix()
    left = kdqp.Robot("left", joints, spec.tool.matrix(), base)
    link = next(x for x in spec.links if x.after_joint == 3)
    k = len(result["t"]) // 3
    tool, _, bodies = left.kinematics_with_bodies(np.asarray(result["robots"][0]["q"][k]))
    expected = bodies[4] @ base @ link.pose.matrix()
    got = pose_matrix(data["poses"][k][names.index(f"left/{link.name}")])
    assert np.allclose(got, expected, atol=2e-6)
    assert np.allclose(pose_matrix(data["tools"][k][0]), tool, atol=2e-6)
    moved = pose_matrix(data["poses"][0][names.index(f"left/{link.name}")])
    assert not np.allclose(moved, got, atol=1e-3)  # it did move between the two samples


def test_closest_pair_is_the_plans_clearance_with_its_witnesses(plans: Any) -> None:
    request, result = plans["tray"]
    data = scene_data(request, result)
    figures = np.asarray(result["diagnostics"]["step_min_clearance_m"])
    ours = np.array([np.inf if c is None else c for c in data["closest"]["clearance"]])
    near = figures < request.get("collision", {}).get("influence_distance", 0.1)
    assert near.any()
    assert np.allclose(ours[near], figures[near], atol=1e-8)  # exact where the plan is
    k = int(np.argmin(ours))
    assert data["closest"]["pair"][k] == result["diagnostics"]["closest_pair"]
    gap = np.linalg.norm(np.subtract(data["closest"]["a"][k], data["closest"]["b"][k]))
    assert gap == pytest.approx(ours[k], abs=3e-6)  # the segment drawn is the clearance


def test_object_frame_follows_the_task(plans: Any) -> None:
    request, result = plans["paper"]
    data = scene_data(request, result)
    waypoints = request["task"]["trajectory"]
    first = waypoints["poses"][0]["position"]
    assert np.allclose(data["object"][0][:3], first, atol=1e-5)
    assert data["paths"][0][0] == data["object"][0][:3]
    assert len(data["paths"]) == 1 and len(data["paths"][0]) == len(result["t"])
    assert data["shapes"] == [] and data["pair_count"] == 0
    assert all(c is None for c in data["closest"]["clearance"])
    sk = data["skeletons"][0][0]
    assert len(sk) == len(request["robots"][0]["joints"]) + 2  # base, joints, tool


def test_mesh_hulls_face_outward(plans: Any) -> None:
    request, result = copy.deepcopy(plans["pillar"])
    tetra = [[0, 0, 0], [0.1, 0, 0], [0, 0.1, 0], [0, 0, 0.1]]
    request["obstacles"].append({"name": "rock", "shape": {"type": "mesh", "vertices": tetra},
                                 "pose": {"position": [2.0, 2.0, 0.0]}})
    shape = next(s for s in scene_data(request, result)["shapes"] if s["name"] == "rock")
    v = np.asarray(shape["vertices"])
    centre = v.mean(axis=0)
    for a, b, c in shape["triangles"]:
        normal = np.cross(v[b] - v[a], v[c] - v[a])
        assert normal @ ((v[a] + v[b] + v[c]) / 3 - centre) > 0


def test_a_result_of_another_request_is_refused(plans: Any) -> None:
    request, result = plans["pillar"]
    renamed = copy.deepcopy(result)
    renamed["robots"][1]["name"] = "other"
    with pytest.raises(ViewerError) as info:
        scene_data(request, renamed)
    assert info.value.field == "result.robots" and "'other'" in info.value.message
    fewer = copy.deepcopy(result)
    fewer["robots"][0]["q"] = [row[:-1] for row in fewer["robots"][0]["q"]]
    with pytest.raises(ViewerError) as info:
        scene_data(request, fewer)
    assert info.value.field == "result.robots[0].q" and "7 joints" in info.value.message
    short = copy.deepcopy(result)
    for key in ("q", "qd", "qdd"):
        for r in short["robots"]:
            if r.get(key) is not None:
                r[key] = r[key][:-5]
    short["t"] = short["t"][:-5]
    with pytest.raises(ViewerError) as info:
        scene_data(request, short)
    assert info.value.field == "result.t" and f"{len(result['t'])}" in info.value.message
    _, tray_result = plans["tray"]
    with pytest.raises(ViewerError):
        scene_data(request, tray_result)
    with pytest.raises(ViewerError) as info:
        scene_data(request, {"status": "ok"})
    assert info.value.field == "result.t"
    assert isinstance(info.value, kdqp.KdqpError)


def test_a_partial_result_is_shown(plans: Any) -> None:
    request, result = plans["pillar"]
    partial = copy.deepcopy(result)
    partial["status"], partial["message"] = "infeasible", "step 100: limits conflict"
    for r in partial["robots"]:
        for key in ("q", "qd", "qdd"):
            if r.get(key) is not None:
                r[key] = r[key][:100]
    partial["t"] = partial["t"][:100]
    data = scene_data(request, partial)
    assert len(data["t"]) == len(data["poses"]) == 100 and data["status"] == "infeasible"


def test_page_is_self_contained(plans: Any) -> None:
    request, result = plans["pillar"]
    page = page_html(request, result, title="<b>x</b>")
    assert "<title>kdqp viewer — &lt;b&gt;x&lt;/b&gt;</title>" in page
    for remote in ("src=\"http", "href=\"http", "import(\"http", "from\"http", "url(http"):
        assert remote not in page
    assert page.count("data:text/javascript;base64,") == 3
    text = _script_json({"name": "</script><script>alert(1)</script>"})
    assert "</script>" not in text and json.loads(text)["name"].startswith("</script>")


def test_a_long_plan_is_shown_every_nth_sample(plans: Any,
                                               monkeypatch: pytest.MonkeyPatch) -> None:
    request, result = plans["pillar"]
    full = scene_data(request, result)
    monkeypatch.setattr("kdqp.viewer.scene.MAX_SHOWN_SAMPLES", 100)
    data = scene_data(request, result)
    index = data["sample_index"]
    total = len(result["t"])
    assert data["sample_total"] == total and len(index) <= 101 and index[-1] == total - 1
    figures = result["diagnostics"]["step_min_clearance_m"]
    assert int(np.argmin(figures)) in index  # the closest sample is never skipped
    for j, k in enumerate(index[::17]):
        assert data["poses"][j * 17] == full["poses"][k]
        assert data["robots"][1]["qd"][j * 17] == full["robots"][1]["qd"][k]
        assert data["closest"]["clearance"][j * 17] == full["closest"]["clearance"][k]
    assert len(data["t"]) == len(data["poses"]) == len(data["plan_clearance"]) == len(index)


@pytest.mark.parametrize(("where", "value", "field"), [
    (("t",), "abc", "result.t"),
    (("robots", 0, "q", 3), [1.0], "result.robots[0].q"),
    (("robots", 1, "qd", 3, 0), "x", "result.robots[1].qd"),
    (("t", 2), 1e9, "result.t[2]"),
])
def test_garbage_in_a_result_is_named(where: tuple[Any, ...], value: Any, field: str,
                                      plans: Any) -> None:
    request, result = plans["paper"]
    bad = copy.deepcopy(result)
    node = bad
    for key in where[:-1]:
        node = node[key]
    node[where[-1]] = value
    with pytest.raises(ViewerError) as info:
        scene_data(request, bad)
    assert info.value.field == field


def test_urdf_visuals_are_drawn_when_their_files_may_be_read(urdf_arm: Any) -> None:
    request, result, mesh_dir = urdf_arm
    spec = kdqp.models.from_urdf(ARM_URDF, "base", "tool")
    closed = scene_data(request, result)  # no leave to read files: no visuals
    assert closed["visuals"] == [] and closed["visual_poses"] == []
    data = scene_data(request, result, MeshFiles(base_dir=mesh_dir))
    names = [v["name"] for v in data["visuals"]]
    assert len(names) == 2 and all(n.startswith("arm/") for n in names)  # <visual> only
    mesh = next(v for v in data["visuals"] if v["kind"] == "mesh")
    assert np.ptp(np.asarray(mesh["vertices"]), axis=0) == pytest.approx([0.1, 0.1, 0.3],
                                                                         abs=1e-6)
    box = next(v for v in data["visuals"] if v["kind"] == "box")
    assert box["size"] == pytest.approx([0.2, 0.04, 0.04])
    k = len(result["t"]) - 1
    q = np.asarray(result["robots"][0]["q"])[k]
    bodies = kdqp.Robot("arm", [kdqp.Joint(kdqp.JointType(j.type), tuple(j.axis),  # type: ignore[arg-type]
                                           tuple(j.point)) for j in spec.joints],
                        spec.tool.matrix()).kinematics_with_bodies(q)[2]
    link = next(x for x in kdqp.models.from_urdf(
        ARM_URDF.replace("<collision>", "<!--").replace("</collision>", "-->").replace(
            "visual>", "collision>"), "base", "tool").links if x.shape.type == "box")
    expected = bodies[link.after_joint + 1] @ link.pose.matrix()
    got = pose_matrix(data["visual_poses"][k][names.index(box["name"])])
    assert np.allclose(got, expected, atol=2e-6)
    with pytest.raises(kdqp.RequestError) as info:  # the mesh file is not there
        scene_data(request, result, MeshFiles(base_dir=mesh_dir / "elsewhere"))
    assert info.value.field is not None and info.value.field.startswith("robots[0].urdf")


def test_vendored_three_is_the_pinned_release() -> None:
    from kdqp.viewer import THREE_VERSION
    from kdqp.viewer.page import static_text

    revision = THREE_VERSION.split(".")[1]
    assert f'const t="{revision}"' in static_text("three/three.core.min.js")[:400]
    assert "MIT License" in static_text("three/LICENSE")
    assert f"three@{THREE_VERSION}" in static_text("VERSIONS.txt")


def test_a_request_with_inline_urdf_meshes_is_drawn_not_refused() -> None:
    """The service refuses inline URDF text with collision meshes (it cannot read them);
    the viewer compiles it anyway, leaving the meshes out, as the request was planned
    with collision off."""
    from kdqp.errors import RequestError
    from kdqp.viewer.scene import compile_for_view
    from tests.test_client_meshes import PANDA, panda_request

    request = panda_request(PANDA.read_text())
    request["collision"] = {"enabled": False}
    assert kdqp.plan(request).status == "ok"
    with pytest.raises(RequestError):  # as the service sees it with collision on
        kdqp.compile_request({**request, "collision": {"enabled": True}})
    compiled = compile_for_view(request)
    assert [r.name for r in compiled.system.robots] == ["arm"]
