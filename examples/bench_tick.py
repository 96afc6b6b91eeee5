"""The compiled step against the Python step: controller ticks and planner steps.

For each scene, the median and 90th percentile of one ``Controller.step`` call (the whole
tick: targets, kinematics, bounds, equality, daqp, checks, the Tick record; the fastest of
:data:`REPEATS` runs, as the machine is shared) with the tick
compiled (:mod:`kdqp.tick`) and with the Python step, and of one planner step inside a
whole plan. Scenes: the paper's dual-Roboturb carry; the same with 14 capsules and five
obstacles (145 pairs: the compiled tick computes the damper's rows itself, in the same C
call; a planner step is given them by the collision C kernels, called from Python); the
dual-Panda tray of ``examples/dual_panda_tray.py``
without collision geometry; a single Panda tracking a moving target. Targets (issue 11, 2
cores): dual-arm tick ≤ 12 µs, ≤ 30 µs with the 14-capsule scene, single Panda ≤ 5 µs.

Run ``python examples/bench_tick.py [--quick]`` (also a section of
``examples/benchmark.py``).
"""

from __future__ import annotations

import argparse
import copy
import json
import statistics
import sys
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np

import kdqp
from kdqp.api import planner_of
from kdqp.controller import Controller
from kdqp.models.panda import Q_READY, panda
from kdqp.paper import paper_request
from kdqp.scenes import bench_obstacles, scene_request
from kdqp.se3 import exp6
from kdqp.start import solve_start

sys.path.insert(0, str(Path(__file__).resolve().parent))
from dual_panda_tray import build_request

#: Runs per controller; the fastest one's figures are kept.
REPEATS = 3
TARGETS_US = {"paper carry": 12.0, "paper carry, 14 capsules": 30.0,
              "dual-Panda tray": 12.0, "single Panda": 5.0}


def _carry(request: dict[str, Any]) -> tuple[dict[str, Any], Any, Any]:
    """A carry's controller description, its problem and its object trajectory."""
    problem = kdqp.compile_request(request)
    description = copy.deepcopy(request)
    del description["task"]["trajectory"]
    traj = next(c.trajectory for c in problem.system.chains if c.trajectory is not None)
    return description, problem, traj


def _ticks(controller: Controller, q0: Any, targets: Callable[[int], tuple[Any, Any]],
           dt: float, count: int) -> tuple[list[float], float]:
    """Wall times of ``count`` ticks on a perfect robot, and the largest task error."""
    q, times, worst = np.array(q0, dtype=float), [], 0.0
    for k in range(count):
        pose, twist = targets(k)
        start = time.perf_counter()
        tick = controller.step(q, pose, twist, dt)
        times.append(time.perf_counter() - start)
        assert tick.status == "ok", tick.message
        worst = max(worst, tick.task_error)
        q = q + dt * np.concatenate(tick.qd)
    return times, worst


def _tick_rows(description: dict[str, Any], q0: Any,
               targets: Callable[[int], tuple[Any, Any]], dt: float, count: int,
               at_rest: bool) -> dict[str, Any]:
    row: dict[str, Any] = {}
    for label in ("compiled", "python"):
        controller = Controller(copy.deepcopy(description))
        if label == "python":
            controller.compiled = None
        controller.reset(at_rest=at_rest)
        _ticks(controller, q0, targets, dt, min(count, 50))  # warm up
        runs = []
        for _ in range(REPEATS):  # the fastest run (the machine is shared)
            controller.reset(at_rest=at_rest)
            runs.append(_ticks(controller, q0, targets, dt, count))
        times, worst = min(runs, key=lambda run: statistics.median(run[0]))
        row[f"{label}_tick_median_us"] = statistics.median(times) * 1e6
        row[f"{label}_tick_p90_us"] = float(np.percentile(times, 90)) * 1e6
        row[f"{label}_max_task_error"] = worst
        if controller.compiled is not None:  # whether the tick computes its collision rows
            row["collision_rows_in_tick"] = controller.compiled.fused
    row["python_over_compiled"] = row["python_tick_median_us"] / row["compiled_tick_median_us"]
    return row


def _step_rows(request: dict[str, Any]) -> dict[str, Any]:
    """Median planner step inside a whole plan, compiled and Python."""
    problem = kdqp.compile_request(request)
    q0 = solve_start(problem)
    row: dict[str, Any] = {}
    for label in ("compiled", "python"):
        planner = planner_of(problem)
        if label == "python":
            planner._compiled = None
        planner.run(q0)  # warm up
        out = planner.run(q0)
        row[f"{label}_plan_step_median_us"] = statistics.median(
            r.wall_time for r in out.records) * 1e6
        row[f"{label}_plan_ms"] = out.plan_time * 1e3
    return row


def _panda_tracking(count: int) -> dict[str, Any]:
    spec = panda("arm").model_dump(exclude_defaults=True) | {"name": "arm"}
    description = {"robots": [spec], "dt": 0.001, "solver": {"method": "qp"},
                   "collision": {"enabled": False},
                   "task": {"kind": "track",
                            "tools": [{"robot": "arm", "virtual_chain": {"type": "3P3R"}}]}}
    probe = Controller(copy.deepcopy(description))
    start = probe.planner.group.kinematics(np.array(Q_READY, dtype=float))[0][0]
    twist = np.array([0.0, 0.0, 0.2, 0.05, 0.02, -0.03])
    poses = [start]
    for _ in range(count):
        poses.append(exp6(0.001 * twist) @ poses[-1])
    return _tick_rows(description, Q_READY, lambda k: ([poses[k]], [twist]), 0.001, count,
                      at_rest=False)


def run(quick: bool = False) -> dict[str, Any]:
    """All scenes: tick and plan-step figures (µs), and the targets."""
    count = 300 if quick else 2000
    out: dict[str, Any] = {}
    carries = {"paper carry": paper_request(),
               "paper carry, 14 capsules": scene_request(obstacles=bench_obstacles()),
               "dual-Panda tray": build_request(duration=6.0, collision=False)[0]}
    for name, request in carries.items():
        description, problem, traj = _carry(request)
        dt = problem.dt
        times = np.arange(count + 1) * dt
        poses, twists = traj.poses(times), traj.twists(times)
        row = _tick_rows(description, solve_start(problem),
                         lambda k, p=poses, v=twists: (p[k], v[k]), dt,
                         min(count, times.size - 1), at_rest=True)
        row.update(_step_rows(request))
        out[name] = row
    out["single Panda"] = _panda_tracking(count)
    for name, row in out.items():
        row["target_tick_us"] = TARGETS_US[name]
        row["meets_target"] = row["compiled_tick_median_us"] <= TARGETS_US[name]
    return out


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--quick", action="store_true")
    parser.add_argument("--json", type=Path, default=Path("bench_tick.json"))
    args = parser.parse_args(argv)
    report = run(quick=args.quick)
    print(f"{'scene':28s} {'tick C':>8s} {'p90':>7s} {'tick Py':>8s} {'×':>5s} "
          f"{'step C':>7s} {'step Py':>8s} {'target':>7s}")
    for name, row in report.items():
        print(f"{name:28s} {row['compiled_tick_median_us']:8.1f} "
              f"{row['compiled_tick_p90_us']:7.1f} {row['python_tick_median_us']:8.1f} "
              f"{row['python_over_compiled']:5.1f} "
              f"{row.get('compiled_plan_step_median_us', float('nan')):7.1f} "
              f"{row.get('python_plan_step_median_us', float('nan')):8.1f} "
              f"{row['target_tick_us']:7.1f}")
    args.json.write_text(json.dumps(report, indent=1) + "\n")
    print(f"wrote {args.json}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
