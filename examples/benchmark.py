"""kdqp benchmark: prints a table and writes JSON.

Sections (each skipped with a note when its optional parts are missing):

* ``core``: the paper's dual-Roboturb plan (629 steps): median per-step wall time
  (kinematics + network + solve + integration) of the pseudo-inverse and of the QP with
  each backend, the whole plan in process, accuracy. Targets (2 cores): QP step with daqp
  ≤ 100 µs median and ≤ 2× the pinv step; the whole plan ≤ 80 ms.
* ``collision``: ``examples/bench_collision.py`` (dual-arm step with 14 capsules).
* ``http``: ``examples/bench_http.py`` (the paper plan through HTTP vs in process).
* ``pink``: ``examples/bench_pink.py`` (single Panda: kdqp vs pink).
* ``timing``: ``examples/bench_timing.py`` (given, scaled and optimal timing of the paper's
  carry: plan times and durations).
* ``tick``: ``examples/bench_tick.py`` (the compiled step against the Python step:
  controller ticks and planner steps, with and without collision, dual-arm and single
  Panda).
* ``online``: ``examples/bench_online.py`` (one control tick: kdqp, pink, PlaCo, mink).
* ``control_ws``: ``examples/bench_control_ws.py`` (the tick through the service's
  WebSocket at 500 Hz: loopback round trip).

Run::

    python examples/benchmark.py [--quick] [--json benchmark.json] [--only core,http]
"""

from __future__ import annotations

import argparse
import importlib.util
import json
import platform
import statistics
import sys
import time
from pathlib import Path
from typing import Any

import kdqp
from kdqp.paper import paper_request
from kdqp.qp.solve import available_backends

HERE = Path(__file__).resolve().parent
TARGET_STEP_US = 100.0
TARGET_PLAN_MS = 80.0


def _median_us(values: list[float]) -> float:
    return statistics.median(values) * 1e6


def core(repeats: int) -> dict[str, Any]:
    """The paper's plan: per-step medians and whole-plan time for each method."""
    rows: dict[str, Any] = {}
    methods = [("pinv", "pinv")] + [
        ("qp", b) for b in ("daqp", "proxqp", "osqp") if b in available_backends()]
    for method, backend in methods:
        request = paper_request(method=method, backend=backend)
        kdqp.plan(request)  # warm up
        best: dict[str, Any] | None = None
        for _ in range(repeats):
            start = time.perf_counter()
            result = kdqp.plan(request)
            total = time.perf_counter() - start
            d = result.diagnostics
            row = {
                "status": result.status,
                "steps": d.steps,
                "step_median_us": _median_us(d.step_time_s),
                "solve_median_us": _median_us(d.step_solve_time_s),
                "planner_ms": d.plan_time_s * 1e3,
                "plan_in_process_ms": total * 1e3,
                "max_task_error_m": d.max_task_error_m,
                "max_task_error_rad": d.max_task_error_rad,
                "max_closure_error_m": d.max_closure_error_m,
                "max_equality_residual": d.max_equality_residual,
            }
            if best is None or row["plan_in_process_ms"] < best["plan_in_process_ms"]:
                best = row
        assert best is not None
        rows["pinv" if method == "pinv" else f"qp/{backend}"] = best
    if "qp/daqp" in rows:
        qp, pinv = rows["qp/daqp"], rows["pinv"]
        rows["summary"] = {
            "qp_daqp_step_median_us": qp["step_median_us"],
            "pinv_step_median_us": pinv["step_median_us"],
            "qp_over_pinv": qp["step_median_us"] / pinv["step_median_us"],
            "plan_in_process_ms": qp["plan_in_process_ms"],
            "targets": {"step_us": TARGET_STEP_US, "qp_over_pinv": 2.0,
                        "plan_ms": TARGET_PLAN_MS},
            "meets_step": qp["step_median_us"] <= TARGET_STEP_US,
            "meets_ratio": qp["step_median_us"] <= 2.0 * pinv["step_median_us"],
            "meets_plan": qp["plan_in_process_ms"] <= TARGET_PLAN_MS,
        }
    return rows


def _section(name: str, quick: bool) -> dict[str, Any]:
    """Run ``examples/bench_<name>.py``'s ``run()`` if the module is there."""
    path = HERE / f"bench_{name}.py"
    if not path.exists():
        return {"skipped": f"{path.name} not present"}
    spec = importlib.util.spec_from_file_location(f"bench_{name}", path)
    assert spec is not None and spec.loader is not None
    module = importlib.util.module_from_spec(spec)
    sys.modules[spec.name] = module
    try:
        spec.loader.exec_module(module)
        run = module.run
        try:
            return dict(run(quick=quick))
        except TypeError:
            return dict(run())
    except ImportError as exc:  # an optional extra (e.g. pink) is not installed
        return {"skipped": f"{type(exc).__name__}: {exc}"}


def print_core(rows: dict[str, Any]) -> None:
    """The core table."""
    print("\nPaper plan (2 Roboturbs, 629 steps)")
    head = f"{'method':12s} {'step µs':>9s} {'solve µs':>9s} {'plan ms':>9s} " \
           f"{'task m':>9s} {'closure m':>10s} {'residual':>9s}"
    print(head)
    print("-" * len(head))
    for name, row in rows.items():
        if name == "summary":
            continue
        print(f"{name:12s} {row['step_median_us']:9.1f} {row['solve_median_us']:9.1f} "
              f"{row['plan_in_process_ms']:9.1f} {row['max_task_error_m']:9.1e} "
              f"{row['max_closure_error_m']:10.1e} {row['max_equality_residual']:9.1e}")
    s = rows.get("summary")
    if s:
        print(f"QP/daqp step {s['qp_daqp_step_median_us']:.1f} µs (target ≤ {TARGET_STEP_US:.0f}: "
              f"{'met' if s['meets_step'] else 'NOT met'}), {s['qp_over_pinv']:.2f}× pinv "
              f"(target ≤ 2: {'met' if s['meets_ratio'] else 'NOT met'}), plan "
              f"{s['plan_in_process_ms']:.1f} ms (target ≤ {TARGET_PLAN_MS:.0f}: "
              f"{'met' if s['meets_plan'] else 'NOT met'})")


def print_section(name: str, rows: dict[str, Any]) -> None:
    """A generic key/value table for the other sections."""
    print(f"\n{name}")
    for key, value in rows.items():
        if isinstance(value, float):
            print(f"  {key:40s} {value:.4g}")
        elif not isinstance(value, (dict, list)):
            print(f"  {key:40s} {value}")
        else:
            print(f"  {key:40s} {json.dumps(value)[:100]}")


def main(argv: list[str] | None = None) -> int:
    """Run the benchmark; returns the exit code."""
    parser = argparse.ArgumentParser(description="kdqp benchmark")
    parser.add_argument("--quick", action="store_true", help="fewer repeats")
    parser.add_argument("--json", type=Path, default=Path("benchmark.json"))
    parser.add_argument("--only",
                        default="core,collision,http,pink,timing,tick,online,control_ws")
    args = parser.parse_args(argv)
    wanted = {s.strip() for s in args.only.split(",") if s.strip()}
    report: dict[str, Any] = {
        "machine": {"python": platform.python_version(), "platform": platform.platform(),
                    "processor": platform.processor(), "cpus": _cpus()},
        "kdqp": kdqp.__version__,
    }
    if "core" in wanted:
        report["core"] = core(2 if args.quick else 5)
        print_core(report["core"])
    for name in ("collision", "http", "pink", "timing", "tick", "online", "control_ws"):
        if name in wanted:
            report[name] = _section(name, args.quick)
            print_section(name, report[name])
    args.json.write_text(json.dumps(report, indent=1) + "\n")
    print(f"\nwrote {args.json}")
    return 0


def _cpus() -> int:
    import os

    return os.cpu_count() or 0


if __name__ == "__main__":
    raise SystemExit(main())
