"""kdqp plan --export ros|csv|rosbag."""

from __future__ import annotations

import json
from pathlib import Path

import pytest
from rosbags.rosbag2 import Reader

import kdqp
from kdqp import export
from kdqp.cli import main
from kdqp.paper import paper_request
from kdqp.schemas import PlanResult


@pytest.fixture(scope="module")
def small(tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, PlanResult]:
    """A request file of the paper's carry at dt = 0.1 s and its plan in process."""
    req = paper_request(dt=0.1)
    path = tmp_path_factory.mktemp("cli") / "request.json"
    path.write_text(json.dumps(req))
    return path, kdqp.plan(req)


def test_ros_to_stdout(small: tuple[Path, PlanResult], capsys: pytest.CaptureFixture[str]
                       ) -> None:
    path, result = small
    assert main(["plan", str(path), "--export", "ros", "--no-progress"]) == 0
    out = capsys.readouterr()
    assert json.loads(out.out) == json.loads(json.dumps(export.to_joint_trajectories(result)))
    assert "ok: 64 samples" in out.err


def test_ros_one_robot_to_file(tmp_path: Path, small: tuple[Path, PlanResult]) -> None:
    path, result = small
    target = tmp_path / "right.json"
    assert main(["plan", str(path), "--export", "ros", "--robot", "right", "-o", str(target),
                 "--no-progress"]) == 0
    assert json.loads(target.read_text()) == export.to_joint_trajectory(result, "right")


def test_csv_per_robot_and_one_robot(tmp_path: Path, small: tuple[Path, PlanResult],
                                     capsys: pytest.CaptureFixture[str]) -> None:
    path, result = small
    assert main(["plan", str(path), "--export", "csv", "-o", str(tmp_path / "plan.csv"),
                 "--no-progress"]) == 0
    for name in ("left", "right"):
        assert (tmp_path / f"plan_{name}.csv").read_text() == export.to_csv(result, name)
    assert not (tmp_path / "plan.csv").exists()
    capsys.readouterr()
    assert main(["plan", str(path), "--export", "csv", "--robot", "left",
                 "--no-progress"]) == 0
    assert capsys.readouterr().out == export.to_csv(result, "left")


def test_rosbag(tmp_path: Path, small: tuple[Path, PlanResult]) -> None:
    path, _ = small
    bag = tmp_path / "bag"
    assert main(["plan", str(path), "--export", "rosbag", "-o", str(bag),
                 "--robot", "left", "--no-progress"]) == 0
    with Reader(bag) as reader:
        assert [c.topic for c in reader.connections] == ["/left/joint_trajectory"]
        assert reader.message_count == 1


@pytest.mark.parametrize(("args", "message"), [
    (["--export", "rosbag"], "needs -o"),
    (["--export", "csv"], "2 robots"),
    (["--export", "ros", "--robot", "nope"], "unknown robot 'nope'"),
])
def test_export_errors_exit_2(small: tuple[Path, PlanResult], args: list[str], message: str,
                              capsys: pytest.CaptureFixture[str]) -> None:
    path, _ = small
    assert main(["plan", str(path), *args, "--no-progress"]) == 2
    assert message in capsys.readouterr().err


def test_unknown_format_is_a_usage_error(small: tuple[Path, PlanResult],
                                         capsys: pytest.CaptureFixture[str]) -> None:
    with pytest.raises(SystemExit) as info:
        main(["plan", str(small[0]), "--export", "yaml"])
    assert info.value.code == 2
    assert "invalid choice: 'yaml'" in capsys.readouterr().err


