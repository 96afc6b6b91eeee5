"""The viewer page in a real headless Chromium, with the network blocked."""

from __future__ import annotations

import copy
import io
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from PIL import Image

from kdqp.viewer import MeshFiles, write_html
from tests.viewer.conftest import Tab

EXAMPLES = ["pillar", "paper", "tray"]


def open_page(tab: Tab, path: Path) -> None:
    """Load a viewer file and wait until its first frame is drawn."""
    tab.page.goto(path.as_uri())
    tab.page.wait_for_selector("body[data-ready='1']")
    tab.page.wait_for_timeout(150)  # one animation frame or more


def canvas_pixels(tab: Tab, keep: Path | None = None) -> Any:
    """RGB pixels (H×W×3, uint8) of the 3D view; saved as PNG to ``keep`` if given."""
    png = tab.page.locator("#view canvas").screenshot()
    if keep is not None:
        keep.write_bytes(png)
    return np.asarray(Image.open(io.BytesIO(png)).convert("RGB"))


def set_sample(tab: Tab, k: int) -> None:
    """Move the time slider to sample ``k`` as a user would (input events)."""
    tab.page.locator("#time").fill(str(k))
    tab.page.wait_for_function(f"window.kdqpViewer.sample() === {k}")
    tab.page.wait_for_timeout(150)


@pytest.mark.parametrize("name", EXAMPLES)
def test_page_loads_offline_and_draws(name: str, plans: Any, tab: Tab, shots: Path,
                                      tmp_path: Path) -> None:
    request, result = plans[name]
    path = write_html(request, result, tmp_path / f"{name}.html")
    open_page(tab, path)
    assert tab.errors == []
    assert tab.blocked == []  # the page asked nothing of the network
    pixels = canvas_pixels(tab, shots / f"{name}.png")
    tab.page.screenshot(path=str(shots / f"{name}-page.png"))
    assert pixels.shape[0] > 400 and pixels.shape[1] > 600
    background = np.array([0xF4, 0xF5, 0xF7])
    differs = np.any(np.abs(pixels.astype(int) - background) > 12, axis=2)
    # Not blank: robots and dressing cover a real share of the view, in many colours.
    assert differs.mean() > 0.03
    assert float(pixels.std()) > 10.0
    colours = np.unique(pixels.reshape(-1, 3) // 16, axis=0)
    assert len(colours) > 30
    legend = tab.page.locator("#segment-legend")
    assert legend.is_visible() == (name != "paper")  # the paper carry checks no pair
    n_samples = len(result["t"])
    text = tab.page.locator("#time-readout").inner_text()
    assert f"sample 1/{n_samples}" in text and f"{result['t'][-1]:.3f} s" in text


def test_time_slider_moves_the_robots_only(plans: Any, tab: Tab, shots: Path,
                                           tmp_path: Path) -> None:
    request, result = plans["pillar"]
    open_page(tab, write_html(request, result, tmp_path / "pillar.html"))
    k1, k2 = 0, len(result["t"]) // 2
    before = canvas_pixels(tab).astype(int)
    set_sample(tab, k2)
    after = canvas_pixels(tab, shots / "pillar-mid.png").astype(int)
    box = tab.page.evaluate(f"window.kdqpViewer.screenBox([{k1}, {k2}])")
    scale = before.shape[1] / tab.page.evaluate("document.querySelector('#view').clientWidth")
    changed = np.any(np.abs(after - before) > 8, axis=2)
    inside = np.zeros_like(changed)
    top, bottom = (max(int(box[k] * scale) + d, 0) for k, d in (("top", -3), ("bottom", 4)))
    left, right = (max(int(box[k] * scale) + d, 0) for k, d in (("left", -3), ("right", 4)))
    inside[top:bottom, left:right] = True
    assert changed[inside].sum() > 500  # the arms moved on screen
    assert changed[~inside].sum() == 0  # nothing else did (grid, pillar, path, camera)
    assert inside.mean() < 0.9  # the region is a real part of the view, not all of it
    assert tab.errors == []


@pytest.mark.parametrize("name", ["pillar", "tray"])
def test_clearance_readout_is_the_plans_figure(name: str, plans: Any, tab: Tab,
                                               tmp_path: Path) -> None:
    request, result = plans[name]
    figures = result["diagnostics"]["step_min_clearance_m"]
    k = int(np.argmin(figures))
    assert figures[k] == pytest.approx(result["diagnostics"]["min_clearance_m"])
    open_page(tab, write_html(request, result, tmp_path / f"{name}.html"))
    plot = tab.page.locator("#clearance-plot")  # a click on the clearance plot scrubs
    box = plot.bounding_box()
    assert box is not None
    plot.click(position={"x": box["width"] * k / (len(figures) - 1), "y": box["height"] / 2})
    assert abs(tab.page.evaluate("window.kdqpViewer.sample()") - k) <= 2
    set_sample(tab, k)
    readout = tab.page.locator("#clearance")
    assert float(readout.get_attribute("data-m") or "nan") == pytest.approx(figures[k],
                                                                           abs=1e-9)
    assert readout.inner_text() == f"{1e3 * figures[k]:.3f} mm"
    pair = " – ".join(result["diagnostics"]["closest_pair"])
    assert tab.page.locator("#pair").inner_text() == pair
    assert f"t = {result['t'][k]:.3f} s" in tab.page.locator("#time-readout").inner_text()


def test_play_pause_and_speed(plans: Any, tab: Tab, tmp_path: Path) -> None:
    request, result = plans["paper"]
    open_page(tab, write_html(request, result, tmp_path / "paper.html"))
    tab.page.select_option("#speed", "0.5")  # the whole plan lasts 12 s of playback
    tab.page.click("#play")
    tab.page.wait_for_function("window.kdqpViewer.sample() > 20")
    assert "pause" in tab.page.locator("#play").inner_text()
    tab.page.click("#play")  # pause
    assert "play" in tab.page.locator("#play").inner_text()
    k = tab.page.evaluate("window.kdqpViewer.sample()")
    tab.page.wait_for_timeout(300)
    assert tab.page.evaluate("window.kdqpViewer.sample()") == k
    assert tab.page.locator("#time").input_value() == str(k)
    q = result["robots"][0]["q"][k][0]
    assert tab.page.locator("#robots tr:nth-child(2) td.q").first.inner_text() == f"{q:.3f}"
    assert tab.errors == []


def test_a_failure_is_said_on_the_page(plans: Any, tab: Tab, tmp_path: Path) -> None:
    request, result = plans["paper"]
    path = write_html(request, result, tmp_path / "broken.html")
    text = path.read_text()
    path.write_text(text.replace('"three": "data:text/javascript;base64,', '"three": "data:'
                                 'text/javascript;base64,AAAA', 1))  # a corrupted library
    assert "base64,AAAA" in path.read_text()
    tab.page.goto(path.as_uri())
    tab.page.wait_for_selector("#error")
    assert "could not start" in tab.page.locator("#error").inner_text()


def test_urdf_visuals_with_collision_shapes_on_demand(urdf_arm: Any, tab: Tab,
                                                      shots: Path, tmp_path: Path) -> None:
    request, result, mesh_dir = urdf_arm
    path = write_html(request, result, tmp_path / "urdf.html",
                      mesh_files=MeshFiles(base_dir=mesh_dir))
    open_page(tab, path)
    toggle = tab.page.locator("#show-collision")
    assert toggle.is_visible() and not toggle.is_checked()
    hidden = canvas_pixels(tab, shots / "urdf-visuals.png").astype(int)
    toggle.check()
    tab.page.wait_for_timeout(200)
    shown = canvas_pixels(tab, shots / "urdf-visuals-and-collision.png").astype(int)
    assert np.any(np.abs(shown - hidden) > 8, axis=2).sum() > 100  # the cylinder appears
    assert tab.errors == [] and tab.blocked == []
    plain = write_html(request, result, tmp_path / "plain.html")  # no leave to read files
    open_page(tab, plain)
    assert not tab.page.locator("#show-collision").is_visible()


def test_names_are_text_not_markup(plans: Any, tab: Tab, tmp_path: Path) -> None:
    request, result = copy.deepcopy(plans["paper"])
    evil = '<img src="x" id="injected">'
    request["robots"][0]["name"] = evil
    for grasp in request["task"]["grasps"]:
        if grasp["robot"] == "left":
            grasp["robot"] = evil
    result["robots"][0]["name"] = evil
    request["robots"][0]["joints"][0]["name"] = evil
    open_page(tab, write_html(request, result, tmp_path / "names.html"))
    assert tab.page.locator("#injected").count() == 0
    assert evil in tab.page.locator("#robots").inner_text()
    assert tab.errors == [] and tab.blocked == []
