"""The ``kdqp`` command line, run as a subprocess."""

from __future__ import annotations

import json
import subprocess
import sys
from collections.abc import Iterator
from pathlib import Path

import numpy as np
import pytest

import kdqp
from kdqp.paper import paper_request
from kdqp.service.testing import ServerProcess, free_port, serve

PNG_MAGIC = b"\x89PNG\r\n\x1a\n"


def kdqp_cli(*args: str, stdin: str | None = None,
             timeout: float = 120) -> subprocess.CompletedProcess[str]:
    return subprocess.run([sys.executable, "-m", "kdqp.cli", *args], capture_output=True,
                          text=True, input=stdin, timeout=timeout)


@pytest.fixture(scope="module")
def server() -> Iterator[ServerProcess]:
    with serve({"KDQP_LOG_LEVEL": "warning"}, workers=1) as srv:
        yield srv


@pytest.fixture
def request_file(tmp_path: Path) -> Path:
    path = tmp_path / "request.json"
    path.write_text(json.dumps(paper_request(dt=0.05)))
    return path


def assert_same_as_in_process(result_path: Path) -> None:
    remote = kdqp.PlanResult.model_validate_json(result_path.read_text()).arrays()
    local = kdqp.plan(paper_request(dt=0.05)).arrays()
    assert remote.status == "ok"
    for a, b in zip(remote.robots, local.robots, strict=True):
        np.testing.assert_allclose(a.q, b.q, rtol=0, atol=1e-9)


def test_entry_point_installed() -> None:
    script = Path(sys.executable).parent / "kdqp"
    assert script.is_file()
    out = subprocess.run([str(script), "robots"], capture_output=True, text=True, timeout=60)
    assert out.returncode == 0 and "roboturb" in out.stdout.split()


def test_robots() -> None:
    out = kdqp_cli("robots")
    assert out.returncode == 0 and "roboturb" in out.stdout.split()
    one = kdqp_cli("robots", "roboturb")
    assert one.returncode == 0
    spec = kdqp.schemas.RobotSpec.model_validate_json(one.stdout)
    assert len(spec.joints) == 7
    missing = kdqp_cli("robots", "nope")
    assert missing.returncode == 2 and "unknown robot model" in missing.stderr


def test_plan_in_process_with_output_and_plot(request_file: Path, tmp_path: Path) -> None:
    out, png = tmp_path / "result.json", tmp_path / "q.png"
    run = kdqp_cli("plan", str(request_file), "-o", str(out), "--plot", str(png))
    assert run.returncode == 0, run.stderr
    assert "ok: 127 samples" in run.stderr
    assert_same_as_in_process(out)
    assert png.read_bytes()[:8] == PNG_MAGIC


def test_plan_to_stdout_and_stdin(request_file: Path) -> None:
    run = kdqp_cli("plan", "-", "--no-progress", stdin=request_file.read_text())
    assert run.returncode == 0, run.stderr
    assert json.loads(run.stdout)["status"] == "ok"


def test_plan_infeasible_exit_1(tmp_path: Path) -> None:
    request = paper_request(dt=0.1)
    for robot in request["robots"]:
        for joint in robot["joints"]:
            joint["max_velocity"] = 1e-3
    path, out = tmp_path / "r.json", tmp_path / "o.json"
    path.write_text(json.dumps(request))
    run = kdqp_cli("plan", str(path), "-o", str(out))
    assert run.returncode == 1 and "infeasible" in run.stderr
    assert json.loads(out.read_text())["status"] == "infeasible"


@pytest.mark.parametrize(("content", "message"), [
    (None, "cannot read"),
    ("{not json", "is not valid JSON"),
    ('{"dt": NaN}', "non-finite number NaN"),
    ("[1, 2]", "a request is a JSON object"),
    (json.dumps({**paper_request(dt=0.1), "dt": -1}), "dt:"),
    (json.dumps({**paper_request(dt=0.1), "bogus": 1}), "bogus"),
])
def test_plan_bad_input_exit_2(tmp_path: Path, content: str | None, message: str) -> None:
    path = tmp_path / "bad.json"
    if content is not None:
        path.write_text(content)
    run = kdqp_cli("plan", str(path))
    assert run.returncode == 2
    assert run.stderr.startswith("kdqp plan: error:") and message in run.stderr
    assert "Traceback" not in run.stderr
    assert run.stdout == ""


def test_usage_errors_exit_2() -> None:
    assert kdqp_cli().returncode == 2
    bad = kdqp_cli("serve", "--port", "99999")
    assert bad.returncode == 2 and "invalid settings" in bad.stderr


@pytest.mark.slow  # a real kdqp serve
def test_plan_through_server(server: ServerProcess, request_file: Path, tmp_path: Path) -> None:
    out = tmp_path / "result.json"
    run = kdqp_cli("plan", str(request_file), "--server", server.url, "-o", str(out))
    assert run.returncode == 0, run.stderr
    assert_same_as_in_process(out)
    prog = kdqp_cli("plan", str(request_file), "--server", server.url, "--progress",
                    "-o", str(out))
    assert prog.returncode == 0 and "sample" in prog.stderr  # the tqdm bar
    robots = kdqp_cli("robots", "--server", server.url)
    assert robots.returncode == 0 and "roboturb" in robots.stdout.split()


@pytest.mark.slow  # a real kdqp serve
def test_plan_through_server_errors(server: ServerProcess, tmp_path: Path) -> None:
    path = tmp_path / "bad.json"
    request = paper_request(dt=0.1)
    request["robots"][0]["joints"][1]["axis"] = [0, 0, 0]
    path.write_text(json.dumps(request))
    run = kdqp_cli("plan", str(path), "--server", server.url)
    assert run.returncode == 2 and "robots[0].joints[1].axis" in run.stderr
    assert "HTTP 422" in run.stderr
    down = kdqp_cli("plan", str(path), "--server", f"http://127.0.0.1:{free_port()}")
    assert down.returncode == 3 and "cannot reach the service" in down.stderr


def test_bench_runs_script(tmp_path: Path) -> None:
    script = tmp_path / "bench.py"
    script.write_text("import sys\nprint('ARGS', sys.argv[1:])\nsys.exit(4)\n")
    run = kdqp_cli("bench", "--script", str(script), "--", "--quick", "x")
    assert run.returncode == 4 and "ARGS ['--quick', 'x']" in run.stdout
    missing = kdqp_cli("bench", "--script", str(tmp_path / "none.py"))
    assert missing.returncode == 2 and "not found" in missing.stderr


def test_plan_converts_a_mesh_urdf_file_here(tmp_path: Path) -> None:
    """`kdqp plan` reads a URDF robot's meshes itself (hulls within --max-hull-vertices)
    and plans with its collision shapes; a bad budget is a usage error."""
    from tests.test_client_meshes import PACKAGES, PANDA, panda_request

    request = panda_request(str(PANDA))
    path = tmp_path / "mesh.json"
    path.write_text(json.dumps(request))
    package = next(iter(PACKAGES))
    out = kdqp_cli("plan", str(path), "--package-dir", f"{package}={PACKAGES[package]}",
                   "--max-hull-vertices", "12", "-o", str(tmp_path / "r.json"))
    assert out.returncode == 0, out.stderr
    result = json.loads((tmp_path / "r.json").read_text())
    d = result["diagnostics"]
    assert result["status"] == "ok" and d["min_clearance_m"] is not None
    assert d["max_hull_error_m"] > 0.0 and d["setup_time_s"] > 0.0
    bad = kdqp_cli("plan", str(path), "--max-hull-vertices", "2")
    assert bad.returncode == 2 and "--max-hull-vertices" in bad.stderr
