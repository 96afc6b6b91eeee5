"""``kdqp view``: the offline file, the local server, and clear errors with exit code 2."""

from __future__ import annotations

import argparse
import copy
import json
import socket
import threading
import time
from pathlib import Path
from typing import Any

import httpx
import pytest

from kdqp.viewer.cli import EXIT_INPUT, EXIT_OK, register


def view(argv: list[str]) -> int:
    """Run ``kdqp view ARGV`` through the subcommand's own parser."""
    parser = argparse.ArgumentParser(prog="kdqp")
    register(parser.add_subparsers(dest="command", required=True))
    args = parser.parse_args(["view", *argv])
    code: int = args.run(args)
    return code


@pytest.fixture
def files(plans: Any, tmp_path: Path) -> tuple[Path, Path]:
    request, result = plans["pillar"]
    req, res = tmp_path / "pillar_request.json", tmp_path / "pillar_result.json"
    req.write_text(json.dumps(request))
    res.write_text(json.dumps(result))
    return req, res


def test_html_file_is_written(files: tuple[Path, Path], tmp_path: Path,
                              capsys: pytest.CaptureFixture[str]) -> None:
    out = tmp_path / "view.html"
    assert view([str(files[0]), str(files[1]), "--html", str(out)]) == EXIT_OK
    page = out.read_text()
    assert page.startswith("<!doctype html>") and "kdqp viewer — pillar_request" in page
    assert "wrote" in capsys.readouterr().err


def test_truncated_result_is_a_clear_error(files: tuple[Path, Path], tmp_path: Path,
                                           capsys: pytest.CaptureFixture[str]) -> None:
    text = files[1].read_text()
    files[1].write_text(text[: len(text) // 2])
    out = tmp_path / "view.html"
    assert view([str(files[0]), str(files[1]), "--html", str(out)]) == EXIT_INPUT
    err = capsys.readouterr().err
    assert "result" in err and "not valid JSON" in err and "truncated" in err
    assert not out.exists()


def test_result_of_another_request_names_the_mismatch(
        files: tuple[Path, Path], plans: Any, tmp_path: Path,
        capsys: pytest.CaptureFixture[str]) -> None:
    result = copy.deepcopy(plans["pillar"][1])
    result["robots"][0]["q"] = [row[:5] for row in result["robots"][0]["q"]]
    files[1].write_text(json.dumps(result))
    assert view([str(files[0]), str(files[1]), "--html", str(tmp_path / "x.html")]) == 2
    err = capsys.readouterr().err
    assert "result.robots[0].q" in err and "7 joints" in err


def test_missing_files_and_arguments(files: tuple[Path, Path], tmp_path: Path,
                                     capsys: pytest.CaptureFixture[str]) -> None:
    assert view([str(files[0]), str(tmp_path / "nope.json")]) == EXIT_INPUT
    assert "cannot read result" in capsys.readouterr().err
    assert view([str(files[0])]) == EXIT_INPUT
    assert "RESULT.json" in capsys.readouterr().err
    assert view([str(files[0]), "--job", "abc"]) == EXIT_INPUT
    assert "--server" in capsys.readouterr().err


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        port: int = s.getsockname()[1]
        return port


def test_local_server_serves_the_page_then_stops(files: tuple[Path, Path]) -> None:
    port = free_port()
    codes: list[int] = []
    worker = threading.Thread(target=lambda: codes.append(view(
        [str(files[0]), str(files[1]), "--no-browser", "--port", str(port),
         "--timeout", "8"])), daemon=True)
    worker.start()
    page = None
    for _ in range(80):  # up to 8 s for the page to build and the server to start
        try:
            page = httpx.get(f"http://127.0.0.1:{port}/", timeout=2.0)
            break
        except httpx.TransportError:
            time.sleep(0.1)
    assert page is not None and page.status_code == 200
    assert page.headers["content-type"].startswith("text/html")
    assert 'id="kdqp-data"' in page.text
    assert httpx.get(f"http://127.0.0.1:{port}/other", timeout=2.0).status_code == 404
    worker.join(timeout=15)
    assert codes == [EXIT_OK]
    with pytest.raises(httpx.TransportError):  # stopped by itself
        httpx.get(f"http://127.0.0.1:{port}/", timeout=1.0)


def test_kdqp_main_has_the_view_subcommand(files: tuple[Path, Path], tmp_path: Path,
                                           capsys: pytest.CaptureFixture[str]) -> None:
    from kdqp.cli import main

    out = tmp_path / "main.html"
    assert main(["view", str(files[0]), str(files[1]), "--html", str(out)]) == EXIT_OK
    assert out.stat().st_size > 500_000  # three.js and the data are inside
    files[0].write_text('{"robots": []}')
    assert main(["view", str(files[0]), str(files[1]), "--html", str(out)]) == EXIT_INPUT
    assert "robots" in capsys.readouterr().err


def test_mesh_dir_gives_leave_to_read_urdf_meshes(urdf_arm: Any, tmp_path: Path) -> None:
    request, result, mesh_dir = urdf_arm
    req, res = tmp_path / "arm.json", tmp_path / "arm_result.json"
    req.write_text(json.dumps(request))
    res.write_text(json.dumps(result))
    closed, opened = tmp_path / "closed.html", tmp_path / "opened.html"
    assert view([str(req), str(res), "--html", str(closed)]) == EXIT_OK
    assert view([str(req), str(res), "--html", str(opened), "--mesh-dir", str(mesh_dir)]) == 0
    assert '"visuals":[]' in closed.read_text()
    assert '"visuals":[{"name":"arm/' in opened.read_text()
    assert view([str(req), str(res), "--html", str(opened), "--mesh-dir",
                 str(tmp_path / "none")]) == EXIT_INPUT
