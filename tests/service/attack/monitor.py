"""Watcher of a ``kdqp serve`` under attack, run as a separate process (no GIL shared with
the attacking test): polls ``/v1/health`` over one keep-alive connection and samples the
resident memory of the server and its children, until its stdin closes; then prints one
JSON report line.

Usage: ``python monitor.py HOST PORT PID [KILL_MB]``. Above ``KILL_MB`` of total resident
memory the server tree is killed (a safety stop for the machine; the report says so).

Standard library and psutil only (it starts fast and stays small).
"""

from __future__ import annotations

import contextlib
import http.client
import json
import os
import sys
import threading
import time
from typing import Any

import psutil

#: Interval between two health requests [s].
HEALTH_INTERVAL_S = 0.05
#: Interval between two memory samples [s].
RSS_INTERVAL_S = 0.02
#: Timeout of one health request [s] (far above the asserted budget).
HEALTH_TIMEOUT_S = 5.0


class Watch:
    """Health latencies and memory peaks gathered by the two threads."""

    def __init__(self, host: str, port: int, pid: int, kill_mb: float) -> None:
        self.host, self.port, self.pid, self.kill_mb = host, port, pid, kill_mb
        self.stop = threading.Event()
        self.latencies: list[float] = []
        self.statuses: dict[str, int] = {}
        self.errors: list[str] = []
        self.rss_server = 0.0
        self.rss_total = 0.0
        self.rss_worker = 0.0
        self.killed = False
        self.conn = http.client.HTTPConnection(host, port, timeout=HEALTH_TIMEOUT_S)

    def connect(self) -> None:
        """Open the health connection with a first request (not counted)."""
        self.conn.request("GET", "/v1/health")
        self.conn.getresponse().read()

    def poll_health(self) -> None:
        """GET /v1/health every HEALTH_INTERVAL_S over one keep-alive connection (opened
        before the monitor reports ready, so a connection cap does not refuse it)."""
        conn = self.conn
        while not self.stop.is_set():
            start = time.perf_counter()
            try:
                conn.request("GET", "/v1/health")
                response = conn.getresponse()
                response.read()
                status = str(response.status)
            except (OSError, http.client.HTTPException) as exc:
                status = "error"
                if len(self.errors) < 10:
                    self.errors.append(f"{type(exc).__name__}: {exc}"[:200])
                conn.close()
                conn = http.client.HTTPConnection(self.host, self.port, timeout=HEALTH_TIMEOUT_S)
            self.latencies.append(time.perf_counter() - start)
            self.conn = conn
            self.statuses[status] = self.statuses.get(status, 0) + 1
            self.stop.wait(HEALTH_INTERVAL_S)
        conn.close()

    def sample_rss(self) -> None:
        """Peak resident memory of the server, of one worker and of the whole tree [MB]."""
        try:
            server = psutil.Process(self.pid)
        except psutil.NoSuchProcess:
            return
        while not self.stop.is_set():
            try:
                own = server.memory_info().rss / 1e6
                children = []
                for child in server.children(recursive=True):
                    with contextlib.suppress(psutil.NoSuchProcess):
                        children.append(child.memory_info().rss / 1e6)
            except psutil.NoSuchProcess:
                return
            total = own + sum(children)
            self.rss_server = max(self.rss_server, own)
            self.rss_worker = max([self.rss_worker, *children])
            self.rss_total = max(self.rss_total, total)
            if total > self.kill_mb and not self.killed:
                self.killed = True
                for proc in [*server.children(recursive=True), server]:
                    with contextlib.suppress(psutil.NoSuchProcess):
                        proc.kill()
            self.stop.wait(RSS_INTERVAL_S)

    def report(self) -> dict[str, Any]:
        """The JSON report."""
        lat = sorted(self.latencies)
        return {
            "health_n": len(lat),
            "health_max_ms": 1e3 * lat[-1] if lat else None,
            "health_p50_ms": 1e3 * lat[len(lat) // 2] if lat else None,
            "health_statuses": self.statuses,
            "health_errors": self.errors,
            "rss_server_mb": round(self.rss_server, 1),
            "rss_worker_mb": round(self.rss_worker, 1),
            "rss_total_mb": round(self.rss_total, 1),
            "killed": self.killed,
        }


def main(argv: list[str]) -> int:
    """Watch until stdin closes, then print the report."""
    host, port, pid = argv[0], int(argv[1]), int(argv[2])
    kill_mb = float(argv[3]) if len(argv) > 3 else 4000.0
    with contextlib.suppress(OSError):  # see harness.BOOST_NICE (threads inherit it)
        os.nice(-10)
    watch = Watch(host, port, pid, kill_mb)
    watch.connect()
    threads = [threading.Thread(target=watch.poll_health, daemon=True),
               threading.Thread(target=watch.sample_rss, daemon=True)]
    for thread in threads:
        thread.start()
    print("ready", flush=True)
    sys.stdin.read()  # until the parent closes the pipe
    watch.stop.set()
    for thread in threads:
        thread.join(HEALTH_TIMEOUT_S + 1.0)
    print(json.dumps(watch.report()), flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
