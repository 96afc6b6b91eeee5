"""The viewer and the docs pages served by the service, in Chromium with the network
blocked, and the routes' error answers (404, 409, 422, 401; never a 500)."""

from __future__ import annotations

import copy
import json
import threading
import time
from collections.abc import Iterator
from typing import Any

import httpx
import pytest
from pydantic import SecretStr

from kdqp.service.app import create_app
from kdqp.service.settings import Settings
from kdqp.service.state import TEST_HOOK_HEADER
from kdqp.service.testing import free_port
from tests.viewer.conftest import VIEWPORT, Tab

TOKEN = "viewer-test-token"
AUTH = {"Authorization": f"Bearer {TOKEN}"}


@pytest.fixture(scope="module")
def service() -> Iterator[str]:
    """The service on a free loopback port (uvicorn in a thread), stopped at the end."""
    import uvicorn

    settings = Settings(workers=1, queue_size=4, plan_timeout_s=30, test_hooks=True,
                        api_token=SecretStr(TOKEN), max_body_bytes=20_000_000)
    port = free_port()
    server = uvicorn.Server(uvicorn.Config(create_app(settings), host="127.0.0.1",
                                           port=port, log_level="warning"))
    thread = threading.Thread(target=server.run, daemon=True)
    thread.start()
    url = f"http://127.0.0.1:{port}"
    deadline = time.monotonic() + 60
    while not server.started and time.monotonic() < deadline:
        time.sleep(0.05)
    assert server.started
    yield url
    server.should_exit = True
    thread.join(timeout=30)


def error_of(response: httpx.Response) -> dict[str, Any]:
    body = response.json()
    assert set(body) == {"error"}, body
    error: dict[str, Any] = body["error"]
    return error


def wait_done(url: str, job_id: str, timeout: float = 60.0) -> dict[str, Any]:
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        job: dict[str, Any] = httpx.get(f"{url}/v1/plans/{job_id}", headers=AUTH).json()
        if job["state"] in ("done", "failed", "cancelled"):
            return job
        time.sleep(0.05)
    raise AssertionError(f"job {job_id} not finished after {timeout} s")


def test_posted_pair_is_a_page_and_bad_pairs_are_422(service: str, plans: Any) -> None:
    request, result = plans["pillar"]
    good = httpx.post(f"{service}/v1/view", json={"request": request, "result": result},
                      headers=AUTH, timeout=60)
    assert good.status_code == 200 and good.headers["content-type"].startswith("text/html")
    assert 'id="kdqp-data"' in good.text
    wrong = copy.deepcopy(result)
    wrong["robots"][0]["q"] = [row[:6] for row in wrong["robots"][0]["q"]]
    bad = httpx.post(f"{service}/v1/view", json={"request": request, "result": wrong},
                     headers=AUTH, timeout=60)
    assert bad.status_code == 422
    assert error_of(bad)["field"] == "result.robots[0].q"
    other = httpx.post(f"{service}/v1/view", json={"request": request,
                                                   "result": plans["tray"][1]},
                       headers=AUTH, timeout=60)
    assert other.status_code == 422 and error_of(other)["type"] == "ViewerError"
    text = json.dumps({"request": request, "result": result})
    cut = httpx.post(f"{service}/v1/view", content=text[: len(text) // 2].encode(),
                     headers={**AUTH, "Content-Type": "application/json"}, timeout=60)
    assert cut.status_code == 422 and "JSON" in error_of(cut)["message"]
    half = httpx.post(f"{service}/v1/view", json={"request": request}, headers=AUTH)
    assert half.status_code == 422 and error_of(half)["field"] == "request"
    anonymous = httpx.post(f"{service}/v1/view", json={"request": request, "result": result})
    assert anonymous.status_code == 401 and error_of(anonymous)["type"] == "Unauthorized"


def test_job_view_unknown_running_done(service: str, plans: Any, browser: Any) -> None:
    unknown = httpx.get(f"{service}/v1/plans/nope/view", headers=AUTH)
    assert unknown.status_code == 404 and error_of(unknown)["field"] == "job_id"
    request, result = plans["pillar"]
    started = httpx.post(f"{service}/v1/plans", json=request,
                         headers={**AUTH, TEST_HOOK_HEADER: "sleep:2"}, timeout=60)
    assert started.status_code == 202
    job_id = started.json()["id"]
    early = httpx.get(f"{service}/v1/plans/{job_id}/view", headers=AUTH)
    assert early.status_code == 409 and "not done" in error_of(early)["message"]
    assert httpx.get(f"{service}/v1/plans/{job_id}/view").status_code == 401
    assert wait_done(service, job_id)["state"] == "done"
    context = browser.new_context(viewport=VIEWPORT, extra_http_headers=AUTH)
    try:
        tab = Tab(context.new_page())
        tab.page.goto(f"{service}/v1/plans/{job_id}/view")
        tab.page.wait_for_selector("body[data-ready='1']", timeout=30_000)
        figures = result["diagnostics"]["step_min_clearance_m"]
        k = figures.index(min(figures))
        tab.page.locator("#time").fill(str(k))
        tab.page.wait_for_function(f"window.kdqpViewer.sample() === {k}")
        assert tab.page.locator("#clearance").inner_text() == f"{1e3 * figures[k]:.3f} mm"
        assert tab.errors == [] and tab.blocked == []
    finally:
        context.close()


@pytest.mark.parametrize(("path", "text"), [("/docs", "kdqp planning service"),
                                             ("/redoc", "kdqp planning service")])
def test_docs_render_offline(path: str, text: str, service: str, browser: Any,
                             shots: Any) -> None:
    context = browser.new_context(viewport=VIEWPORT, extra_http_headers=AUTH)
    try:
        tab = Tab(context.new_page())
        tab.page.goto(f"{service}{path}")
        tab.page.wait_for_function(
            "document.body.innerText.includes('/v1/view') && "
            f"document.body.innerText.includes({text!r})", timeout=30_000)
        tab.page.screenshot(path=str(shots / f"service{path.replace('/', '-')}.png"))
        assert tab.blocked == [] and tab.errors == []
    finally:
        context.close()
    assert httpx.get(f"{service}/v1/assets/nothing.js").status_code == 404
    asset = httpx.get(f"{service}/v1/assets/swagger-ui.css")  # public: no token
    assert asset.status_code == 200 and asset.headers["content-type"].startswith("text/css")


def test_kdqp_view_of_a_service_job(service: str, plans: Any, tmp_path: Any,
                                    capsys: pytest.CaptureFixture[str]) -> None:
    from kdqp.cli import main

    request, _ = plans["tray"]
    req = tmp_path / "tray.json"
    req.write_text(json.dumps(request))
    job_id = httpx.post(f"{service}/v1/plans", json=request, headers=AUTH,
                        timeout=60).json()["id"]
    assert wait_done(service, job_id)["state"] == "done"
    out = tmp_path / "job.html"
    base = ["view", str(req), "--server", service, "--html", str(out)]
    assert main([*base, "--job", job_id, "--token", TOKEN]) == 0
    assert 'id="kdqp-data"' in out.read_text()
    assert main([*base, "--job", "nope", "--token", TOKEN]) == 2
    assert "unknown or expired job" in capsys.readouterr().err
    assert main([*base, "--job", job_id, "--token", "wrong"]) == 2
    assert "token" in capsys.readouterr().err
    own = tmp_path / "own.html"  # without REQUEST.json: the service's own page of the job
    assert main(["view", "--server", service, "--job", job_id, "--token", TOKEN, "--html",
                 str(own)]) == 0
    assert 'id="kdqp-data"' in own.read_text()
    assert main(["view", "--server", service, "--job", "nope", "--token", TOKEN]) == 2
    assert "unknown or expired job (HTTP 404)" in capsys.readouterr().err
    assert main(["view", "--server", service, "--job", job_id]) == 2  # no token
    assert "(HTTP 401)" in capsys.readouterr().err
    nobody = f"http://127.0.0.1:{free_port()}"
    assert main(["view", "--server", nobody, "--job", job_id]) == 3
    assert "cannot reach" in capsys.readouterr().err
    slow = httpx.post(f"{service}/v1/plans", json=request,
                      headers={**AUTH, TEST_HOOK_HEADER: "sleep:2"}, timeout=60).json()["id"]
    assert main([*base, "--job", slow, "--token", TOKEN]) == 2
    assert "not done" in capsys.readouterr().err
    wait_done(service, slow)
