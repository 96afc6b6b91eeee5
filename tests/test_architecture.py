"""The one-way architecture: import-linter's contracts (pyproject.toml) hold, and fail when
a low layer imports a high one."""

from __future__ import annotations

import os
import shutil
import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
LINT = Path(sys.executable).parent / "lint-imports"


def _lint(root: Path) -> subprocess.CompletedProcess[str]:
    env = {**os.environ, "PYTHONPATH": str(root)}
    return subprocess.run([str(LINT), "--no-cache", str(root / "pyproject.toml")], cwd=root,
                          env=env, capture_output=True, text=True, timeout=300, check=False)


def test_contracts_hold() -> None:
    run = _lint(ROOT)
    assert run.returncode == 0, run.stdout[-3000:] + run.stderr[-2000:]
    assert "0 broken" in run.stdout


def test_a_planner_importing_the_schema_breaks_them(tmp_path: Path) -> None:
    """A deliberate violation (the planner reading the wire schema) fails both contracts."""
    shutil.copytree(ROOT / "kdqp", tmp_path / "kdqp",
                    ignore=shutil.ignore_patterns("*.so", "__pycache__", "static", "data"))
    shutil.copy(ROOT / "pyproject.toml", tmp_path / "pyproject.toml")
    planner = tmp_path / "kdqp" / "planner.py"
    planner.write_text(planner.read_text().replace(
        "from kdqp.config import SolverConfig\n",
        "from kdqp.config import SolverConfig\nfrom kdqp.schemas import PlanRequest  # noqa\n"))
    run = _lint(tmp_path)
    assert run.returncode != 0
    assert "kdqp.planner is not allowed to import kdqp.schemas" in run.stdout
    assert "2 broken" in run.stdout
