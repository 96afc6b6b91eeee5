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
