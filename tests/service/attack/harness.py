"""Shared pieces of the attack suite: a server per attack, the watcher, the figures every
attack is held to, and the requests.

Figures (documented in the README's deployment section):

* ``/v1/health`` answers 200 within :data:`HEALTH_BUDGET_MS` all through the attack
  (polled every 50 ms by a separate process over one keep-alive connection);
* the server process stays under :data:`SERVER_RSS_MB` of resident memory and the server
  with its two workers under :data:`TOTAL_RSS_MB` (sampled every 20 ms with psutil);
* the next legitimate plan (the paper's, dt = 0.05 s) succeeds.

The server process and the watcher run at a raised priority (:data:`BOOST_NICE`, when
allowed) so that other jobs on a shared machine do not count as server stalls; the
planning workers keep the normal one.
"""

from __future__ import annotations

import contextlib
import json
import os
import selectors
import socket
import subprocess
import sys
import time
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path
from typing import Any
from urllib.parse import urlsplit

import httpx

from kdqp.paper import paper_request
from kdqp.service.testing import ServerProcess, serve

#: Longest ``/v1/health`` answer during an attack [ms].
HEALTH_BUDGET_MS = 200.0
#: Peak resident memory of the server process during an attack [MB] (≈ 130 idle).
SERVER_RSS_MB = 400.0
#: Peak resident memory of the server and its two workers during an attack [MB]
#: (≈ 370 idle).
TOTAL_RSS_MB = 1000.0
#: Shortest watch (a quick attack is still watched this long afterwards) [s].
MIN_WATCH_S = 1.0
#: Above this the watcher kills the server tree (protects the machine) [MB].
KILL_RSS_MB = 3000.0

#: Settings of every attacked server (short timeouts keep the suite fast).
BASE_ENV = {
    "KDQP_LOG_LEVEL": "warning",
    "KDQP_PLAN_TIMEOUT_S": "30",
    "KDQP_HEADER_TIMEOUT_S": "1",
    "KDQP_BODY_TIMEOUT_S": "1",
    "KDQP_KEEPALIVE_S": "2",
    "KDQP_MAX_SHAPES": "256",
    "KDQP_MAX_PAIRS": "10000",
    "KDQP_WORKER_MEMORY_MB": "1024",
}

JSON = {"Content-Type": "application/json"}


#: Scheduling priority given to the server's event loop and to the watcher, when allowed
#: (root): the suite runs on shared 2-core machines, and ``/v1/health`` latency is to
#: measure the server's own stalls, not other jobs' use of the cores.
BOOST_NICE = -10


def boost(pid: int) -> None:
    """Raise the scheduling priority of ``pid``'s main thread (threads it starts later
    inherit it); nothing if not allowed."""
    with contextlib.suppress(OSError):
        os.setpriority(os.PRIO_PROCESS, pid, BOOST_NICE)


@contextmanager
def attack_server(env: dict[str, str] | None = None) -> Iterator[ServerProcess]:
    """A fresh ``kdqp serve`` with two workers (normal priority) on a free loopback port;
    the server process itself runs at :data:`BOOST_NICE`."""
    with serve({**BASE_ENV, **(env or {})}, workers=2) as server:
        boost(server.pid)
        yield server


def address(server: ServerProcess) -> tuple[str, int]:
    """``(host, port)`` of the server."""
    parts = urlsplit(server.url)
    assert parts.hostname == "127.0.0.1" and parts.port is not None
    return parts.hostname, parts.port


class Monitor:
    """The watcher process (``monitor.py``) around an attack; ``.report`` afterwards."""

    def __init__(self, server: ServerProcess) -> None:
        self.server = server
        self.report: dict[str, Any] = {}
        self._proc: subprocess.Popen[str] | None = None
        self._started = 0.0

    def __enter__(self) -> Monitor:
        host, port = address(self.server)
        script = Path(__file__).with_name("monitor.py")
        self._proc = subprocess.Popen(
            [sys.executable, str(script), host, str(port), str(self.server.pid),
             str(KILL_RSS_MB)], stdin=subprocess.PIPE, stdout=subprocess.PIPE, text=True)
        assert self._proc.stdout is not None
        line = self._proc.stdout.readline()
        assert line.strip() == "ready", f"monitor did not start: {line!r}"
        self._started = time.monotonic()
        return self

    def __exit__(self, *exc: object) -> None:
        assert self._proc is not None and self._proc.stdin is not None
        time.sleep(max(0.0, self._started + MIN_WATCH_S - time.monotonic()))
        out, _ = self._proc.communicate("", timeout=30)
        self.report = json.loads(out.strip().splitlines()[-1])

    def check(self, *, server_mb: float = SERVER_RSS_MB, total_mb: float = TOTAL_RSS_MB) -> None:
        """Health stayed 200 within budget, memory under its figures."""
        r = self.report
        log = self.server.log()[-2000:]
        assert not r["killed"], f"server killed above {KILL_RSS_MB} MB: {r}\n{log}"
        assert r["health_n"] >= 3, r
        assert r["health_statuses"] == {"200": r["health_n"]}, f"{r}\n{log}"
        assert r["health_max_ms"] < HEALTH_BUDGET_MS, r
        assert r["rss_server_mb"] < server_mb, r
        assert r["rss_total_mb"] < total_mb, r


def next_plan_succeeds(server: ServerProcess) -> None:
    """The paper's plan (dt = 0.05 s) is answered 200 ``ok`` on a new connection."""
    r = httpx.post(f"{server.url}/v1/plan", json=paper_request(dt=0.05), timeout=60)
    assert r.status_code == 200, (r.status_code, r.text[:300], server.log()[-2000:])
    assert r.json()["status"] == "ok"


def error_of(response: httpx.Response) -> dict[str, Any]:
    """The ``error`` object of a refusal (asserts the envelope)."""
    body = response.json()
    assert set(body) == {"error"}, body
    error: dict[str, Any] = body["error"]
    assert {"type", "message", "field"} <= set(error), error
    return error


def post_plan(server: ServerProcess, request: dict[str, Any] | bytes,
              timeout: float = 60.0) -> httpx.Response:
    """``POST /v1/plan`` with a JSON document (or raw bytes)."""
    body = request if isinstance(request, bytes) else json.dumps(request).encode()
    return httpx.post(f"{server.url}/v1/plan", content=body, headers=JSON, timeout=timeout)


def paper(**overrides: Any) -> dict[str, Any]:
    """The paper's request at dt = 0.05 s, with top-level ``overrides``."""
    return paper_request(dt=0.05) | overrides


def sphere_links(count: int, joints: int = 7, prefix: str = "s") -> list[dict[str, Any]]:
    """``count`` small spheres spread over the bodies of a ``joints``-joint robot."""
    return [{"name": f"{prefix}{i}", "after_joint": i % (joints + 1) - 1,
             "shape": {"type": "sphere", "radius": 0.01},
             "pose": {"position": [0.001 * (i % 100), 0.001 * (i // 100), 0.1]}}
            for i in range(count)]


def connect(server: ServerProcess, timeout: float = 5.0) -> socket.socket:
    """A raw TCP connection to the server."""
    return socket.create_connection(address(server), timeout=timeout)


def read_answer(sock: socket.socket, limit: int = 65536) -> bytes:
    """What the server sends until it closes (or ``limit`` bytes, or a reset)."""
    data = b""
    try:
        while len(data) < limit:
            chunk = sock.recv(65536)
            if not chunk:
                break
            data += chunk
    except (ConnectionResetError, TimeoutError):
        pass
    return data


def status_of(answer: bytes) -> int | None:
    """The status code of a raw HTTP answer (``None`` if there is none)."""
    if not answer.startswith(b"HTTP/1.1 "):
        return None
    return int(answer[9:12])


#: Connections a :class:`Crowd` opens at once, and the pause between two such batches [s].
CROWD_BATCH = 25
CROWD_PAUSE_S = 0.05


class Crowd:
    """Many raw connections driven from one thread: what each received, and whether the
    server closed it.

    Args:
        server: The server.
        count: Connections to open, :data:`CROWD_BATCH` every :data:`CROWD_PAUSE_S`
            (≈ 500 new connections a second).
        first: Bytes each sends once connected.
    """

    def __init__(self, server: ServerProcess, count: int, first: bytes) -> None:
        self.socks: list[socket.socket] = []
        self.answers = [b""] * count
        self.closed = [False] * count
        self._selector = selectors.DefaultSelector()
        for i in range(count):
            if i and i % CROWD_BATCH == 0:
                time.sleep(CROWD_PAUSE_S)
            sock = connect(server)
            self.socks.append(sock)
            self._send(i, first)
            sock.setblocking(False)
            self._selector.register(sock, selectors.EVENT_READ, i)

    def _send(self, i: int, data: bytes) -> None:
        try:
            self.socks[i].sendall(data)
        except BlockingIOError:  # buffers full: this piece is dropped
            pass
        except OSError:  # reset or closed by the server
            self._close(i)

    def _close(self, i: int) -> None:
        if not self.closed[i]:
            self.closed[i] = True
            with contextlib.suppress(KeyError, ValueError):
                self._selector.unregister(self.socks[i])
            self.socks[i].close()

    def run(self, seconds: float, *, trickle: bytes = b"", every: float = 0.2,
            until: str = "closed") -> None:
        """Read what arrives for ``seconds`` [s], sending ``trickle`` on every open
        connection each ``every`` [s]; stop early once all are closed (``until="closed"``)
        or all have an answer or are closed (``until="answered"``)."""
        end = time.monotonic() + seconds
        next_trickle = time.monotonic() + every
        while time.monotonic() < end and not self._done(until):
            for key, _ in self._selector.select(timeout=0.05):
                i = key.data
                try:
                    chunk = self.socks[i].recv(65536)
                except BlockingIOError:
                    continue
                except OSError:
                    chunk = b""
                if chunk:
                    self.answers[i] += chunk
                else:
                    self._close(i)
            if trickle and time.monotonic() >= next_trickle:
                next_trickle += every
                for i in range(len(self.socks)):
                    if not self.closed[i]:
                        self._send(i, trickle)

    def _done(self, until: str) -> bool:
        if until == "answered":
            return all(c or b"\r\n\r\n" in a for a, c in
                       zip(self.answers, self.closed, strict=True))
        return all(self.closed)

    def statuses(self) -> list[int | None]:
        """Status code of each connection's first answer (``None``: no answer)."""
        return [status_of(a) for a in self.answers]

    def close(self) -> None:
        """Close every connection still open."""
        for i in range(len(self.socks)):
            self._close(i)
        self._selector.close()
