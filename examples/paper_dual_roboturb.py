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


def save_plots(qp: kdqp.PlanResult, pinv: kdqp.PlanResult, out: Path) -> list[Path]:
    """Joint trajectories, QP vs pinv, and task error over time, as PNG files."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    out.mkdir(parents=True, exist_ok=True)
    t = np.asarray(qp.t)
    files = []
    fig, axes = plt.subplots(2, 1, figsize=(9, 7), sharex=True)
    for ax, robot in zip(axes, qp.robots, strict=True):
        q = np.asarray(robot.q)
        for j in range(q.shape[1]):
            ax.plot(t, q[:, j], label=f"q{j + 1}" + (" [m]" if j == 0 else " [rad]"))
        ax.set_title(f"{robot.name}: joint trajectories (QP, daqp)")
        ax.legend(ncol=4, fontsize=7)
        ax.grid(True)
    axes[-1].set_xlabel("t [s]")
    files.append(_save(fig, out / "paper_joints.png"))

    fig, axes = plt.subplots(2, 1, figsize=(9, 7), sharex=True)
    for ax, rq, rp in zip(axes, qp.robots, pinv.robots, strict=True):
        diff = np.abs(np.asarray(rq.q) - np.asarray(rp.q))
        ax.semilogy(t, np.maximum(diff.max(axis=1), 1e-17))
        ax.set_title(f"{rq.name}: max |q_QP − q_pinv| (no active bound, W = I)")
        ax.grid(True)
    axes[-1].set_xlabel("t [s]")
    files.append(_save(fig, out / "paper_qp_vs_pinv.png"))

    fig, ax = plt.subplots(figsize=(9, 4))
    for name, res in (("QP", qp), ("pinv", pinv)):
        ax.semilogy(t, np.maximum(res.diagnostics.sample_task_error_m, 1e-17), label=f"{name} task")
        ax.semilogy(t, np.maximum(res.diagnostics.sample_closure_error_m, 1e-17), "--",
                    label=f"{name} closure")
    ax.set_xlabel("t [s]")
    ax.set_ylabel("error [m]")
    ax.set_title("Task and loop-closure position error per sample")
    ax.legend()
    ax.grid(True)
    files.append(_save(fig, out / "paper_task_error.png"))
    return files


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
    for path in save_plots(qp, pinv, args.out):
        print(f"wrote {path}")
    print(f"wrote {write_html(request, qp, args.out / 'paper_view.html')} (3D viewer, offline)")
    return 0 if qp.status == "ok" and pinv.status == "ok" else 1


if __name__ == "__main__":
    raise SystemExit(main())
