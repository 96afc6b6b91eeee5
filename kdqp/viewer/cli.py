"""``kdqp view``: show a plan in the browser, or write it as one offline HTML file.

::

    kdqp view REQUEST.json RESULT.json [--html FILE] [--mesh-dir DIR] [--no-browser] [--port P]
    kdqp view REQUEST.json --server URL --job ID [--token T] [--html FILE]
    kdqp view --server URL --job ID [--token T] [--html FILE]   # the service's own page

Without ``--html`` the page is served on 127.0.0.1 until Ctrl-C (or ``--timeout``).
Exit codes as the rest of ``kdqp``: 0 shown or written, 2 bad input (unreadable or
truncated file, invalid request, result of another request, job not done or unknown),
3 the service failed or could not be reached.
"""

from __future__ import annotations

import argparse
import os
import sys
import time
from pathlib import Path
from typing import Any
from urllib.parse import quote

from kdqp.jsonfile import JsonFileError, read_json_object

EXIT_OK, EXIT_INPUT, EXIT_SERVICE = 0, 2, 3


class ViewCliError(Exception):
    """A failure reported on stderr with an exit code."""

    def __init__(self, message: str, code: int = EXIT_INPUT) -> None:
        super().__init__(message)
        self.code = code


def register(subparsers: Any) -> None:
    """Add the ``view`` subcommand to ``kdqp``'s subparsers (sets ``run`` to :func:`run`)."""
    view = subparsers.add_parser("view", help="show a plan in 3D in the browser, or write "
                                 "it as one HTML file that works offline")
    view.add_argument("request", nargs="?", help="request JSON file (without it, --server "
                      "and --job show the service's own page of the job)")
    view.add_argument("result", nargs="?", help="result JSON file (or use --server/--job)")
    view.add_argument("--html", help="write the page to this file instead of serving it")
    view.add_argument("--server", help="fetch the result of --job from this service")
    view.add_argument("--job", help="job id on --server (POST /v1/plans)")
    view.add_argument("--token", default=os.environ.get("KDQP_API_TOKEN"),
                      help="bearer token of the service (default KDQP_API_TOKEN)")
    view.add_argument("--mesh-dir", action="append", default=[], metavar="DIR",
                      help="read the mesh files of inline URDF robots from DIR (package:// "
                      "URIs and relative paths; repeatable) to draw their visual shapes")
    view.add_argument("--port", type=int, default=0, help="local port (default: any free)")
    view.add_argument("--no-browser", action="store_true", help="serve without opening a "
                      "browser (print the URL)")
    view.add_argument("--timeout", type=float, default=None,
                      help="stop serving after this many seconds (default: until Ctrl-C)")
    view.set_defaults(run=run)


def read_json(path: str, what: str) -> dict[str, Any]:
    """A JSON object from a file (:func:`kdqp.jsonfile.read_json_object`).

    Raises:
        ViewCliError: unreadable, not UTF-8, not JSON (e.g. truncated), not an object.
    """
    try:
        return read_json_object(path, what)
    except JsonFileError as exc:
        raise ViewCliError(str(exc)) from None


def _job_result(args: argparse.Namespace) -> dict[str, Any]:
    """The result of a finished job on the service.

    Raises:
        ViewCliError: the job is unknown or not done, the token is refused (exit 2), or
            the service failed or gave no answer (exit 3).
    """
    from kdqp.client import Client, RemoteError

    try:
        with Client(args.server, token=args.token) as client:
            job = client.job(args.job)
    except RemoteError as exc:
        code = EXIT_INPUT if exc.status in (401, 403, 404, 409, 422) else EXIT_SERVICE
        raise ViewCliError(str(exc), code) from None
    if job.get("state") != "done" or not isinstance(job.get("result"), dict):
        raise ViewCliError(f"job {args.job[:40]} is not done (state "
                           f"{str(job.get('state'))[:20]!r}): nothing to show yet")
    result: dict[str, Any] = job["result"]
    return result


def run(args: argparse.Namespace) -> int:
    """Run ``kdqp view``; returns the exit code (errors on stderr)."""
    try:
        return _run(args)
    except ViewCliError as exc:
        print(f"kdqp view: error: {exc}", file=sys.stderr)
        return exc.code
    except KeyboardInterrupt:
        print("kdqp view: stopped", file=sys.stderr)
        return EXIT_OK


def _run(args: argparse.Namespace) -> int:
    text = _page(args) if args.request is not None else _service_page(args)
    if args.html:
        try:
            Path(args.html).write_text(text, encoding="utf-8")
        except OSError as exc:
            raise ViewCliError(f"cannot write {args.html}: {exc.strerror or exc}") from None
        print(f"kdqp view: wrote {args.html}", file=sys.stderr)
        return EXIT_OK
    return _serve(text, args)


def _page(args: argparse.Namespace) -> str:
    """The page built here from REQUEST.json and RESULT.json (or the job's result)."""
    from kdqp.errors import KdqpError
    from kdqp.viewer import MeshFiles, page_html

    request = read_json(args.request, "request")
    if args.server or args.job:
        if not (args.server and args.job) or args.result:
            raise ViewCliError("give RESULT.json, or both --server URL and --job ID")
        result = _job_result(args)
    elif args.result:
        result = read_json(args.result, "result")
    else:
        raise ViewCliError("give RESULT.json, or --server URL --job ID")
    files = MeshFiles(args.mesh_dir, args.mesh_dir[0]) if args.mesh_dir else None
    try:
        return page_html(request, result, title=Path(args.request).stem, mesh_files=files)
    except KdqpError as exc:
        raise ViewCliError(str(exc)) from None


def _service_page(args: argparse.Namespace) -> str:
    """The service's own page of a job (``GET /v1/plans/{id}/view``)."""
    import httpx

    if not (args.server and args.job) or args.result:
        raise ViewCliError("give REQUEST.json RESULT.json, or --server URL --job ID")
    url = f"{args.server.rstrip('/')}/v1/plans/{quote(args.job, safe='')}/view"
    headers = {"Authorization": f"Bearer {args.token}"} if args.token else {}
    try:
        answer = httpx.get(url, headers=headers, timeout=120.0)
    except httpx.HTTPError as exc:
        raise ViewCliError(f"cannot reach {args.server[:100]}: {exc}", EXIT_SERVICE) from None
    if answer.status_code == 200:
        return answer.text
    try:
        message = str(answer.json()["error"]["message"])
    except (ValueError, KeyError, TypeError):
        message = answer.text[:100]
    code = EXIT_INPUT if answer.status_code in (401, 403, 404, 409, 422) else EXIT_SERVICE
    raise ViewCliError(f"{message} (HTTP {answer.status_code})", code)


def _serve(text: str, args: argparse.Namespace) -> int:
    from kdqp.viewer.local import serve_page

    try:
        page = serve_page(text, port=args.port, open_browser=not args.no_browser)
    except OSError as exc:
        raise ViewCliError(f"cannot serve on 127.0.0.1:{args.port}: {exc.strerror or exc}"
                           ) from None
    print(f"kdqp view: serving {page.url} (Ctrl-C to stop)", file=sys.stderr, flush=True)
    deadline = None if args.timeout is None else time.monotonic() + max(args.timeout, 0.0)
    try:
        while deadline is None or time.monotonic() < deadline:
            time.sleep(0.2)
    finally:
        page.close()
    return EXIT_OK
