"""The collision example runs headless and writes its plots; the benchmark returns its
figures."""

from __future__ import annotations

import importlib.util
import subprocess
import sys
from pathlib import Path
from types import ModuleType

EXAMPLES = Path(__file__).resolve().parents[2] / "examples"


def _load(name: str) -> ModuleType:
    spec = importlib.util.spec_from_file_location(name, EXAMPLES / f"{name}.py")
    assert spec is not None and spec.loader is not None
    module = importlib.util.module_from_spec(spec)
    sys.modules[name] = module
    spec.loader.exec_module(module)
    return module


def test_example_runs_headless_and_saves_plots(tmp_path: Path) -> None:
    out = tmp_path / "plots"
    proc = subprocess.run([sys.executable, str(EXAMPLES / "collision_avoidance.py"),
                           "--out", str(out)], capture_output=True, text=True, timeout=300,
                          env={"MPLBACKEND": "Agg", "PATH": "/usr/bin:/bin"})
    assert proc.returncode == 0, proc.stderr
    for name in ("collision_clearance.png", "collision_joints.png"):
        data = (out / name).read_bytes()
        assert data[:8] == b"\x89PNG\r\n\x1a\n" and len(data) > 10_000
    assert "pinv  status ok" in proc.stdout and "qp    status ok" in proc.stdout


def test_example_summary_compares_pinv_and_qp(tmp_path: Path) -> None:
    summary = _load("collision_avoidance").run(tmp_path)
    assert summary["pinv"]["min_clearance_m"] < 0.0
    assert summary["qp"]["min_clearance_m"] >= 0.01 - 1e-6
    assert summary["qp"]["max_task_error_m"] <= 1e-6


def test_benchmark_reports_its_figures() -> None:
    figures = _load("bench_collision").run(quick=True)
    assert figures["links"] == 14 and figures["obstacles"] == 5
    assert figures["plan_status"] == "ok"
    assert figures["min_clearance_m"] >= 0.01 - 1e-6
    assert 0 < figures["collision_step_median_us"] < 5_000
    assert 0.0 <= figures["fcl_share"] <= 1.0
    assert 0.0 < figures["cylinder_pair_fcl_share"] < 1.0
    assert figures["broad_phase_candidates_mean"] < figures["pairs"]
