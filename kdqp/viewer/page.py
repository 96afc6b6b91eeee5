"""The viewer page: one self-contained HTML file (three.js, the app and the plan data).

The page loads nothing from the network: three.js (vendored from its npm release, see
``static/three/LICENSE``) is inlined as ``data:`` modules of an import map, the app
(``static/viewer.js``) and the data (JSON from :func:`kdqp.viewer.scene.scene_data`) are
inlined too, so the file opens from disk, from a local server or from the service alike.
"""

from __future__ import annotations

import base64
import html
import json
from functools import lru_cache
from importlib import resources
from string import Template
from typing import Any

#: three.js release shipped in ``static/three`` (``npm pack three@THREE_VERSION``).
THREE_VERSION = "0.180.0"


def static_text(name: str) -> str:
    """Text of a file shipped in ``kdqp/viewer/static`` (``"three/LICENSE"``)."""
    return (resources.files("kdqp.viewer") / "static" / name).read_text(encoding="utf-8")


def static_bytes(name: str) -> bytes:
    """Bytes of a file shipped in ``kdqp/viewer/static`` (``"redoc/redoc.standalone.js"``)."""
    return (resources.files("kdqp.viewer") / "static" / name).read_bytes()


def _module_url(source: str) -> str:
    return "data:text/javascript;base64," + base64.b64encode(source.encode()).decode()


@lru_cache(maxsize=1)
def import_map() -> str:
    """The import map of the page: ``three`` and its OrbitControls as ``data:`` modules."""
    core = static_text("three/three.core.min.js")
    module = static_text("three/three.module.min.js")
    # The module build imports its core by a relative path, which a data: URL cannot
    # resolve: point it at a bare name of the import map instead.
    module = module.replace('from"./three.core.min.js"', 'from"three-core"')
    if "./three.core.min.js" in module:  # pragma: no cover - guards a three.js update
        raise RuntimeError("unexpected three.module.min.js layout")
    imports = {
        "three": _module_url(module),
        "three-core": _module_url(core),
        "three/addons/controls/OrbitControls.js": _module_url(
            static_text("three/OrbitControls.js")),
    }
    return json.dumps({"imports": imports})


def _script_json(data: dict[str, Any]) -> str:
    """JSON safe inside a ``<script>`` element (no ``</`` sequence)."""
    text = json.dumps(data, separators=(",", ":"), allow_nan=False)
    return text.replace("</", "<\\/").replace("<!--", "<\\!--")


def render_page(data: dict[str, Any], title: str = "plan") -> str:
    """The HTML page showing one plan.

    Args:
        data: Page data from :func:`kdqp.viewer.scene.scene_data`.
        title: Shown as the page and panel title (escaped; cut to 80 characters).

    Returns:
        The complete HTML document (about 1 MB plus the data).
    """
    template = Template(static_text("page.html"))
    return template.substitute(
        title=html.escape(title[:80]), css=static_text("viewer.css"),
        importmap=import_map(), data=_script_json(data), viewer=static_text("viewer.js"))
