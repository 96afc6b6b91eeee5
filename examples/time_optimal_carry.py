"""Time scaling: the paper's two-Roboturb carry and the two-Panda tray, each planned with
``given``, ``scaled`` and ``optimal`` timing (TOPP-RA along the Kirchhoff–Davies path).

The paper's Roboturbs get an acceleration limit of 2 rad/s² (or m/s²) on every joint (the
paper gives none); the Pandas carry Franka's own speed, acceleration and jerk limits, and
the tray motion is given 1.3 s, faster than they allow. Each plan's summary gives the peak
of its JointTrajectory export, interpolated as a controller does, relative to the limits
(``export_ratio``, ≤ 1 within every limit). For each case the figures show:

* ``<case>_path_speed.png``: the path speed ``ṡ`` against the path parameter ``s`` for
  ``scaled`` and ``optimal``, the samples where a joint limit binds marked in red;
* ``<case>_<mode>_joints.png``: joint speeds and accelerations of every robot against
  time, each limit drawn dashed in its joint's colour.

Run ``python examples/time_optimal_carry.py [--out DIR] [--quick]``; ``run()`` returns
the durations and statuses.
"""

from __future__ import annotations

import argparse
import copy
import sys
from pathlib import Path
from typing import Any

import numpy as np

import kdqp
from kdqp.paper import paper_request

HERE = Path(__file__).resolve().parent
sys.path.insert(0, str(HERE))
from dual_panda_tray import build_request  # noqa: E402

DEFAULT_OUT = HERE / "out"
MODES = ("given", "scaled", "optimal")
#: A joint counts as at its limit above this share of it (for the markers).
BINDING = 0.98


def cases(quick: bool = False) -> dict[str, dict[str, Any]]:
    """The two carry requests (``quick``: coarser steps)."""
    paper = paper_request(dt=0.02 if quick else 0.01)
    for r in paper["robots"]:
        for j in r["joints"]:
            j["max_acceleration"] = 2.0
    tray, _ = build_request(duration=1.3, dt=0.01, collision=False, waypoints=16)
    return {"paper": paper, "tray": tray}


def _limits(request: dict[str, Any]) -> tuple[np.ndarray, np.ndarray]:
    """Speed and acceleration limits of every joint, robots concatenated (inf: none)."""
    speed, accel = [], []
    for r in request["robots"]:
        for j in r["joints"]:
            speed.append(j.get("max_velocity") or np.inf)
            accel.append(j.get("max_acceleration") or np.inf)
    return np.asarray(speed), np.asarray(accel)


def binding(request: dict[str, Any], result: kdqp.PlanResult) -> np.ndarray:
    """Per sample, whether some joint runs at ≥ :data:`BINDING` of its speed or
    acceleration limit (K,)."""
    vmax, amax = _limits(request)
    qd = np.hstack([np.asarray(r.qd) for r in result.robots])
    qdd = np.hstack([np.asarray(r.qdd) for r in result.robots])
    return np.asarray(((np.abs(qd) >= BINDING * vmax) | (np.abs(qdd) >= BINDING * amax))
                      .any(axis=1))


def plot_path_speed(out: Path, case: str, request: dict[str, Any],
                    results: dict[str, kdqp.PlanResult]) -> Path:
    """ṡ(s) of the retimed modes, binding samples marked."""
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(7, 3.5))
    for mode, style in (("scaled", "-"), ("optimal", "--")):
        res = results[mode]
        s, t = np.asarray(res.task_time), np.asarray(res.t)
        if s.size < 3:
            continue
        speed = np.gradient(s, t)
        ax.plot(s, speed, style, label=f"{mode} ({t[-1]:.2f} s)")
        hit = binding(request, res)
        ax.plot(s[hit], speed[hit], "r.", markersize=3)
    ax.plot([], [], "r.", label=f"a joint at ≥ {BINDING:.0%} of a limit")
    ax.axhline(1.0, color="grey", lw=0.8, ls=":", label="given pace")
    ax.set_xlabel("path parameter s (task time of the given trajectory) [s]")
    ax.set_ylabel("path speed ṡ [1]")
    ax.set_title(f"{case}: path speed along the path")
    ax.legend(loc="best", fontsize=8)
    fig.tight_layout()
    path = out / f"{case}_path_speed.png"
    fig.savefig(path, dpi=100)
    plt.close(fig)
    return path


def plot_joints(out: Path, case: str, mode: str, request: dict[str, Any],
                result: kdqp.PlanResult) -> Path:
    """Joint speeds and accelerations per robot, limits dashed in each joint's colour."""
    import matplotlib.pyplot as plt

    robots = result.robots
    fig, axes = plt.subplots(2, len(robots), figsize=(5 * len(robots), 6), squeeze=False,
                             sharex=True)
    t = np.asarray(result.t)
    specs = {r["name"]: r for r in request["robots"]}
    for col, traj in enumerate(robots):
        colours = plt.rcParams["axes.prop_cycle"].by_key()["color"]
        for j, name in enumerate(traj.joint_names):
            c = colours[j % len(colours)]
            joint = specs[traj.name]["joints"][j]
            unit = "m" if joint["type"] == "prismatic" else "rad"
            for row, (values, key, per) in enumerate(((traj.qd, "max_velocity", "/s"),
                                                      (traj.qdd, "max_acceleration", "/s²"))):
                ax = axes[row][col]
                ax.plot(t, np.asarray(values)[:, j], color=c, lw=1.0, label=name)
                limit = joint.get(key)
                if limit is not None:
                    ax.axhline(limit, color=c, ls="--", lw=1.2)
                    ax.axhline(-limit, color=c, ls="--", lw=1.2)
                ax.set_ylabel(f"{'speed' if row == 0 else 'acceleration'} [{unit}{per}]")
        axes[0][col].set_title(f"{traj.name}: {mode} timing")
        axes[1][col].set_xlabel("time [s]")
        axes[0][col].legend(loc="upper right", fontsize=7, ncol=2)
    fig.tight_layout()
    path = out / f"{case}_{mode}_joints.png"
    fig.savefig(path, dpi=90)
    plt.close(fig)
    return path


def export_ratio(request: dict[str, Any], result: kdqp.PlanResult) -> float:
    """The largest peak/limit ratio (position, speed, acceleration, jerk) of the plan's
    JointTrajectory export as a controller interpolates it (≤ 1: within every limit)."""
    from kdqp.timing import export_ratio as ratio

    return ratio(kdqp.compile_request(request), result)


def run(out_dir: Path | str = DEFAULT_OUT, *, quick: bool = False, verbose: bool = True
        ) -> dict[str, Any]:
    """Plan every case in every mode, plot, and return ``{case: {mode: summary}}``."""
    import matplotlib

    matplotlib.use("Agg")
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    summary: dict[str, Any] = {}
    for case, request in cases(quick).items():
        results = {}
        for mode in MODES:
            req = copy.deepcopy(request)
            req["task"]["timing"] = mode
            results[mode] = kdqp.plan(req)
            d = results[mode].diagnostics
            summary.setdefault(case, {})[mode] = {
                "status": results[mode].status, "duration_s": d.duration_s,
                "delay_s": d.delay_s, "plan_time_s": d.plan_time_s,
                "max_closure_error_m": d.max_closure_error_m,
                "export_ratio": export_ratio(req, results[mode]),
                "figure": str(plot_joints(out, case, mode, req, results[mode]))}
            if verbose:
                print(f"{case:6s} {mode:8s} {results[mode].status:10s} duration "
                      f"{d.duration_s:7.3f} s  closure {d.max_closure_error_m:.1e} m  "
                      f"interpolated peak/limit {summary[case][mode]['export_ratio']:.4f}  "
                      f"{results[mode].message[:60]}")
        summary[case]["path_speed_figure"] = str(plot_path_speed(out, case, request, results))
    return summary


def main(argv: list[str] | None = None) -> None:
    """Command line entry point."""
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--out", type=Path, default=DEFAULT_OUT)
    parser.add_argument("--quick", action="store_true", help="coarser steps (tests)")
    args = parser.parse_args(argv)
    run(args.out, quick=args.quick)


if __name__ == "__main__":
    main()
