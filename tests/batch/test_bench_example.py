"""examples/bench_batch.py runs (a small smoke run; its figures are not asserted)."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[2]


def test_bench_batch_writes_its_table_and_json(tmp_path: Path) -> None:
    out = tmp_path / "bench.json"
    run = subprocess.run([sys.executable, str(ROOT / "examples" / "bench_batch.py"),
                          "--plans", "4", "--dt", "0.1", "--no-ray", "--json", str(out)],
                         capture_output=True, text=True, timeout=300)
    assert run.returncode == 0, run.stderr[-2000:]
    assert "speed-up 2 workers" in run.stdout
    doc = json.loads(out.read_text())
    assert doc["plans"] == 4 and doc["samples"] == 64
    assert doc["local_1"]["steady_plans_per_s"] > 0 and doc["local_2"]["result_bytes"] > 0
