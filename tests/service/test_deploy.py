"""What deploys the service: ``server/`` is an ASGI entry and files, not a package."""

from __future__ import annotations

import os
import re
import subprocess
import sys
from pathlib import Path
from typing import Any

from fastapi import FastAPI
from uvicorn.importer import import_from_string

ROOT = Path(__file__).resolve().parents[2]


def _python(code: str, cwd: Path, **env: str) -> subprocess.CompletedProcess[str]:
    return subprocess.run([sys.executable, "-c", code], cwd=cwd, capture_output=True,
                          text=True, timeout=120, check=False, env=env or None)


def test_asgi_entry_from_the_repository() -> None:
    """``uvicorn server.asgi:app`` (run from the repository) finds the app."""
    run = _python("from fastapi import FastAPI; import server.asgi as a; "
                  "assert isinstance(a.app, FastAPI); print(a.app.title)", ROOT)
    assert run.returncode == 0, run.stderr[-2000:]
    assert run.stdout.strip() == "kdqp planning service"


def test_factory_entry() -> None:
    """``uvicorn --factory kdqp.service.app:create_app`` finds the factory."""
    factory = import_from_string("kdqp.service.app:create_app")
    assert isinstance(factory(), FastAPI)


def test_server_is_not_an_installed_package(tmp_path: Path) -> None:
    text = (ROOT / "pyproject.toml").read_text()  # (tomllib is Python ≥ 3.11)
    find = re.search(r"\[tool\.setuptools\.packages\.find\]\s*include\s*=\s*\[(.*?)\]",
                     text, re.S)
    mypy = re.search(r"\[tool\.mypy\]\n(?:[^\n]*\n)*?packages\s*=\s*\[(.*?)\]", text)
    assert find is not None and mypy is not None
    assert '"kdqp*"' in find.group(1) and "server" not in find.group(1)
    assert '"kdqp"' in mypy.group(1) and "server" not in mypy.group(1)
    assert not (ROOT / "server" / "__init__.py").exists()
    # outside the repository (and without PYTHONPATH) nothing answers to the name
    run = _python("import importlib.util; print(importlib.util.find_spec('server'))",
                  tmp_path, PATH=os.environ.get("PATH", ""))
    assert run.returncode == 0 and run.stdout.strip() == "None", run.stdout + run.stderr


def test_env_example_names_real_settings(monkeypatch: Any) -> None:
    """Every variable of ``server/kdqp.env.example`` is a setting, and the file loads."""
    from kdqp.service.settings import Settings

    names = set()
    for raw in (ROOT / "server" / "kdqp.env.example").read_text().splitlines():
        line = raw.strip().lstrip("# ").strip()  # commented-out ones are settings too
        if line.startswith("KDQP_") and "=" in line:
            key, value = line.split("=", 1)
            names.add(key)
            if not raw.lstrip().startswith("#"):
                monkeypatch.setenv(key, value)
    fields = {f"KDQP_{name.upper()}" for name in Settings.model_fields}
    assert names and names <= fields, names - fields
    assert Settings().max_result_mb == 64
