"""Timing modes: the paper's carry (acceleration limit 2 rad/s² or m/s² on every joint)
planned with ``given``, ``scaled`` and ``optimal`` timing; plan time of each against the
``given`` plan (target for ``optimal``: ≤ 2×), the durations found (and optimal/given), and
the peak of each export interpolated as a controller does, relative to the limits (≤ 1).

Run ``python examples/bench_timing.py``; ``run()`` returns the figures (a section of
``examples/benchmark.py``).
"""

from __future__ import annotations

import copy
import statistics
import time
from typing import Any

import kdqp
from kdqp.paper import paper_request
from kdqp.timing import export_ratio

TARGET_RATIO = 2.0


def _request(mode: str) -> dict[str, Any]:
    req = paper_request()
    req["task"]["timing"] = mode
    for r in req["robots"]:
        for j in r["joints"]:
            j["max_acceleration"] = 2.0
    return req


def run(quick: bool = False) -> dict[str, Any]:
    """Median plan time [ms] and duration [s] of each mode, and optimal/given."""
    repeats = 2 if quick else 5
    out: dict[str, Any] = {}
    for mode in ("given", "scaled", "optimal"):
        req = _request(mode)
        kdqp.plan(copy.deepcopy(req))  # warm up (imports, caches)
        times, result = [], None
        for _ in range(repeats):
            start = time.perf_counter()
            result = kdqp.plan(copy.deepcopy(req))
            times.append(time.perf_counter() - start)
        assert result is not None
        out[f"{mode}_status"] = result.status
        out[f"{mode}_plan_ms"] = statistics.median(times) * 1e3
        out[f"{mode}_duration_s"] = result.diagnostics.duration_s
        out[f"{mode}_export_ratio"] = export_ratio(kdqp.compile_request(req), result)
    out["optimal_over_given_duration"] = out["optimal_duration_s"] / out["given_duration_s"]
    out["optimal_over_given_plan_time"] = out["optimal_plan_ms"] / out["given_plan_ms"]
    out["meets_ratio"] = out["optimal_over_given_plan_time"] <= TARGET_RATIO
    return out


if __name__ == "__main__":
    for key, value in run().items():
        print(f"{key:32s} {value}")
