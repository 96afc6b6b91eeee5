"""Benchmark of :func:`kdqp.batch`: throughput of the local pool and the Ray overhead.

On ``--plans`` (default 200) paper-sized plans (the seed paper's two-Roboturb carry,
630 samples at dt = 0.01 s), measures:

* the per-plan cost in this process (:func:`kdqp.plan`, one after the other);
* the local pool with 1 and 2 worker processes, alternating in ``--rounds`` batches
  (default 4 of 50 plans) so that both see the same share of the machine's other load:
  the steady throughput between the first and the last result of each batch, pooled;
  the target is a 2-worker speed-up ≥ 1.8 on 2 cores;
* Ray on a local 2-CPU cluster: the round trip of an empty task (Ray's own overhead per
  task), then the batch with 1 plan per task, with chunks of ≈100 ms (the default) and
  with 16 plans per task; the overhead per plan against the 2-worker local pool (target
  ≤ 5 ms per plan), as the time per plan a worker slot spends not planning (slots ×
  steady span / plans − mean plan time in the worker), Ray's minus the pool's: both terms
  come from the same period, which holds up when other work shares the machine;
* the size of a result (bytes of JSON per plan), what the object store carries.

Prints a table and writes JSON (``--json``, default ``examples/out/bench_batch.json``).
The machine of this project has 2 cores shared with other work: run it twice and keep
the quieter run (``--repeat``).

Run::

    python examples/bench_batch.py [--plans 200] [--dt 0.01] [--no-ray] [--repeat 1]
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import resource
import statistics
import time
from pathlib import Path
from typing import Any

import kdqp
from kdqp.batch import SAMPLE_COST_S
from kdqp.paper import paper_request

HERE = Path(__file__).resolve().parent


def requests(count: int, dt: float) -> list[dict[str, Any]]:
    """``count`` paper plans, each with its id (the same plan: equal work)."""
    return [paper_request(dt=dt) | {"id": i} for i in range(count)]


def in_process(reqs: list[dict[str, Any]]) -> dict[str, float]:
    """Serial :func:`kdqp.plan` in this process: median and mean per plan [s]."""
    kdqp.plan({k: v for k, v in reqs[0].items() if k != "id"})  # warm-up
    times, cpu = [], []
    for req in reqs:
        tic, cpu0 = time.perf_counter(), time.process_time()
        kdqp.plan({k: v for k, v in req.items() if k != "id"})
        times.append(time.perf_counter() - tic)
        cpu.append(time.process_time() - cpu0)
    return {"median_s": statistics.median(times), "mean_s": statistics.fmean(times),
            "total_s": sum(times), "cpu_median_s": statistics.median(cpu)}


def run_batch(reqs: list[dict[str, Any]], slots: int, **options: Any) -> dict[str, float]:
    """One batch on ``slots`` workers: wall time, steady throughput, the time per plan a
    worker slot spends not planning (measured in the same period as the plans, so it
    holds up better than throughputs when other work shares the machine), result size."""
    tic = time.perf_counter()
    cpu0 = _children_cpu()
    stamps, sizes, planning = [], [], []
    for rec in kdqp.batch(reqs, progress=False, **options):
        if not rec.ok:
            raise SystemExit(f"plan {rec.index} ended {rec.status}: {rec.error}")
        stamps.append(time.perf_counter())
        sizes.append(len(rec.body or b""))
        planning.append(rec.elapsed_s)
    wall = time.perf_counter() - tic
    span = stamps[-1] - stamps[0]
    steady = (len(stamps) - 1) / span if len(stamps) > 1 else 0.0
    idle = slots * span / max(len(stamps) - 1, 1) - statistics.fmean(planning)
    return {"wall_s": wall, "plans_per_s": len(reqs) / wall, "steady_plans_per_s": steady,
            "span_s": span, "results": len(stamps),
            "plan_in_worker_s": statistics.fmean(planning), "slot_idle_per_plan_s": idle,
            "first_result_s": stamps[0] - tic, "result_bytes": statistics.fmean(sizes),
            # local workers are reaped at the end: their CPU time, start-up included
            "worker_cpu_per_plan_s": (_children_cpu() - cpu0) / len(reqs)}


def _children_cpu() -> float:
    usage = resource.getrusage(resource.RUSAGE_CHILDREN)
    return usage.ru_utime + usage.ru_stime


def ray_task_overhead(count: int = 400) -> dict[str, float]:
    """Round trip of empty Ray tasks: submitted together [s per task], and one at a time."""
    import ray

    @ray.remote(num_cpus=1)
    def nothing() -> bytes:
        return b""

    ray.get([nothing.remote() for _ in range(20)])  # workers up
    tic = time.perf_counter()
    ray.get([nothing.remote() for _ in range(count)])
    together = (time.perf_counter() - tic) / count
    tic = time.perf_counter()
    for _ in range(50):
        ray.get(nothing.remote())
    alone = (time.perf_counter() - tic) / 50
    return {"pipelined_s": together, "round_trip_s": alone}


def bench_ray(reqs: list[dict[str, Any]]) -> dict[str, Any]:
    """Ray start, empty-task overhead and the batch with three chunkings."""
    import ray

    tic = time.perf_counter()
    ray.init(num_cpus=2, include_dashboard=False, log_to_driver=False)
    out: dict[str, Any] = {"init_s": time.perf_counter() - tic}
    try:
        out["empty_task"] = ray_task_overhead()
        run_batch(reqs[:8], 2, executor="ray", chunk_size=1)  # workers import kdqp
        for name, options in (("chunk_1", {"chunk_size": 1}), ("chunk_auto", {}),
                              ("chunk_16", {"chunk_size": 16})):
            out[name] = run_batch(reqs, 2, executor="ray", **options)
    finally:
        ray.shutdown()
    return out


def interleaved(reqs: list[dict[str, Any]], rounds: int) -> dict[str, Any]:
    """The local pool with 1 and 2 workers, alternating in ``rounds`` batches of
    ``len(reqs) / rounds`` plans each, so that both see the same share of the machine's
    other load; the figures of each are pooled over its rounds."""
    size = max(2, len(reqs) // rounds)
    runs: dict[int, list[dict[str, float]]] = {1: [], 2: []}
    for _ in range(rounds):
        for workers in (1, 2):
            runs[workers].append(run_batch(reqs[:size], workers, max_workers=workers))
    out = {}
    for workers, parts in runs.items():
        gaps = sum(p["results"] - 1 for p in parts)
        span = sum(p["span_s"] for p in parts)
        planning = statistics.fmean(p["plan_in_worker_s"] for p in parts)
        out[f"local_{workers}"] = {
            "wall_s": sum(p["wall_s"] for p in parts), "rounds": rounds, "plans_per_round": size,
            "steady_plans_per_s": gaps / span, "plan_in_worker_s": planning,
            "slot_idle_per_plan_s": workers * span / gaps - planning,
            "first_result_s": statistics.fmean(p["first_result_s"] for p in parts),
            "worker_cpu_per_plan_s": statistics.fmean(p["worker_cpu_per_plan_s"] for p in parts),
            "result_bytes": parts[0]["result_bytes"]}
    return out


def measure(count: int, dt: float, with_ray: bool, rounds: int = 4) -> dict[str, Any]:
    """Every figure of one run."""
    reqs = requests(count, dt)
    load = os.getloadavg()[0]
    out: dict[str, Any] = {"load_average": load, "plans": count, "dt": dt, "samples": len(kdqp.plan(
        paper_request(dt=dt)).t), "python": platform.python_version(),
        "estimated_plan_s": 2 * len(kdqp.plan(paper_request(dt=dt)).t) * SAMPLE_COST_S}
    out["in_process"] = in_process(reqs[: min(count, 50)])
    out.update(interleaved(reqs, rounds))
    out["speedup_2"] = out["local_2"]["steady_plans_per_s"] / out["local_1"][
        "steady_plans_per_s"]
    if with_ray:
        out["ray"] = bench_ray(reqs)
        out["ray_overhead_per_plan_s"] = _overheads(out)
    return out


def _overheads(res: dict[str, Any]) -> dict[str, float]:
    """Ray's idle slot time per plan minus the local pool's (2 slots each) [s]."""
    local = res["local_2"]["slot_idle_per_plan_s"]
    return {name: res["ray"][name]["slot_idle_per_plan_s"] - local
            for name in ("chunk_1", "chunk_auto", "chunk_16")}


def best_of(runs: list[dict[str, Any]]) -> dict[str, Any]:
    """Per configuration, the run with the highest steady throughput (the least disturbed
    by other work on the machine); the derived figures recomputed from those."""
    best = dict(runs[0])
    best["in_process"] = min((r["in_process"] for r in runs), key=lambda x: x["median_s"])
    for name in ("local_1", "local_2"):
        best[name] = max((r[name] for r in runs), key=lambda x: x["steady_plans_per_s"])
    best["speedup_2"] = best["local_2"]["steady_plans_per_s"] / best["local_1"][
        "steady_plans_per_s"]
    if "ray" in best:
        best["ray"] = dict(runs[0]["ray"])
        for name in ("chunk_1", "chunk_auto", "chunk_16"):
            best["ray"][name] = max((r["ray"][name] for r in runs),
                                    key=lambda x: x["steady_plans_per_s"])
        best["ray_overhead_per_plan_s"] = _overheads(best)
    best["runs"] = len(runs)
    best["load_average"] = [r["load_average"] for r in runs]
    return best


def table(res: dict[str, Any]) -> str:
    """The figures as a text table."""
    ms = 1e3
    loads = ", ".join(f"{x:.1f}" for x in res["load_average"])
    rows = [f"{res['plans']} paper plans, {res['samples']} samples each (dt = {res['dt']} s); "
            f"best of {res['runs']} run(s), 1-min load average at the start: {loads}",
            f"in process        {ms * res['in_process']['median_s']:8.1f} ms per plan (median; "
            f"CPU {ms * res['in_process']['cpu_median_s']:.1f} ms)",
            f"estimate          {ms * res['estimated_plan_s']:8.1f} ms per plan (chunk sizing)"]
    for name in ("local_1", "local_2"):
        r = res[name]
        rows.append(f"{name:<17} {r['steady_plans_per_s']:8.1f} plans/s steady, wall "
                    f"{r['wall_s']:.2f} s (first result {r['first_result_s']:.2f} s); per plan: "
                    f"{ms * r['plan_in_worker_s']:.1f} ms planning, "
                    f"{ms * r['worker_cpu_per_plan_s']:.1f} ms worker CPU, "
                    f"{ms * r['slot_idle_per_plan_s']:.2f} ms slot idle")
    rows.append(f"speed-up 2 workers {res['speedup_2']:7.2f}x (target >= 1.8)")
    if "ray" in res:
        ray = res["ray"]
        rows.append(f"ray init          {ray['init_s']:8.2f} s")
        rows.append(f"ray empty task    {ms * ray['empty_task']['pipelined_s']:8.2f} ms "
                    f"pipelined, {ms * ray['empty_task']['round_trip_s']:.2f} ms round trip")
        for name in ("chunk_1", "chunk_auto", "chunk_16"):
            r = ray[name]
            over = ms * res["ray_overhead_per_plan_s"][name]
            rows.append(f"ray {name:<13} {r['steady_plans_per_s']:8.1f} plans/s steady; per "
                        f"plan: {ms * r['plan_in_worker_s']:.1f} ms planning, "
                        f"{ms * r['slot_idle_per_plan_s']:.2f} ms slot idle, overhead "
                        f"{over:+.2f} ms vs local_2 (target <= 5)")
    rows.append(f"result size       {res['local_2']['result_bytes'] / 1024:8.1f} KiB JSON per plan")
    return "\n".join(rows)


def main(argv: list[str] | None = None) -> int:
    """Run the benchmark ``--repeat`` times; print and save the run with the best speed-up."""
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n", 1)[0])
    parser.add_argument("--plans", type=int, default=200)
    parser.add_argument("--dt", type=float, default=0.01, help="plan step [s] (0.01: paper)")
    parser.add_argument("--no-ray", action="store_true", help="skip the Ray figures")
    parser.add_argument("--repeat", type=int, default=1)
    parser.add_argument("--rounds", type=int, default=4, help="alternating 1- and 2-worker "
                        "batches (plans / rounds each)")
    parser.add_argument("--json", type=Path, default=HERE / "out" / "bench_batch.json")
    args = parser.parse_args(argv)
    runs = [measure(args.plans, args.dt, not args.no_ray, args.rounds)
            for _ in range(args.repeat)]
    best = best_of(runs)
    print(table(best))
    args.json.parent.mkdir(parents=True, exist_ok=True)
    args.json.write_text(json.dumps(best, indent=2) + "\n", encoding="utf-8")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
