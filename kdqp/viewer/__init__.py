"""A 3D browser viewer of a plan: robots, carried object, obstacles, clearance, timeline.

::

    from kdqp.viewer import page_html, show, write_html
    write_html(request, result, "plan.html")   # one self-contained file, opens offline
    show(request, result)                       # a browser tab (or a notebook cell)

Also ``kdqp view REQUEST.json RESULT.json [--html FILE]`` and the service routes
``GET /v1/plans/{id}/view`` and ``POST /v1/view``. The page is drawn by three.js shipped
inside the package (no network at run time); the geometry is computed by kdqp itself
(:mod:`kdqp.viewer.scene`).
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

from kdqp.viewer.page import THREE_VERSION, render_page
from kdqp.viewer.scene import MeshFiles, ViewerError, scene_data

__all__ = ["THREE_VERSION", "MeshFiles", "ViewerError", "page_html", "scene_data", "show",
           "write_html"]


def page_html(request: Any, result: Any, title: str | None = None, *,
              mesh_files: MeshFiles | None = None) -> str:
    """The viewer page of a plan as one self-contained HTML document.

    Args:
        request: The planned request (:class:`kdqp.PlanRequest` or its JSON dict).
        result: Its result (:class:`kdqp.PlanResult` or its JSON dict).
        title: Page title (default: the robots' names and the task kind).
        mesh_files: Leave to read the mesh files of the request's inline URDF robots, to
            draw them by their ``<visual>`` shapes (``None``: no file is read).

    Raises:
        RequestError: the request is invalid.
        ViewerError: the result is not a result of this request (robots, joint counts,
            sample times), naming the field.
    """
    data = scene_data(request, result, mesh_files)
    if title is None:
        title = f"{' + '.join(r['name'] for r in data['robots'])}: {data['task']}"
    return render_page(data, title)


def write_html(request: Any, result: Any, path: str | Path, title: str | None = None, *,
               mesh_files: MeshFiles | None = None) -> Path:
    """Write the viewer page of a plan to ``path`` (see :func:`page_html`).

    Returns:
        The path written.
    """
    out = Path(path)
    out.write_text(page_html(request, result, title, mesh_files=mesh_files), encoding="utf-8")
    return out


def show(request: Any, result: Any, title: str | None = None, *,
         mesh_files: MeshFiles | None = None, open_browser: bool = True) -> Any:
    """Show a plan: in a notebook, an inline display object; else a browser tab.

    Outside a notebook (or without IPython), serves the page from a local server on
    127.0.0.1 (a daemon thread that answers until the process ends) and opens the
    default browser on it.

    Returns:
        An ``IPython.display.HTML`` object inside a notebook, else the page URL.
    """
    from kdqp.viewer.local import in_notebook, notebook_display, serve_page

    text = page_html(request, result, title, mesh_files=mesh_files)
    if in_notebook():
        return notebook_display(text)
    return serve_page(text, open_browser=open_browser).url
