"""Benchmark of the collision terms: a dual-arm step with 14 capsule links, 5 obstacles.

The scene is the paper's two Roboturbs carrying the part (:mod:`kdqp.scenes`),
a capsule on each of the 7 moving links of each arm, and five obstacles (the pillar
the pseudo-inverse hits, a table, a wall, a ball and a post) near the arms. The
checked pairs are link–obstacle, arm–arm and self-collision pairs.

Measured over the planned states of the whole task:

* ``collision_step_median_us``: the collision term of one step — placing the shapes,
  broad phase over every pair, exact distances of the pairs inside ``d_i``, the
  damper rows and bounds — on the C kernels (:mod:`kdqp.kernels`) when they
  are built (``collision_native``), and ``collision_step_numpy_median_us`` the same on
  the numpy path;
* ``fcl_share``: the share of that time spent in python-fcl (only cylinder pairs reach
  fcl; the scene has none, so it is 0 — fcl's capsule/box answers are wrong or loose,
  see :mod:`kdqp.collision.distance`), and, separately, the cost of one cylinder pair
  (fcl query + exact polish) with its fcl share;
* the QP step with and without collision avoidance (median, from the planner), and the
  whole planner step with and without it: the target of the issue is the whole step
  with collision ≤ 250 µs median on 2 cores (``whole_step_within_target``);
* ``mesh_robot_*``: an xArm7 loaded from its URDF with mesh collision shapes
  (example-robot-data), tracking a line past a ball, at the default hull budget
  (``max_hull_vertices`` 32) and with the full hulls: the load time, the largest hull's
  vertices, the reported hull error and the median whole step (:func:`mesh_robot`).

Run ``python examples/bench_collision.py``; ``run()`` returns the figures as a dict.
"""

from __future__ import annotations

import dataclasses
import statistics
import time
from typing import Any

import numpy as np

import kdqp
from kdqp import kernels
from kdqp.collision import build_model
from kdqp.collision import distance as cdist
from kdqp.collision.damper import VelocityDamper
from kdqp.collision.geometry import make_shape
from kdqp.collision.model import CollisionModel
from kdqp.compile import compile_request
from kdqp.diagnostics import clearance_along
from kdqp.paper import paper_request
from kdqp.scenes import bench_obstacles, scene_request
from kdqp.terms import StepContext

TARGET_US = 250.0
#: The xArm7's start for the mesh-robot figures [rad].
XARM_Q0 = [0.0, -0.3, 0.0, 0.9, 0.0, 1.2, 0.0]


def _contexts(request: dict[str, Any], result: kdqp.PlanResult) -> list[StepContext]:
    system = compile_request(request).system
    qs = np.hstack([np.asarray(r.q, dtype=float) for r in result.robots])
    slices, start = [], 0
    for r in system.robots:
        slices.append(slice(start, start + r.dof))
        start += r.dof
    out = []
    for k, q in enumerate(qs):
        kin = [r.kinematics_with_bodies(q[sl]) for r, sl in zip(system.robots, slices,
                                                                strict=True)]
        out.append(StepContext(system.robots, q, [x[1] for x in kin], [x[0] for x in kin],
                               request["dt"], start + system.n_free, slices, k,
                               [x[2] for x in kin]))
    return out


def _cylinder_pair(repeats: int) -> dict[str, float]:
    """One capsule–cylinder query (fcl + polish) and its fcl share."""
    cyl = make_shape({"type": "cylinder", "radius": 0.05, "length": 0.6}, "cyl")
    cap = make_shape({"type": "capsule", "radius": 0.04, "length": 0.3}, "cap")
    pa, pb = np.eye(4), np.eye(4)
    pb[:3, 3] = [0.15, 0.05, 0.1]
    times = []
    fcl_before = cdist.FCL_STATS["seconds"]
    for _ in range(repeats):
        tic = time.perf_counter()
        cdist.shape_distance(cyl, pa, cap, pb)
        times.append(time.perf_counter() - tic)
    fcl = cdist.FCL_STATS["seconds"] - fcl_before
    return {"cylinder_pair_median_us": statistics.median(times) * 1e6,
            "cylinder_pair_fcl_share": fcl / sum(times)}


def _collision_steps(model: CollisionModel, contexts: list[StepContext], d_s: float,
                     gain: float, repeats: int) -> tuple[list[float], list[float], list[int]]:
    """Fastest time [s] and fcl time [s] of the collision term at every state, row counts.

    Each state is timed ``repeats`` times and its fastest run kept (the machine may be
    shared); a fresh damper per pass sees the states in order, as the planner does.
    """
    best = np.full(len(contexts), np.inf)
    fcl = np.zeros(len(contexts))
    rows: list[int] = []
    for rep in range(repeats):
        damper = VelocityDamper(model, d_s, gain)
        for k, ctx in enumerate(contexts):
            fresh = dataclasses.replace(ctx, _shared={})  # nothing evaluated yet
            fcl_before = cdist.FCL_STATS["seconds"]
            tic = time.perf_counter()
            g, _h = damper.inequalities(fresh)
            elapsed = time.perf_counter() - tic
            if elapsed < best[k]:
                best[k] = elapsed
                fcl[k] = cdist.FCL_STATS["seconds"] - fcl_before
            if rep == 0:
                rows.append(g.shape[0])
    return best.tolist(), fcl.tolist(), rows


def _whole_step_us(request: dict[str, Any]) -> float:
    """Median whole-step wall time of a plan [µs] (best of three plans)."""
    return min(statistics.median(kdqp.plan(request).diagnostics.step_time_s)
               for _ in range(3)) * 1e6


def _xarm_request(budget: int, dt: float) -> tuple[dict[str, Any], float]:
    """The xArm7 track request with hulls of at most ``budget`` vertices, and its load
    time [s]."""
    from importlib.metadata import distribution
    from pathlib import Path

    from kdqp.compile import robot_from_spec
    from kdqp.models import load_urdf

    robots = Path(str(distribution("example-robot-data").locate_file(
        "cmeel.prefix/share/example-robot-data/robots")))
    tic = time.perf_counter()
    spec = load_urdf(robots / "xarm_description/urdf/xarm7.urdf", "link_base", "link_eef",
                     name="arm", package_dirs={"example-robot-data": robots.parent},
                     max_hull_vertices=budget)
    load_s = time.perf_counter() - tic
    start = robot_from_spec(spec, "arm").tool_in_world(XARM_Q0)
    end = start.copy()
    end[:3, 3] += [0.0, 0.1, 0.05]
    poses = [kdqp.schemas.Pose.from_matrix(m).model_dump() for m in (start, end)]
    ball = {"name": "ball", "shape": {"type": "sphere", "radius": 0.05},
            "pose": {"position": [start[0, 3], start[1, 3] + 0.25, start[2, 3]]}}
    return {"robots": [spec.model_dump(mode="json", exclude_none=True) | {"q0": XARM_Q0}],
            "obstacles": [ball], "dt": dt,
            "task": {"kind": "track", "tools": [{"robot": "arm", "trajectory": {
                "times": [0.0, 1.0], "poses": poses}}]}}, load_s


def mesh_robot(quick: bool = False) -> dict[str, Any]:
    """The xArm7 with mesh collision shapes at the default hull budget and unsimplified.

    Returns:
        Per case (``default``: :data:`~kdqp.models.hulls.DEFAULT_MAX_HULL_VERTICES`,
        ``full``: the whole hulls), keys ``mesh_robot_<case>_...``: load time [s], largest
        hull [vertices], ``max_hull_error_m`` [m], median whole step [µs], status.
    """
    from kdqp.models.hulls import DEFAULT_MAX_HULL_VERTICES, MAX_HULL_VERTICES

    out: dict[str, Any] = {}
    for case, budget in (("default", DEFAULT_MAX_HULL_VERTICES), ("full", MAX_HULL_VERTICES)):
        request, load_s = _xarm_request(budget, 0.1 if quick else 0.02)
        result = kdqp.plan(request)
        d = result.diagnostics
        key = f"mesh_robot_{case}"
        out.update({
            f"{key}_load_s": load_s,
            f"{key}_hull_vertices_max": max(len(link["shape"].get("vertices", ()))
                                            for link in request["robots"][0]["links"]),
            f"{key}_max_hull_error_m": d.max_hull_error_m,
            f"{key}_whole_step_median_us": statistics.median(d.step_time_s) * 1e6,
            f"{key}_min_clearance_m": d.min_clearance_m,
            f"{key}_status": result.status})
    return out


def run(quick: bool = False) -> dict[str, Any]:
    """Run the benchmark and return its figures."""
    request = scene_request("qp", bench_obstacles(), corrector_iterations=2)
    result = kdqp.plan(request)
    clearance, _ = clearance_along(request, result)
    contexts = _contexts(request, result)
    problem = compile_request(request)
    assert problem.scene is not None
    model = build_model(problem.scene, problem.system, problem.collision)
    req = problem.request
    repeats = 2 if quick else 5
    d_s, gain = req.collision.safety_distance, req.collision.gain
    # The figures are medians over the states of the whole task.
    step_times, fcl, rows = _collision_steps(model, contexts, d_s, gain, repeats)
    fcl_seconds = float(sum(fcl))
    with kernels.use("numpy"):  # the same steps with everything on numpy
        numpy_model = build_model(problem.scene, problem.system, problem.collision)
        numpy_times, _, _ = _collision_steps(numpy_model, _contexts(request, result), d_s,
                                             gain, max(1, repeats - 2))  # fresh contexts
    candidates = []
    for ctx in contexts[:: max(1, len(contexts) // 50)]:
        cand, _ = model.broad_phase(model.place(list(ctx.bodies), list(ctx.tools)))
        candidates.append(int(cand.size))
    plain = kdqp.plan(paper_request(corrector_iterations=2))
    kinds = [e.shape.kind for e in model.elements]
    median_us = statistics.median(step_times) * 1e6
    whole_us = _whole_step_us(scene_request("qp", bench_obstacles()))
    out: dict[str, Any] = {
        "links": sum(1 for e in model.elements if "/" in e.name and not e.is_object),
        "obstacles": len(req.obstacles),
        "shape_kinds": {k: kinds.count(k) for k in sorted(set(kinds))},
        "pairs": len(model.pairs),
        "steps": len(contexts),
        "broad_phase_candidates_mean": float(np.mean(candidates)),
        "damper_rows_mean": float(np.mean(rows)),
        "damper_rows_max": int(np.max(rows)),
        "collision_native": model.native is not None,
        "collision_step_median_us": median_us,
        "collision_step_p90_us": float(np.percentile(step_times, 90) * 1e6),
        "collision_step_numpy_median_us": statistics.median(numpy_times) * 1e6,
        "fcl_share": fcl_seconds / sum(step_times),
        # Whole planner steps (kinematics, network, collision, QP, integration), default
        # settings (no forced Newton corrections): the figure to hold against 250 µs.
        "whole_step_with_collision_median_us": whole_us,
        "whole_step_without_collision_median_us": _whole_step_us(paper_request()),
        # QP builds and solves of a step with 2 forced Newton corrections (three solves
        # per step: corrector_iterations = 2), with and without the collision terms.
        "qp_solves_3_per_step_with_collision_median_us": statistics.median(
            result.diagnostics.step_solve_time_s) * 1e6,
        "qp_solves_3_per_step_without_collision_median_us": statistics.median(
            plain.diagnostics.step_solve_time_s) * 1e6,
        "target_us": TARGET_US,
        "whole_step_within_target": whole_us <= TARGET_US,
        "plan_status": result.status,
        "min_clearance_m": float(np.min(clearance)),
        "max_task_error_m": result.diagnostics.max_task_error_m,
    }
    out.update(_cylinder_pair(50 if quick else 200))
    out.update(mesh_robot(quick))
    return out


def main() -> None:
    """Print the figures."""
    for key, value in run().items():
        print(f"{key:50s} {value:.4g}" if isinstance(value, float) else f"{key:50s} {value}")


if __name__ == "__main__":
    main()
