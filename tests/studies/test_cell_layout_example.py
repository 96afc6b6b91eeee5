"""examples/cell_layout.py runs headless on a small grid and saves what it promises."""

from __future__ import annotations

import csv
import json
import os
import subprocess
import sys
from pathlib import Path

from kdqp.schemas import parse_request

ROOT = Path(__file__).resolve().parents[2]


def test_cell_layout_example_runs_headless(tmp_path: Path) -> None:
    env = {"MPLBACKEND": "Agg", "PATH": "/usr/bin:/bin", "HOME": str(tmp_path),
           **{k: v for k, v in os.environ.items() if k in ("PYTHONPATH", "VIRTUAL_ENV")}}
    out = subprocess.run(
        [sys.executable, str(ROOT / "examples" / "cell_layout.py"), "--grid", "3", "--dt",
         "0.1", "--workers", "2", "--out", str(tmp_path)],
        capture_output=True, text=True, timeout=300, env=env)
    assert out.returncode == 0, out.stderr[-2000:]
    assert "9 placements" in out.stdout
    png = tmp_path / "cell_layout.png"
    assert png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n" and png.stat().st_size > 10_000
    with (tmp_path / "cell_layout.csv").open(encoding="utf-8") as fh:
        rows = list(csv.DictReader(fh))
    assert len(rows) == 9 and rows[0]["rank"] == "0" and rows[0]["feasible"] == "True"
    best = parse_request(json.loads((tmp_path / "cell_layout_best.json").read_text()))
    right = next(r for r in best.robots if r.name == "right")
    assert right.base.position[:2] == [float(rows[0]["right.x"]), float(rows[0]["right.y"])]
    assert best.obstacles and best.obstacles[0].name == "pillar"
