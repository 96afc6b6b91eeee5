"""Showing a viewer page on this machine: a local HTTP server, a browser, a notebook cell.

The server binds 127.0.0.1 on a free port, answers ``GET /`` (and ``/index.html``) with
the page and 404 for anything else, in a daemon thread.
"""

from __future__ import annotations

import html
import sys
import threading
import webbrowser
from dataclasses import dataclass
from http.server import BaseHTTPRequestHandler, ThreadingHTTPServer
from typing import Any


@dataclass
class LocalPage:
    """A page served on 127.0.0.1.

    Attributes:
        url: Its address (``http://127.0.0.1:PORT/``).
        server: The HTTP server (its thread is a daemon).
    """

    url: str
    server: ThreadingHTTPServer

    def close(self) -> None:
        """Stop the server and free its port."""
        if self in SERVED:
            SERVED.remove(self)
        self.server.shutdown()
        self.server.server_close()


#: Pages served by :func:`serve_page` in this process and not closed yet.
SERVED: list[LocalPage] = []


def stop_all() -> None:
    """Close every page still served by this process."""
    while SERVED:
        SERVED.pop().close()


def _handler(body: bytes) -> type[BaseHTTPRequestHandler]:
    class Handler(BaseHTTPRequestHandler):
        def do_GET(self) -> None:
            if self.path.split("?", 1)[0] not in ("/", "/index.html"):
                self.send_error(404, "the kdqp viewer serves one page: /")
                return
            self.send_response(200)
            self.send_header("Content-Type", "text/html; charset=utf-8")
            self.send_header("Content-Length", str(len(body)))
            self.send_header("Cache-Control", "no-store")
            self.end_headers()
            self.wfile.write(body)

        def log_message(self, format: str, *args: Any) -> None:
            return  # quiet: no line per request on the user's terminal

    return Handler


def serve_page(text: str, *, port: int = 0, open_browser: bool = True) -> LocalPage:
    """Serve one HTML page on ``127.0.0.1`` from a daemon thread.

    Args:
        text: The HTML document.
        port: TCP port (0: any free port).
        open_browser: Open the default browser on the page.

    Returns:
        The served page (call :meth:`LocalPage.close` to stop it).
    """
    server = ThreadingHTTPServer(("127.0.0.1", port), _handler(text.encode("utf-8")))
    server.daemon_threads = True
    threading.Thread(target=server.serve_forever, name="kdqp-viewer", daemon=True).start()
    page = LocalPage(f"http://127.0.0.1:{server.server_address[1]}/", server)
    SERVED.append(page)
    if open_browser:
        webbrowser.open(page.url)
    return page


def in_notebook() -> bool:
    """Whether this process is a Jupyter kernel with IPython available."""
    shell_mod = sys.modules.get("IPython")
    if shell_mod is None:
        return False
    shell = getattr(shell_mod, "get_ipython", lambda: None)()
    return shell is not None and type(shell).__name__ in ("ZMQInteractiveShell", "Shell")


def notebook_display(text: str, height: int = 640) -> Any:
    """An ``IPython.display.HTML`` object showing the page in an iframe (``srcdoc``)."""
    from IPython.display import HTML

    frame = (f'<iframe srcdoc="{html.escape(text, quote=True)}" style="width:100%;'
             f'height:{int(height)}px;border:1px solid #ccc" sandbox="allow-scripts">'
             "</iframe>")
    return HTML(frame)
