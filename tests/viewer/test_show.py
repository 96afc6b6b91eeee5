"""``kdqp.viewer.show``: a local page outside notebooks, an inline iframe inside one."""

from __future__ import annotations

import html
import sys
import types
from pathlib import Path
from typing import Any

import httpx
import pytest

from kdqp.viewer import show
from kdqp.viewer.local import SERVED, stop_all
from tests.viewer.conftest import Tab


def test_show_serves_the_page_on_loopback(plans: Any, monkeypatch: pytest.MonkeyPatch) -> None:
    opened: list[str] = []
    monkeypatch.setattr("webbrowser.open", lambda url: opened.append(url))
    request, result = plans["paper"]
    url = show(request, result)
    assert url.startswith("http://127.0.0.1:") and opened == [url]
    page = httpx.get(url, timeout=5.0)
    assert page.status_code == 200 and 'id="kdqp-data"' in page.text
    stop_all()
    assert SERVED == []
    with pytest.raises(httpx.TransportError):
        httpx.get(url, timeout=1.0)


def test_show_in_a_notebook_returns_an_inline_display(plans: Any, tab: Tab, tmp_path: Path,
                                                      monkeypatch: pytest.MonkeyPatch) -> None:
    class ZMQInteractiveShell:  # what Jupyter's kernel runs
        pass

    class HTML:
        def __init__(self, data: str) -> None:
            self.data = data

    ipython = types.ModuleType("IPython")
    ipython.get_ipython = ZMQInteractiveShell  # type: ignore[attr-defined]
    display = types.ModuleType("IPython.display")
    display.HTML = HTML  # type: ignore[attr-defined]
    monkeypatch.setitem(sys.modules, "IPython", ipython)
    monkeypatch.setitem(sys.modules, "IPython.display", display)
    monkeypatch.setattr("webbrowser.open", lambda url: pytest.fail("no browser in notebooks"))
    request, result = plans["paper"]
    out = show(request, result, title="cell")
    assert isinstance(out, HTML) and out.data.startswith("<iframe srcdoc=\"")
    inner = html.unescape(out.data.split('srcdoc="', 1)[1].split('" style=', 1)[0])
    assert inner.startswith("<!doctype html>") and "kdqp viewer — cell" in inner
    cell = tmp_path / "notebook.html"  # the cell's output as a notebook page holds it
    cell.write_text(f"<!doctype html><html><body><h1>notebook</h1>{out.data}</body></html>")
    tab.page.goto(cell.as_uri())
    frame = tab.page.frame_locator("iframe")
    frame.locator("body[data-ready='1']").wait_for()
    assert frame.locator("#time-readout").inner_text().startswith("t = 0.000 s")
    assert tab.errors == [] and tab.blocked == []
