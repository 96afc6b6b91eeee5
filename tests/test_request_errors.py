"""Every validation error of a request comes back, each with its field (library, CLI, client)."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import pytest

import kdqp
from kdqp.client import RemoteRequestError, remote_error
from kdqp.errors import RequestError
from kdqp.service.errors import kdqp_error_answer

BAD = {"robots": [{"model": "panda"}]}


def test_request_error_lists_every_field() -> None:
    with pytest.raises(RequestError) as info:
        kdqp.parse_request(BAD)
    fields = [e["field"] for e in info.value.errors]
    assert "robots[0].name" in fields and "task" in fields
    assert info.value.field == fields[0] and info.value.reason == info.value.errors[0]["reason"]
    assert all(e["reason"] for e in info.value.errors)


def test_a_single_error_lists_itself() -> None:
    err = RequestError("dt", "must be positive")
    assert err.errors == [{"field": "dt", "reason": "must be positive"}]


def test_the_422_body_lists_every_field_and_the_client_reads_them() -> None:
    with pytest.raises(RequestError) as info:
        kdqp.parse_request(BAD)
    status, body = kdqp_error_answer(info.value)
    assert status == 422
    listed = body["error"]["errors"]
    assert [e["field"] for e in listed] == [e["field"] for e in info.value.errors]
    assert body["error"]["field"] == listed[0]["field"]
    remote = remote_error(status, body)
    assert isinstance(remote, RemoteRequestError)
    assert [e["field"] for e in remote.errors] == [e["field"] for e in listed]


def test_the_cli_prints_every_field(tmp_path: Path) -> None:
    path = tmp_path / "bad.json"
    path.write_text(json.dumps(BAD))
    out = subprocess.run([sys.executable, "-m", "kdqp.cli", "plan", str(path)],
                         capture_output=True, text=True, timeout=120, check=False)
    assert out.returncode == 2
    assert "robots[0].name" in out.stderr and "task:" in out.stderr


def test_version_flag_prints_the_version() -> None:
    out = subprocess.run([sys.executable, "-m", "kdqp.cli", "--version"], capture_output=True,
                         text=True, timeout=120, check=False)
    assert out.returncode == 0 and out.stdout.strip() == f"kdqp {kdqp.__version__}"
