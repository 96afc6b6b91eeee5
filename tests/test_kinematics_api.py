"""kdqp.fk / kdqp.ik of a robot entry, and shipped models named in a request."""

from __future__ import annotations

import copy
import subprocess
import sys
from pathlib import Path
from typing import Any

import numpy as np
import pytest

import kdqp
from kdqp.errors import RequestError, UnreachableError
from kdqp.kinematics_api import fk, ik
from kdqp.models import load
from kdqp.models.panda import Q_READY
from kdqp.schemas import Pose

BASE = {"position": [0.1, -0.2, 0.05], "quat_xyzw": [0.0, 0.0, 0.0, 1.0]}


def model_request(**robot: Any) -> dict[str, Any]:
    """A Panda named by model whose tool rises 3 cm in 1 s from its ready pose."""
    entry = {"name": "arm", "model": "panda", "options": {"hand": False}, "base": BASE, **robot}
    start = fk(entry, Q_READY)
    end = copy.deepcopy(start.model_dump())
    end["position"][2] += 0.03
    return {"dt": 0.1, "robots": [entry], "task": {"kind": "track", "tools": [
        {"robot": "arm", "trajectory": {"times": [0.0, 1.0],
                                        "poses": [start.model_dump(), end]}}]}}


def test_fk_matches_the_robot_and_ik_inverts_it() -> None:
    spec = load("panda", name="p", base=Pose(**BASE), hand=False)
    tool = fk(spec, Q_READY)
    robot = kdqp.compile_request(model_request()).system.robots[0]
    assert np.allclose(tool.matrix(), robot.tool_in_world(np.asarray(Q_READY)), atol=1e-12)
    q = ik(spec, tool)
    assert np.allclose(fk(spec, q).matrix(), tool.matrix(), atol=1e-9)
    assert np.all(q >= robot.lower) and np.all(q <= robot.upper)
    # seeded at the ready pose, the ready pose itself comes back
    assert np.allclose(ik(spec, tool.model_dump(), seed=Q_READY), Q_READY, atol=1e-6)
    # the base pose only shifts the tool (BASE has no rotation)
    plain = {"name": "x", "model": "panda", "options": {"hand": False}}
    assert np.allclose(fk(plain, Q_READY).matrix()[:3, 3],
                       tool.matrix()[:3, 3] - np.array(BASE["position"]))


def test_fk_ik_refuse_bad_input_naming_the_field() -> None:
    with pytest.raises(RequestError) as info:
        fk("panda", [0.0, 1.0])
    assert info.value.field == "q"
    with pytest.raises(RequestError) as info:
        fk("nope", [0.0])
    assert info.value.field == "robot.model"
    with pytest.raises(RequestError) as info:
        ik("panda", {"position": [0, 0], "quat_xyzw": [0, 0, 0, 1]})
    assert info.value.field == "tool_pose.position"
    with pytest.raises(UnreachableError) as far:
        ik("panda", Pose(position=[3.0, 0.0, 0.0]), attempts=2)
    assert far.value.field == "tool_pose"


def test_a_named_model_plans_like_its_pasted_fragment() -> None:
    named = kdqp.plan(model_request())
    pasted = model_request()
    fragment = load("panda", name="arm", base=Pose(**BASE), hand=False)
    pasted["robots"][0] = {**fragment.model_dump(mode="json", exclude_none=True),
                           "name": "arm"}
    direct = kdqp.plan(pasted)
    assert named.status == "ok" and direct.status == "ok"
    assert np.allclose(np.asarray(named.robots[0].q), np.asarray(direct.robots[0].q))
    # options reach the factory: with the hand the tool frame moves
    hand = load("panda", name="arm", hand=True).tool.matrix()
    no_hand = kdqp.compile_request(model_request()).request.robots[0].tool.matrix()
    assert not np.allclose(hand, no_hand)


@pytest.mark.parametrize(("robot", "field"), [
    ({"model": "pandaa"}, "robots[0].model"),
    ({"options": {"hands": False}}, "robots[0].options.hands"),
    ({"options": {"hand": "no"}}, "robots[0].options.hand"),
    ({"joints": [{"type": "revolute", "axis": [0, 0, 1]}]}, "robots[0].model"),
    ({"q0": [0.0, 0.0]}, "robots[0].q0"),
])
def test_a_bad_model_or_option_names_its_field(robot: dict[str, Any], field: str) -> None:
    req = model_request()
    req["robots"][0].update(robot)
    with pytest.raises(RequestError) as info:
        kdqp.compile_request(req)
    assert info.value.field == field


def test_the_cli_plans_a_named_model(tmp_path: Path) -> None:
    import json

    path = tmp_path / "req.json"
    path.write_text(json.dumps(model_request()))
    out = subprocess.run([sys.executable, "-m", "kdqp.cli", "plan", str(path), "-o",
                          str(tmp_path / "res.json")], capture_output=True, text=True,
                         timeout=300, check=False)
    assert out.returncode == 0, out.stderr
    assert json.loads((tmp_path / "res.json").read_text())["status"] == "ok"
