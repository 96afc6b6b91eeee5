"""The examples run headless and produce what they promise."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]


def test_paper_example_runs_headless(tmp_path: Path) -> None:
    request = tmp_path / "request.json"
    out = subprocess.run(
        [sys.executable, str(ROOT / "examples" / "paper_dual_roboturb.py"), "--out",
         str(tmp_path), "--request", str(request)],
        capture_output=True, text=True, timeout=300, env={"MPLBACKEND": "Agg",
                                                          "PATH": "/usr/bin:/bin"})
    assert out.returncode == 0, out.stderr
    assert "qp    status=ok" in out.stdout and "pinv  status=ok" in out.stdout
    for name in ("paper_joints.png", "paper_qp_vs_pinv.png", "paper_task_error.png"):
        png = tmp_path / name
        assert png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n" and png.stat().st_size > 10_000
    doc = json.loads(request.read_text())
    assert doc["task"]["kind"] == "carry" and len(doc["robots"]) == 2


def test_committed_paper_request_is_current() -> None:
    """examples/paper_dual_roboturb.json is what the example writes."""
    from kdqp.paper import paper_request

    committed = json.loads((ROOT / "examples" / "paper_dual_roboturb.json").read_text())
    assert committed == json.loads(json.dumps(paper_request()))


def test_time_optimal_example_runs_headless(tmp_path: Path) -> None:
    """Both carries in every timing mode: the paper's feasible as given, the fast tray
    only when scaled or optimal; the figures are written."""
    sys.path.insert(0, str(ROOT / "examples"))
    import time_optimal_carry

    summary = time_optimal_carry.run(tmp_path, quick=True, verbose=False)
    paper, tray = summary["paper"], summary["tray"]
    assert {m["status"] for m in paper.values() if isinstance(m, dict)} == {"ok"}
    assert paper["optimal"]["duration_s"] < paper["given"]["duration_s"]
    assert tray["given"]["status"] == "infeasible"
    assert tray["scaled"]["status"] == tray["optimal"]["status"] == "ok"
    assert tray["optimal"]["duration_s"] <= tray["scaled"]["duration_s"]
    for case in (paper, tray):
        png = Path(case["path_speed_figure"])
        assert png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
        for mode in ("given", "scaled", "optimal"):
            assert Path(case[mode]["figure"]).stat().st_size > 10_000


def test_online_tray_example_runs_headless(tmp_path: Path) -> None:
    """The controller on the noisy, lagging robot: every tick ok, the closure held to the
    lag's error, the summary printed and both figures written."""
    out = subprocess.run(
        [sys.executable, str(ROOT / "examples" / "online_tray.py"), "--duration", "0.3",
         "--out", str(tmp_path)],
        capture_output=True, text=True, timeout=300, env={"MPLBACKEND": "Agg",
                                                          "PATH": "/usr/bin:/bin"})
    assert out.returncode == 0, out.stderr
    assert "300 ticks of 1 ms" in out.stdout and ", 0 not ok" in out.stdout
    closure = float(out.stdout.split("max closure error ")[1].split(" m")[0])
    task = float(out.stdout.split("max task error ")[1].split(" m")[0])
    assert 0.0 < closure < 1e-4 and 0.0 < task < 1e-4  # noise and lag: small, not zero
    assert "tick median" in out.stdout
    for name in ("online_tray_closure.png", "online_tray_speeds.png"):
        png = tmp_path / name
        assert png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n" and png.stat().st_size > 10_000


def test_a_lagging_robot_follows_its_command_exactly() -> None:
    """τ v̇ = c − v integrated over a tick: the closed form, and perfect without lag."""
    sys.path.insert(0, str(ROOT / "examples"))
    import numpy as np
    from online_tray import LaggingRobot

    robot = LaggingRobot(np.zeros(2), 0.004)
    command = np.array([1.0, -2.0])
    robot.hold(command, 0.001)
    decay = np.exp(-0.25)
    assert np.allclose(robot.v, command * (1.0 - decay), rtol=0, atol=1e-15)
    assert np.allclose(robot.q, command * (0.001 - 0.004 * (1.0 - decay)), rtol=0, atol=1e-15)
    for _ in range(200):  # settles on the command
        robot.hold(command, 0.001)
    assert np.abs(robot.v - command).max() < 1e-12
    perfect = LaggingRobot(np.zeros(2), 0.0)
    perfect.hold(command, 0.001)
    assert np.array_equal(perfect.v, command) and np.array_equal(perfect.q, 0.001 * command)
