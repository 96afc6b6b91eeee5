"""Fixtures of the viewer tests: the three examples' plans and a headless Chromium.

The browser is Debian's ``chromium`` (``/usr/bin/chromium``, installed by ``.ci/run``)
driven by Playwright; every request that leaves the page for anything but a ``file:``,
``data:``, ``blob:`` URL or the loopback interface is aborted and recorded.
"""

from __future__ import annotations

import importlib.util
import json
from collections.abc import Iterator
from pathlib import Path
from typing import Any
from urllib.parse import urlsplit

import pytest

import kdqp
import kdqp.models
import kdqp.schemas
from kdqp.paper import paper_request

try:  # the demo scenes moved from kdqp.collision.scenes to kdqp.scenes
    from kdqp.scenes import scene_request
except ImportError:  # pragma: no cover - before the move
    from kdqp.collision.scenes import scene_request  # type: ignore[no-redef]

ROOT = Path(__file__).absolute().parents[2]
CHROMIUM = "/usr/bin/chromium"
CHROMIUM_ARGS = ["--headless", "--no-sandbox", "--disable-gpu", "--use-angle=swiftshader",
                 "--enable-unsafe-swiftshader", "--disable-background-networking",
                 "--disable-component-update", "--disable-sync", "--no-first-run"]
VIEWPORT = {"width": 1280, "height": 760}


def _tray_request() -> dict[str, Any]:
    spec = importlib.util.spec_from_file_location("dual_panda_tray",
                                                  ROOT / "examples" / "dual_panda_tray.py")
    assert spec is not None and spec.loader is not None
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    request: dict[str, Any] = module.build_request()[0]
    return request


def _requests() -> dict[str, dict[str, Any]]:
    return {"pillar": scene_request("qp", corrector_iterations=2), "paper": paper_request(),
            "tray": _tray_request()}


@pytest.fixture(scope="session")
def plans() -> dict[str, tuple[dict[str, Any], dict[str, Any]]]:
    """``{name: (request, result JSON)}`` of the pillar, paper-carry and tray examples."""
    out = {}
    for name, request in _requests().items():
        result = kdqp.plan(request)
        assert result.status == "ok", (name, result.message)
        out[name] = (request, json.loads(result.model_dump_json()))
    return out


CUBE_OBJ = "".join(f"v {x} {y} {z}\n" for x in (-0.05, 0.05) for y in (-0.05, 0.05)
                   for z in (0.0, 0.3)) + "".join(
    f"f {a} {b} {c}\n" for a, b, c in [(1, 2, 4), (1, 4, 3), (5, 7, 8), (5, 8, 6), (1, 5, 6),
                                       (1, 6, 2), (3, 4, 8), (3, 8, 7), (1, 3, 7), (1, 7, 5),
                                       (2, 6, 8), (2, 8, 4)])
ARM_URDF = """<robot name="arm">
  <link name="base"/>
  <link name="l1">
    <visual><origin xyz="0 0 0"/><geometry><mesh filename="meshes/cube.obj"/></geometry></visual>
    <collision><geometry><cylinder radius="0.04" length="0.3"/></geometry></collision>
  </link>
  <link name="l2">
    <visual><origin xyz="0.1 0 0"/><geometry><box size="0.2 0.04 0.04"/></geometry></visual>
  </link>
  <link name="tool"/>
  <joint name="j1" type="revolute"><parent link="base"/><child link="l1"/>
    <axis xyz="0 0 1"/><limit lower="-3" upper="3" velocity="2" effort="1"/></joint>
  <joint name="j2" type="revolute"><parent link="l1"/><child link="l2"/>
    <origin xyz="0 0 0.3"/><axis xyz="0 1 0"/>
    <limit lower="-3" upper="3" velocity="2" effort="1"/></joint>
  <joint name="j3" type="fixed"><parent link="l2"/><child link="tool"/>
    <origin xyz="0.2 0 0"/></joint>
</robot>"""




@pytest.fixture(scope="session")
def urdf_arm(tmp_path_factory: pytest.TempPathFactory
             ) -> tuple[dict[str, Any], dict[str, Any], Path]:
    """A 2-joint URDF arm whose links have ``<visual>`` shapes (a mesh file beside it):
    ``(request, result JSON, mesh folder)``."""
    folder = tmp_path_factory.mktemp("urdf-arm")
    (folder / "meshes").mkdir()
    (folder / "meshes" / "cube.obj").write_text(CUBE_OBJ)
    spec = kdqp.models.from_urdf(ARM_URDF, "base", "tool")
    joints = [kdqp.Joint(kdqp.JointType(j.type), tuple(j.axis), tuple(j.point))  # type: ignore[arg-type]
              for j in spec.joints]
    tool = kdqp.Robot("arm", joints, spec.tool.matrix()).tool_in_world([0.2, 0.5])
    start = kdqp.schemas.Pose.from_matrix(tool).model_dump()
    end = {**start, "position": [start["position"][0], start["position"][1] + 0.05,
                                 start["position"][2]]}
    request = {"robots": [{"name": "arm", "urdf": ARM_URDF, "base_link": "base",
                           "tool_link": "tool", "q0": [0.2, 0.5]}], "dt": 0.05,
               "task": {"kind": "track", "tools": [{
                   "robot": "arm", "virtual_chain": {"type": "3P3R",
                                                     "free": ["Px", "Rx", "Ry", "Rz"]},
                   "trajectory": {"times": [0.0, 1.0], "poses": [start, end]}}]}}
    result = kdqp.plan(request)
    assert result.status == "ok", result.message
    return request, json.loads(result.model_dump_json()), folder


@pytest.fixture(scope="session")
def shots(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """Folder of the screenshots kept as test artefacts."""
    return tmp_path_factory.mktemp("viewer-screenshots", numbered=False)


def allowed(url: str) -> bool:
    """Whether a page may load ``url``: local files, inline data, the loopback interface."""
    parts = urlsplit(url)
    if parts.scheme in ("file", "data", "blob", "about"):
        return True
    return parts.scheme in ("http", "https", "ws") and parts.hostname in (
        "127.0.0.1", "localhost", "::1")


class Tab:
    """A page with the network blocked and its console errors and blocked URLs recorded."""

    def __init__(self, page: Any) -> None:
        self.page = page
        self.errors: list[str] = []
        self.blocked: list[str] = []
        page.on("console", lambda m: self.errors.append(m.text) if m.type == "error" else None)
        page.on("pageerror", lambda e: self.errors.append(str(e)))
        page.route("**/*", self._route)

    def _route(self, route: Any) -> None:
        url = route.request.url
        if allowed(url):
            route.continue_()
        else:
            self.blocked.append(url[:100])
            route.abort()


@pytest.fixture(scope="session")
def browser() -> Iterator[Any]:
    """Headless Debian Chromium (never a downloaded browser)."""
    from playwright.sync_api import sync_playwright

    with sync_playwright() as pw:
        chromium = pw.chromium.launch(executable_path=CHROMIUM, args=CHROMIUM_ARGS,
                                      timeout=60_000)
        yield chromium
        chromium.close()


@pytest.fixture
def tab(browser: Any) -> Iterator[Tab]:
    """A fresh page (own context) with the network blocked."""
    context = browser.new_context(viewport=VIEWPORT)
    page = context.new_page()
    page.set_default_timeout(30_000)
    yield Tab(page)
    context.close()
