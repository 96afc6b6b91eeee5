"""HTTP service benchmark: the paper's plan through ``kdqp serve`` vs in process.

Starts its own ``kdqp serve`` (2 workers) on a free 127.0.0.1 port and measures

* the paper plan (dt = 0.01 s, 630 samples) end to end through HTTP with
  :class:`kdqp.Client` (request JSON, validation, worker IPC, result JSON, client
  parsing into numpy arrays included) against :func:`kdqp.plan` in process, timed
  alternately in one run (medians of each): the target is a ratio ≤ 2;
* the throughput of small plans (the paper request at dt = 0.1 s, 64 samples) sent by
  4 concurrent clients to 2 workers [plans/s], next to the in-process rate on one core.

``run()`` returns the figures (``examples/benchmark.py`` calls it); run this file to
print them as a table.
"""

from __future__ import annotations

import asyncio
import statistics
import sys
import time
from pathlib import Path
from typing import Any

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

import kdqp
from kdqp.client import AsyncClient, Client
from kdqp.paper import paper_request
from kdqp.service.testing import serve

WORKERS = 2
CONCURRENCY = 4
TARGET_RATIO = 2.0


def _median_s(fn: Any, repeats: int) -> float:
    times = []
    for _ in range(repeats):
        start = time.perf_counter()
        fn()
        times.append(time.perf_counter() - start)
    return statistics.median(times)


async def _throughput(url: str, request: dict[str, Any], count: int) -> float:
    """Plans per second for ``count`` plans sent by :data:`CONCURRENCY` clients."""
    gate = asyncio.Semaphore(CONCURRENCY)
    async with AsyncClient(url) as client:
        async def one() -> None:
            async with gate:
                result = await client.plan(request)
                assert result.status == "ok"

        await one()  # warm the connection pool
        start = time.perf_counter()
        await asyncio.gather(*(one() for _ in range(count)))
        return count / (time.perf_counter() - start)


def run(quick: bool = False) -> dict[str, Any]:
    """Measure the service.

    Args:
        quick: Fewer repeats.

    Returns:
        Flat figures: times [ms], the HTTP / in-process ratio, throughputs [plans/s].
    """
    repeats = 5 if quick else 15  # medians: the 2 cores also run the server and client
    count = 24 if quick else 80
    paper = paper_request()
    small = paper_request(dt=0.1)
    kdqp.plan(paper)  # warm up
    with serve({"KDQP_LOG_LEVEL": "warning"}, workers=WORKERS) as server, \
            Client(server.url) as client:
        client.plan(paper)  # warm up both workers and the connection
        client.plan(paper)
        # Like with like: the two are timed alternately, under the same load of the
        # shared cores (the idle server's workers wait on a pipe meanwhile).
        local, http = [], []
        for _ in range(repeats):
            local.append(_median_s(lambda: kdqp.plan(paper), 1))
            http.append(_median_s(lambda: client.plan(paper), 1))
        local_s, http_s = statistics.median(local), statistics.median(http)
        local_small_s = _median_s(lambda: kdqp.plan(small), repeats * 3)
        rate = asyncio.run(_throughput(server.url, small, count))
    ratio = http_s / local_s
    return {
        "paper_plan_in_process_ms": 1e3 * local_s,
        "paper_plan_http_ms": 1e3 * http_s,
        "http_overhead_ms": 1e3 * (http_s - local_s),
        "http_over_in_process": ratio,
        "meets_ratio": ratio <= TARGET_RATIO,
        "small_plan_in_process_ms": 1e3 * local_small_s,
        "small_plans_per_s_in_process_1_core": 1.0 / local_small_s,
        "small_plans_per_s_http": rate,
        "http_workers": WORKERS,
        "http_concurrency": CONCURRENCY,
    }


def main() -> int:
    """Print the figures as a table."""
    quick = "--quick" in sys.argv[1:]
    rows = run(quick=quick)
    print(f"kdqp HTTP service benchmark ({WORKERS} workers, {CONCURRENCY} concurrent clients)")
    print(f"{'figure':40s} {'value':>10s}")
    print("-" * 51)
    for key, value in rows.items():
        text = f"{value:10.3g}" if isinstance(value, float) else f"{value!s:>10s}"
        print(f"{key:40s} {text}")
    print(f"\nHTTP / in process = {rows['http_over_in_process']:.2f} (target ≤ {TARGET_RATIO:g}: "
          f"{'met' if rows['meets_ratio'] else 'NOT met'})")
    return 0


if __name__ == "__main__":
    sys.exit(main())
