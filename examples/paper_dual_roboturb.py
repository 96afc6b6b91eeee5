"""The seed paper's example: two Roboturbs carrying one part along a sine.

Writes the request it used to ``examples/paper_dual_roboturb.json``, plans it with the QP
(daqp) and with the paper's pseudo-inverse (eq. 26), prints the diagnostics and saves
plots (joint trajectories of both robots, QP vs pinv, task error over time) as PNG.

Run::

    python examples/paper_dual_roboturb.py [--out examples/out] [--server URL]

With ``--server`` the plan goes through a running kdqp server (``kdqp serve``) instead of
in process. Placement of the robots and grasps: see :mod:`kdqp.paper`.
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path
from typing import Any

import numpy as np

import kdqp
from kdqp.paper import paper_request
from kdqp.viewer import write_html

HERE = Path(__file__).resolve().parent


def plan(request: dict[str, Any], server: str | None) -> kdqp.PlanResult:
    """Plan in process, or through a kdqp server when ``server`` is a URL."""
    if server is None:
        return kdqp.plan(request).arrays()
    from kdqp.client import Client

    with Client(server) as client:
        return client.plan(request)


def summary(name: str, result: kdqp.PlanResult) -> str:
    """One line of diagnostics."""
    d = result.diagnostics
    return (f"{name:5s} status={result.status:10s} steps={d.steps:4d} "
            f"task={d.max_task_error_m:.2e} m / {d.max_task_error_rad:.2e} rad  "
            f"closure={d.max_closure_error_m:.2e} m  limits={d.max_joint_limit_violation:.1e}  "
            f"plan={d.plan_time_s * 1e3:.1f} ms")


#: Line styles cycled over the curves of one axis (with the colour cycle), so that curves
#: stay apart in greyscale and where they overlap.
STYLES = ("-", "--", "-.", ":")


def _units(request: dict[str, Any] | None, n_robots: int, n_joints: int) -> list[list[str]]:
    """Per robot and joint, ``"m"`` (prismatic) or ``"rad"``; the Roboturb's by default."""
    if request is None:
        return [["m"] + ["rad"] * (n_joints - 1) for _ in range(n_robots)]
    return [["m" if j["type"] == "prismatic" else "rad" for j in r["joints"]]
            for r in request["robots"]]


def joint_figure(result: kdqp.PlanResult, request: dict[str, Any] | None = None) -> Any:
    """Joint trajectories: a column per robot, a row per unit ([m] prismatic, [rad])."""
    import matplotlib.pyplot as plt

    t = np.asarray(result.t)
    units = _units(request, len(result.robots), np.asarray(result.robots[0].q).shape[1])
    kinds = [u for u in ("m", "rad") if any(u in r for r in units)]
    fig, axes = plt.subplots(len(kinds), len(result.robots), figsize=(12, 7), sharex=True,
                             squeeze=False)
    for c, robot in enumerate(result.robots):
        q = np.asarray(robot.q)
        for r, unit in enumerate(kinds):
            ax = axes[r, c]
            shown = [j for j in range(q.shape[1]) if units[c][j] == unit]
            for k, j in enumerate(shown):
                ax.plot(t, q[:, j], ls=STYLES[k % len(STYLES)], color=f"C{j}",
                        label=f"q{j + 1}")
            ax.set_ylabel(f"{'prismatic' if unit == 'm' else 'revolute'} q [{unit}]")
            ax.set_title(f"{robot.name}: {'prismatic' if unit == 'm' else 'revolute'} joints "
                         "(QP, daqp)")
            ax.legend(ncol=3, fontsize=7, loc="upper left", bbox_to_anchor=(1.0, 1.0))
            ax.grid(True)
        axes[-1, c].set_xlabel("t [s]")
    return fig


def difference_figure(qp: kdqp.PlanResult, pinv: kdqp.PlanResult,
                      request: dict[str, Any] | None = None) -> Any:
    """Largest |q_QP − q_pinv| over each robot's joints, one axis per robot and unit."""
    import matplotlib.pyplot as plt

    t = np.asarray(qp.t)
    units = _units(request, len(qp.robots), np.asarray(qp.robots[0].q).shape[1])
    kinds = [u for u in ("m", "rad") if any(u in r for r in units)]
    fig, axes = plt.subplots(len(kinds), len(qp.robots), figsize=(12, 6), sharex=True,
                             squeeze=False)
    for c, (rq, rp) in enumerate(zip(qp.robots, pinv.robots, strict=True)):
        diff = np.abs(np.asarray(rq.q) - np.asarray(rp.q))
        for r, unit in enumerate(kinds):
            cols = [j for j in range(diff.shape[1]) if units[c][j] == unit]
            ax = axes[r, c]
            ax.semilogy(t, np.maximum(diff[:, cols].max(axis=1), 1e-17), color=f"C{r}")
            ax.set_ylabel(f"max |q_QP − q_pinv| [{unit}]")
            ax.set_title(f"{rq.name}: {'prismatic' if unit == 'm' else 'revolute'} joints "
                         "(no active bound, W = I)")
            ax.grid(True)
        axes[-1, c].set_xlabel("t [s]")
    return fig


def error_figure(qp: kdqp.PlanResult, pinv: kdqp.PlanResult) -> Any:
    """Task and closure position error per sample [m]: QP solid and on top, pinv dashed
    with markers (the curves nearly coincide)."""
    import matplotlib.pyplot as plt

    t = np.asarray(qp.t)
    fig, ax = plt.subplots(figsize=(10, 4))
    every = max(len(t) // 25, 1)
    styles = {"QP": {"lw": 2.0, "zorder": 3, "alpha": 0.8},
              "pinv": {"lw": 1.0, "zorder": 4, "marker": "o", "ms": 3, "markevery": every}}
    for name, res in (("QP", qp), ("pinv", pinv)):
        d = res.diagnostics
        ax.semilogy(t, np.maximum(d.sample_task_error_m, 1e-17), color="C0",
                    ls="-" if name == "QP" else "--", label=f"{name} task", **styles[name])
        ax.semilogy(t, np.maximum(d.sample_closure_error_m, 1e-17), color="C1",
                    ls="-." if name == "QP" else ":", label=f"{name} closure", **styles[name])
    ax.set_xlabel("t [s]")
    ax.set_ylabel("position error [m]")
    ax.set_title("Task and loop-closure position error per sample")
    ax.legend(loc="upper left", bbox_to_anchor=(1.0, 1.0))
    ax.grid(True)
    return fig


def figures(qp: kdqp.PlanResult, pinv: kdqp.PlanResult,
            request: dict[str, Any] | None = None) -> dict[str, Any]:
    """The example's figures by file name (matplotlib figures, not yet saved)."""
    return {"paper_joints.png": joint_figure(qp, request),
            "paper_qp_vs_pinv.png": difference_figure(qp, pinv, request),
            "paper_task_error.png": error_figure(qp, pinv)}


def save_plots(qp: kdqp.PlanResult, pinv: kdqp.PlanResult, out: Path,
               request: dict[str, Any] | None = None) -> list[Path]:
    """Joint trajectories, QP vs pinv, and task error over time, as PNG files."""
    import matplotlib

    matplotlib.use("Agg")
    out.mkdir(parents=True, exist_ok=True)
    return [_save(fig, out / name) for name, fig in figures(qp, pinv, request).items()]


def _save(fig: Any, path: Path) -> Path:
    """Write a figure as PNG and close it."""
    import matplotlib.pyplot as plt

    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path


def main(argv: list[str] | None = None) -> int:
    """Run the example; returns the process exit code."""
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--out", type=Path, default=HERE / "out", help="directory for PNGs")
    parser.add_argument("--server", default=None, help="plan through this kdqp server URL")
    parser.add_argument("--request", type=Path, default=HERE / "paper_dual_roboturb.json",
                        help="where to write the request document")
    args = parser.parse_args(argv)
    request = paper_request()
    args.request.write_text(json.dumps(request, indent=1) + "\n")
    qp = plan(request, args.server)
    pinv = plan(paper_request(method="pinv"), args.server)
    print(summary("qp", qp))
    print(summary("pinv", pinv))
    for path in save_plots(qp, pinv, args.out, request):
        print(f"wrote {path}")
    print(f"wrote {write_html(request, qp, args.out / 'paper_view.html')} (3D viewer, offline)")
    return 0 if qp.status == "ok" and pinv.status == "ok" else 1


if __name__ == "__main__":
    raise SystemExit(main())
