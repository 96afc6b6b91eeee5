"""The online benchmark compares like with like: the peers' two-Panda URDF is kdqp's Panda
model, and a short run of kdqp and pink on both tasks tracks and closes."""

from __future__ import annotations

import sys
from pathlib import Path

import numpy as np
import pinocchio as pin
import pytest

from kdqp.compile import robot_from_spec
from kdqp.models.panda import Q_MAX, Q_MIN, QD_MAX, panda
from kdqp.schemas import Pose

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "examples"))
import _peers
import bench_online


@pytest.mark.parametrize("case", ["dual", "single"])
def test_urdf_tool_poses_are_kdqps(case: str) -> None:
    arms = bench_online.dual_case(4.0, 0.5).arms if case == "dual" else {"panda": np.eye(4)}
    model = pin.buildModelFromXML(_peers.pandas_urdf(arms))
    data = model.createData()
    names = _peers.joint_names(list(arms))
    assert [model.names[i] for i in range(1, model.njoints)] == names  # kdqp's order
    assert np.array_equal(model.lowerPositionLimit, np.tile(Q_MIN, len(arms)))
    assert np.array_equal(model.upperPositionLimit, np.tile(Q_MAX, len(arms)))
    assert np.array_equal(model.velocityLimit, np.tile(QD_MAX, len(arms)))
    robots = [robot_from_spec(panda(n, Pose.from_matrix(b)), n) for n, b in arms.items()]
    rng = np.random.default_rng(7)
    for _ in range(5):
        q = rng.uniform(np.tile(Q_MIN, len(arms)), np.tile(Q_MAX, len(arms)))
        pin.framesForwardKinematics(model, data, q)
        for i, (arm, robot) in enumerate(zip(arms, robots, strict=True)):
            frame = model.getFrameId(f"{arm}_{_peers.TOOL_FRAME}")
            urdf = data.oMf[frame].homogeneous
            ours = robot.tool_in_world(q[7 * i:7 * i + 7])
            assert np.abs(urdf[:3, 3] - ours[:3, 3]).max() <= 1e-9
            assert np.abs(urdf[:3, :3] - ours[:3, :3]).max() <= 1e-9


def test_the_dual_bases_are_the_tray_examples() -> None:
    case = bench_online.dual_case(4.0, 0.5)
    req = case.description
    for robot in req["robots"]:
        base = Pose.model_validate(robot["base"]).matrix()
        assert np.abs(base - case.arms[robot["name"]]).max() <= 1e-12
        assert all("max_acceleration" not in j for j in robot["joints"])  # same limits


def test_kdqp_and_pink_track_and_close_on_both_tasks() -> None:
    out = bench_online.run(duration=4.0, dt=0.01, repeat=1, libraries=("kdqp", "pink"),
                           verbose=False)
    assert out["dt"] == 0.01
    for task in ("dual", "single"):
        for library in ("kdqp", "pink"):
            row = out[task][library]
            assert row["ticks"] == 400 and row["failed_ticks"] == 0
            assert row["median_us"] > 0.0 and row["p90_us"] >= row["median_us"]
            assert row["max_task_error_m"] < 1e-3
            if task == "dual":
                assert row["max_closure_error_m"] < 1e-4
            else:
                assert row["max_closure_error_m"] is None
    # kdqp's closure is an equality of its QP with the second-order term: tighter than
    # pink's first-order one.
    dual = out["dual"]
    assert dual["kdqp"]["max_closure_error_m"] < 0.1 * dual["pink"]["max_closure_error_m"]


def test_a_missing_library_is_skipped_with_a_note(monkeypatch: pytest.MonkeyPatch) -> None:
    def absent(case: bench_online.Case) -> bench_online.TickFn:
        raise ImportError("No module named 'placo'")

    monkeypatch.setitem(bench_online.FACTORIES, "placo", absent)
    row = bench_online.measure("placo", bench_online.single_case(4.0, 0.5), 1)
    assert row == {"skipped": "ImportError: No module named 'placo'"}
