"""Helpers for tests and benchmarks: a real service on a free loopback port, and an app
served in process on a background event loop.

Not used by the service itself.
"""

from __future__ import annotations

import asyncio
import os
import socket
import subprocess
import sys
import tempfile
import threading
import time
from collections.abc import Coroutine, Iterator
from concurrent.futures import Future
from contextlib import AbstractAsyncContextManager, contextmanager
from typing import Any, TypeVar

import httpx

from kdqp.service.settings import Settings

T = TypeVar("T")


def free_port() -> int:
    """A TCP port free on 127.0.0.1 (bound then released)."""
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as sock:
        sock.bind(("127.0.0.1", 0))
        port: int = sock.getsockname()[1]
        return port


@contextmanager
def serve(env: dict[str, str] | None = None, *, workers: int = 2,
          startup_timeout: float = 60.0) -> Iterator[ServerProcess]:
    """Run ``kdqp serve`` on a free 127.0.0.1 port until the block ends.

    Args:
        env: Extra environment variables (``KDQP_*`` settings).
        workers: Planning worker processes.
        startup_timeout: Longest wait for ``/v1/health`` [s].

    Yields:
        The running server (``.url``, ``.pid``, ``.log()``).
    """
    port = free_port()
    # inherited KDQP_* settings would change the server under test: only ``env`` counts
    full_env = {k: v for k, v in os.environ.items() if not k.startswith("KDQP_")}
    full_env.update(env or {})
    cmd = [sys.executable, "-m", "kdqp.cli", "serve", "--host", "127.0.0.1", "--port",
           str(port), "--workers", str(workers)]
    fd, log_path = tempfile.mkstemp(prefix="kdqp-serve-", suffix=".log")
    with os.fdopen(fd, "wb") as log:
        proc = subprocess.Popen(cmd, env=full_env, stdout=log, stderr=subprocess.STDOUT,
                                stdin=subprocess.DEVNULL)
    server = ServerProcess(f"http://127.0.0.1:{port}", proc, log_path)
    try:
        server.wait_ready(startup_timeout)
        yield server
    finally:
        server.stop()
        os.unlink(log_path)


class ServerProcess:
    """A ``kdqp serve`` subprocess.

    Attributes:
        url: Base URL, ``http://127.0.0.1:<port>``.
        process: The subprocess.
    """

    def __init__(self, url: str, process: subprocess.Popen[bytes], log_path: str) -> None:
        self.url = url
        self.process = process
        self.log_path = log_path

    @property
    def pid(self) -> int:
        """Process id of the server."""
        return self.process.pid

    def log(self) -> str:
        """What the server printed so far."""
        with open(self.log_path, "rb") as f:
            return f.read().decode(errors="replace")

    def worker_pids(self, role: str = "plan") -> list[int]:
        """Process ids of the server's workers of ``role`` (``"plan"``: planning,
        ``"compile"``: admitting requests; Linux only)."""
        path = f"/proc/{self.pid}/task/{self.pid}/children"
        with open(path) as f:
            children = [int(p) for p in f.read().split()]
        out = []
        for pid in children:
            try:
                with open(f"/proc/{pid}/cmdline", "rb") as f:
                    cmdline = f.read()
            except FileNotFoundError:
                continue
            if f", {role!r})".encode() in cmdline:
                out.append(pid)
        return out

    def wait_ready(self, timeout: float) -> None:
        """Wait until ``/v1/health`` answers ``ok`` [s]."""
        deadline = time.monotonic() + timeout
        while time.monotonic() < deadline:
            if self.process.poll() is not None:
                raise RuntimeError(f"kdqp serve exited ({self.process.returncode}):\n{self.log()}")
            try:
                r = httpx.get(f"{self.url}/v1/health", timeout=2.0)
                if r.status_code == 200 and r.json().get("status") == "ok":
                    return
            except httpx.HTTPError:
                pass
            time.sleep(0.1)
        self.stop()
        raise RuntimeError(f"kdqp serve did not start within {timeout} s:\n{self.log()}")

    def stop(self) -> None:
        """Terminate the server (SIGTERM, then SIGKILL) and wait for it."""
        if self.process.poll() is None:
            self.process.terminate()
            try:
                self.process.wait(10)
            except subprocess.TimeoutExpired:
                self.process.kill()
                self.process.wait(5)


class LoopThread:
    """An event loop on a background thread, serving an ASGI app's lifespan.

    Lets synchronous tests share one started app (workers included) across tests:
    ``harness.run(coro)`` runs a coroutine on the loop and returns its result.

    Args:
        settings: Settings of the app (:func:`kdqp.service.app.create_app`).
    """

    def __init__(self, settings: Settings) -> None:
        from kdqp.service.app import create_app

        self.app = create_app(settings)
        self.loop = asyncio.new_event_loop()
        self._thread = threading.Thread(target=self.loop.run_forever, daemon=True)
        self._lifespan: AbstractAsyncContextManager[Any] | None = None

    def __enter__(self) -> LoopThread:
        self._thread.start()
        self._lifespan = self.app.router.lifespan_context(self.app)
        self.run(self._lifespan.__aenter__())
        return self

    def __exit__(self, *exc: object) -> None:
        if self._lifespan is not None:
            self.run(self._lifespan.__aexit__(None, None, None))
        self.loop.call_soon_threadsafe(self.loop.stop)
        self._thread.join(10)
        self.loop.close()

    def run(self, coro: Coroutine[Any, Any, T], timeout: float = 120.0) -> T:
        """Run ``coro`` on the loop and return its result."""
        future: Future[T] = asyncio.run_coroutine_threadsafe(coro, self.loop)
        return future.result(timeout)

    def client(self, **kwargs: Any) -> httpx.AsyncClient:
        """An httpx client over the app in process (create and use it on the loop)."""
        return httpx.AsyncClient(transport=httpx.ASGITransport(app=self.app),
                                 base_url="http://127.0.0.1", **kwargs)

    def request(self, method: str, path: str, **kwargs: Any) -> httpx.Response:
        """One request to the app in process, from this (calling) thread."""
        async def go() -> httpx.Response:
            async with self.client() as client:
                return await client.request(method, path, **kwargs)

        return self.run(go())
