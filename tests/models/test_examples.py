"""The model examples run (short trajectories): dual-Panda tray carry, kdqp vs pink."""

from __future__ import annotations

import importlib.util
from pathlib import Path
from types import ModuleType

import numpy as np

from kdqp.models.panda import Q_MAX, Q_MIN, QD_MAX

EXAMPLES = Path(__file__).resolve().parents[2] / "examples"


def _load(name: str) -> ModuleType:
    spec = importlib.util.spec_from_file_location(f"kdqp_example_{name}", EXAMPLES / f"{name}.py")
    assert spec is not None and spec.loader is not None
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def test_dual_panda_tray(tmp_path: Path) -> None:
    tray = _load("dual_panda_tray")
    out = tray.run(tmp_path, duration=3.0, dt=0.05, verbose=False)
    assert out["status"] == "ok" and out["steps"] == 60
    assert out["max_closure_error_m"] < 1e-4 and out["max_closure_error_rad"] < 1e-4
    assert out["max_task_error_m"] < 1e-4
    for q in out["q"].values():
        assert q.shape == (61, 7)
        assert np.all(q >= np.array(Q_MIN) - 1e-9) and np.all(q <= np.array(Q_MAX) + 1e-9)
        assert np.all(np.abs(np.diff(q, axis=0)) / 0.05 <= np.array(QD_MAX) + 1e-9)
        assert np.ptp(q, axis=0).max() > 0.01  # the arms really move
    assert out["min_clearance_m"] is not None and out["min_clearance_m"] > 0.0
    for f in out["figures"]:
        data = Path(f).read_bytes()
        assert data[:8] == b"\x89PNG\r\n\x1a\n" and len(data) > 10_000


def test_bench_pink_agrees_with_kdqp() -> None:
    bench = _load("bench_pink")
    out = bench.run(steps=60, dt=0.01, repeat=1, verbose=False)
    assert set(out) == {"steps", "dt", "ratio", "ratio_solve", "kdqp_qp", "pink", "kdqp_pinv"}
    for key in ("kdqp_qp", "pink", "kdqp_pinv"):
        r = out[key]
        assert r["steps"] == 60 and 0.0 < r["step_median_s"] < 0.1
        assert r["max_task_error_m"] < 1e-4 and r["max_task_error_rad"] < 1e-4
        assert r["max_speed_violation"] <= 1e-9
    assert out["kdqp_qp"]["status"] == "ok" and out["kdqp_pinv"]["status"] == "ok"
    assert out["ratio"] == out["kdqp_qp"]["step_median_s"] / out["pink"]["step_median_s"]


def test_pink_and_kdqp_resolve_the_redundancy_alike() -> None:
    """Both take the least-norm joint speeds of the same task: same joint path."""
    bench = _load("bench_pink")
    from kdqp.compile import robot_from_spec
    from kdqp.interpolation import PoseTrajectory
    from kdqp.models.panda import Q_READY, panda

    robot = robot_from_spec(panda("panda"), "r")
    start = robot.tool_in_world(np.array(Q_READY))
    steps, dt = 100, 0.01
    times, poses = bench.trajectory_waypoints(steps * dt, start)
    samples = PoseTrajectory(times, poses).poses(np.linspace(0.0, steps * dt, steps + 1))
    ours = bench.run_kdqp(bench.request(times, poses, dt, "qp"))
    theirs = bench.run_pink(samples, dt, np.array(Q_READY))
    assert ours["q"].shape == theirs["q"].shape == (steps + 1, 7)
    assert np.ptp(ours["q"], axis=0).max() > 0.05
    assert np.abs(ours["q"] - theirs["q"]).max() < 1e-4
