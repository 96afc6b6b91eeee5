"""Service hardening benchmark: memory and health under the attack loads, and the load
held.

Starts its own ``kdqp serve`` (2 workers, default limits; header and body timeouts 2 s
so the slow-client loads end quickly, plan deadline 30 s) on a free 127.0.0.1 port and
reports

* for each attack load of issue 15 (the attack suite's, ``tests/service/attack``, at
  larger sizes): the peak resident memory of the server process and of one worker
  (psutil, sampled every 20 ms), the longest ``/v1/health`` answer (polled every 50 ms
  over one keep-alive connection) and the answers, each load against a fresh server and
  watched by the attack suite's watcher process (``tests/service/attack/monitor.py``;
  it and the server's event loop run at a raised priority when allowed, as in the suite);
* the load held: small plans (the paper's, dt = 0.1 s, 64 samples) sent open loop at
  rising rates for a few seconds each; the held rate is the highest whose answers are
  all 200 and whose p99 latency is under the deadline (``--deadline``, 1 s).

Prints a table and writes the figures as JSON (``--json``, default
``bench_service.json``)::

    python examples/bench_service.py [--quick] [--json bench_service.json] [--deadline 1]
"""

from __future__ import annotations

import argparse
import asyncio
import concurrent.futures
import json
import math
import os
import platform
import selectors
import socket
import subprocess
import sys
import time
from collections.abc import Callable, Iterator
from contextlib import contextmanager, suppress
from pathlib import Path
from typing import Any
from urllib.parse import urlsplit

import httpx
import psutil

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from kdqp.paper import paper_request
from kdqp.service.testing import ServerProcess, serve

WORKERS = 2
#: Offered rates of the load-held steps [plans/s].
RATES = (2.0, 5.0, 10.0, 15.0, 20.0, 30.0, 40.0, 50.0, 60.0, 80.0, 100.0)
ENV = {"KDQP_LOG_LEVEL": "warning", "KDQP_HEADER_TIMEOUT_S": "2", "KDQP_BODY_TIMEOUT_S": "2",
       "KDQP_PLAN_TIMEOUT_S": "30"}
JSON_HEADERS = {"Content-Type": "application/json"}


#: The attack suite's watcher (a separate process: its health polls share no GIL with
#: the loads driven from this one).
MONITOR = Path(__file__).resolve().parents[1] / "tests" / "service" / "attack" / "monitor.py"


@contextmanager
def watching(server: ServerProcess, report: dict[str, Any]) -> Iterator[None]:
    """Watch ``server`` during the block (at least 1 s); fills ``report`` with the peak
    resident memory of the server and of one worker [MB] and the health latencies [ms]."""
    host, port = _address(server)
    proc = subprocess.Popen([sys.executable, str(MONITOR), host, str(port), str(server.pid)],
                            stdin=subprocess.PIPE, stdout=subprocess.PIPE, text=True)
    assert proc.stdout is not None and proc.stdout.readline().strip() == "ready"
    start = time.monotonic()
    try:
        yield
    finally:
        time.sleep(max(0.0, start + 1.0 - time.monotonic()))
        out, _ = proc.communicate("", timeout=60)
        watch = json.loads(out.strip().splitlines()[-1])
        report.update(server_peak_mb=watch["rss_server_mb"], worker_peak_mb=watch["rss_worker_mb"],
                      health_max_ms=round(watch["health_max_ms"], 1),
                      health_p50_ms=round(watch["health_p50_ms"], 1),
                      health_failures=watch["health_n"] - watch["health_statuses"].get("200", 0))


def _boost(pid: int) -> None:
    """Raise the priority of the server's event loop (as the attack suite does, when
    allowed), so other jobs on a shared machine do not count as its stalls."""
    with suppress(OSError):
        os.setpriority(os.PRIO_PROCESS, pid, -10)


def _address(server: ServerProcess) -> tuple[str, int]:
    parts = urlsplit(server.url)
    return str(parts.hostname), int(parts.port or 0)


def _post(client: httpx.Client, url: str, body: bytes) -> int | str:
    """``POST /v1/plan``: the status, or the name of the client error."""
    try:
        return client.post(f"{url}/v1/plan", content=body, headers=JSON_HEADERS).status_code
    except httpx.HTTPError as exc:
        return type(exc).__name__


def _tally(statuses: list[Any]) -> dict[str, int]:
    out: dict[str, int] = {}
    for status in statuses:
        out[str(status)] = out.get(str(status), 0) + 1
    return dict(sorted(out.items()))


# ---------------------------------------------------------------- attack loads


def load_idle(server: ServerProcess, quick: bool) -> list[Any]:
    """Nothing but the health polls (baseline)."""
    time.sleep(1.0)
    return []


def load_shape_bomb(server: ServerProcess, quick: bool) -> list[Any]:
    """Requests with 5,000 collision spheres each (10, sequential)."""
    request = paper_request(dt=0.05)
    request["robots"][0]["links"] = [
        {"name": f"s{i}", "after_joint": i % 8 - 1, "shape": {"type": "sphere", "radius": 0.01},
         "pose": {"position": [0.001 * (i % 100), 0.001 * (i // 100), 0.1]}}
        for i in range(5000)]
    body = json.dumps(request).encode()
    with httpx.Client(timeout=60) as client:
        return [_post(client, server.url, body) for _ in range(3 if quick else 10)]


def load_large_bodies(server: ServerProcess, quick: bool) -> list[Any]:
    """50 concurrent valid 2.7 MB bodies (10,000 waypoints, indented)."""
    body = json.dumps(paper_request(dt=0.05, waypoints=10_000), indent=2).encode()
    limits = httpx.Limits(max_connections=50, max_keepalive_connections=0)
    with httpx.Client(timeout=60, limits=limits) as client, \
            concurrent.futures.ThreadPoolExecutor(50) as pool:
        return list(pool.map(lambda _: _post(client, server.url, body), range(50)))


def load_big_result(server: ServerProcess, quick: bool) -> list[Any]:
    """A finished job with the largest result the default limits admit (20,000 samples,
    ≈ 14 MB), fetched by 20 clients at once."""
    request = paper_request(dt=2.0 * math.pi / 19_999)
    with httpx.Client(timeout=120) as client:
        r = client.post(f"{server.url}/v1/plans", json=request)
        if r.status_code != 202:
            return [f"submit {r.status_code}"]
        url = f"{server.url}/v1/plans/{r.json()['id']}"
        for _ in range(600):
            with client.stream("GET", url) as answer:
                head = next(answer.iter_bytes(4096), b"")
            if b'"state":"done"' in head.replace(b" ", b""):
                break
            time.sleep(0.2)

        def fetch(_: int) -> int:
            with client.stream("GET", url) as answer:
                for _chunk in answer.iter_bytes(1 << 16):
                    pass
                return answer.status_code

        with concurrent.futures.ThreadPoolExecutor(20) as pool:
            return list(pool.map(fetch, range(20)))


def load_endless_headers(server: ServerProcess, quick: bool) -> list[Any]:
    """4 connections streaming a header without end (up to 64 MB or 5 s each)."""
    def one(_: int) -> Any:
        sock = socket.create_connection(_address(server), timeout=10)
        sock.sendall(b"POST /v1/plan HTTP/1.1\r\nHost: x\r\nX-Endless: ")
        sent, end = 0, time.monotonic() + 5.0
        with suppress(OSError):
            while sent < 64 * 2**20 and time.monotonic() < end:
                sock.sendall(b"a" * 65536)
                sent += 65536
        with suppress(OSError):
            answer = sock.recv(64)
            sock.close()
            return int(answer[9:12]) if answer.startswith(b"HTTP/1.1 ") else "closed"
        return "reset"

    with concurrent.futures.ThreadPoolExecutor(4) as pool:
        return list(pool.map(one, range(4)))


def _crowd(server: ServerProcess, count: int, first: bytes, trickle: bytes,
           seconds: float) -> list[Any]:
    """``count`` connections sending ``first``, then ``trickle`` every 0.2 s, until the
    server closes them (or ``seconds``); the status of each one's answer."""
    socks = [socket.create_connection(_address(server), timeout=10) for _ in range(count)]
    answers = [b""] * count
    sel = selectors.DefaultSelector()
    for i, sock in enumerate(socks):
        with suppress(OSError):
            sock.sendall(first)
        sock.setblocking(False)
        sel.register(sock, selectors.EVENT_READ, i)
    open_ = set(range(count))
    end, tick = time.monotonic() + seconds, time.monotonic()
    while open_ and time.monotonic() < end:
        for key, _ in sel.select(0.05):
            i = key.data
            try:
                chunk = socks[i].recv(65536)
            except BlockingIOError:
                continue
            except OSError:
                chunk = b""
            answers[i] += chunk
            if not chunk:
                open_.discard(i)
                sel.unregister(socks[i])
        if trickle and time.monotonic() - tick > 0.2:
            tick = time.monotonic()
            for i in open_:
                with suppress(OSError):
                    socks[i].send(trickle)
    for sock in socks:
        sock.close()
    sel.close()
    return [int(a[9:12]) if a.startswith(b"HTTP/1.1 ") else "none" for a in answers]


def load_slowloris(server: ServerProcess, quick: bool) -> list[Any]:
    """500 connections sending headers a byte at a time, then 500 holding half a body."""
    n = 200 if quick else 500
    head = b"POST /v1/plan HTTP/1.1\r\nHost: x\r\nContent-Type: application/json\r\n"
    out = _crowd(server, n, head + b"X-Slow: ", b"a", 15.0)
    return out + _crowd(server, n, head + b"Content-Length: 200000\r\n\r\n" + b" " * 100_000,
                        b" ", 15.0)


def load_connection_flood(server: ServerProcess, quick: bool) -> list[Any]:
    """1,200 keep-alive connections against the default cap of 1,000."""
    return _crowd(server, 600 if quick else 1200, b"GET /v1/health HTTP/1.1\r\nHost: x\r\n\r\n",
                  b"", 3.0)


LOADS: dict[str, Callable[[ServerProcess, bool], list[Any]]] = {
    "idle": load_idle,
    "shape bomb (5,000 shapes) ×10": load_shape_bomb,
    "50 concurrent 2.7 MB bodies": load_large_bodies,
    "14 MB result, 20 concurrent GETs": load_big_result,
    "4 endless headers": load_endless_headers,
    "slowloris 500 headers + 500 bodies": load_slowloris,
    "1,200 connections (cap 1,000)": load_connection_flood,
}


def attacks(quick: bool) -> dict[str, Any]:
    """Every load of :data:`LOADS`, each against a fresh server, with its figures."""
    out: dict[str, Any] = {}
    for name, load in LOADS.items():
        row: dict[str, Any] = {}
        with serve(ENV, workers=WORKERS) as server:
            _boost(server.pid)
            with watching(server, row):
                start = time.perf_counter()
                statuses = load(server, quick)
                row["seconds"] = round(time.perf_counter() - start, 1)
            row["answers"] = _tally(statuses)
        out[name] = row
        print(f"  {name:38s} server {row['server_peak_mb']:6.0f} MB  worker "
              f"{row['worker_peak_mb']:5.0f} MB  health max {row['health_max_ms']:6.1f} ms  "
              f"{row['answers']}", flush=True)
    return out


# ---------------------------------------------------------------- load held


async def _offered(url: str, body: bytes, rate: float, seconds: float) -> dict[str, Any]:
    """Plans sent open loop at ``rate`` [1/s] for ``seconds``: latencies and answers."""
    latencies: list[float] = []
    statuses: list[int | str] = []
    limits = httpx.Limits(max_connections=200, max_keepalive_connections=200)
    async with httpx.AsyncClient(timeout=60, limits=limits) as client:
        async def one() -> None:
            start = time.perf_counter()
            try:
                r = await client.post(f"{url}/v1/plan", content=body, headers=JSON_HEADERS)
                statuses.append(r.status_code)
            except httpx.HTTPError as exc:
                statuses.append(type(exc).__name__)
            latencies.append(time.perf_counter() - start)

        count = max(1, int(rate * seconds))
        t0 = time.perf_counter()
        tasks = []
        for i in range(count):
            await asyncio.sleep(max(0.0, t0 + i / rate - time.perf_counter()))
            tasks.append(asyncio.create_task(one()))
        await asyncio.gather(*tasks)
        elapsed = time.perf_counter() - t0
    lat = sorted(latencies)
    ok = statuses.count(200)
    return {"offered_per_s": rate, "done_per_s": round(ok / elapsed, 1),
            "p50_ms": round(1e3 * lat[len(lat) // 2], 1),
            "p99_ms": round(1e3 * lat[min(len(lat) - 1, math.ceil(0.99 * len(lat)) - 1)], 1),
            "ok_share": ok / len(statuses), "answers": _tally(statuses)}


def load_held(server: ServerProcess, deadline_s: float, quick: bool) -> dict[str, Any]:
    """Rising offered rates of small plans; the held rate is the highest with all answers
    200 and p99 under ``deadline_s``."""
    body = json.dumps(paper_request(dt=0.1)).encode()
    seconds = 3.0 if quick else 5.0
    steps, held = [], 0.0
    for rate in RATES:
        step = asyncio.run(_offered(server.url, body, rate, seconds))
        steps.append(step)
        good = step["ok_share"] == 1.0 and step["p99_ms"] < 1e3 * deadline_s
        print(f"  offered {rate:5.0f}/s: done {step['done_per_s']:5.1f}/s  p50 "
              f"{step['p50_ms']:7.1f} ms  p99 {step['p99_ms']:7.1f} ms  {step['answers']}",
              flush=True)
        if not good:
            break
        held = step["done_per_s"]
    return {"deadline_s": deadline_s, "workers": WORKERS, "held_plans_per_s": held,
            "steps": steps}


def run(quick: bool = False, deadline_s: float = 1.0) -> dict[str, Any]:
    """Measure the service under the attack loads and the load it holds."""
    print("attack loads (2 workers, default limits, a fresh server each)")
    loads = attacks(quick)
    print(f"load held (small plans, p99 under {deadline_s:g} s, all 200)")
    with serve(ENV, workers=WORKERS) as server:
        for _ in range(4):  # warm both workers
            httpx.post(f"{server.url}/v1/plan", json=paper_request(dt=0.1), timeout=60)
        held = load_held(server, deadline_s, quick)
    return {"machine": {"python": platform.python_version(), "platform": platform.platform(),
                        "cpus": psutil.cpu_count()},
            "attacks": loads, "load": held}


def print_table(report: dict[str, Any]) -> None:
    """The summary table."""
    head = f"{'load':38s} {'server MB':>9s} {'worker MB':>9s} {'health ms':>9s}  answers"
    print("\n" + head)
    print("-" * len(head))
    for name, row in report["attacks"].items():
        print(f"{name:38s} {row['server_peak_mb']:9.0f} {row['worker_peak_mb']:9.0f} "
              f"{row['health_max_ms']:9.1f}  {row['answers']}")
    load = report["load"]
    print(f"\nheld: {load['held_plans_per_s']:.1f} plans/s with {load['workers']} workers "
          f"(p99 under {load['deadline_s']:g} s, all answered 200)")


def main(argv: list[str] | None = None) -> int:
    """Run, print, write the JSON."""
    parser = argparse.ArgumentParser(description="kdqp service hardening benchmark")
    parser.add_argument("--quick", action="store_true", help="smaller loads, shorter steps")
    parser.add_argument("--json", type=Path, default=Path("bench_service.json"))
    parser.add_argument("--deadline", type=float, default=1.0,
                        help="p99 latency target of the held load [s]")
    args = parser.parse_args(argv)
    report = run(quick=args.quick, deadline_s=args.deadline)
    print_table(report)
    args.json.write_text(json.dumps(report, indent=1) + "\n")
    print(f"\nwrote {args.json}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
