"""Collision avoidance on the seed paper's example: two Roboturbs carry the part past a pillar.

Every moving link of both arms carries a collision capsule
(:func:`kdqp.scenes.roboturb_links`); a 6 cm square pillar stands where the
paper's pseudo-inverse (eq. 26) drives the left forearm through it. The QP keeps the
clearance above the safety distance with the velocity damper while tracking the task to
the same accuracy. Saves, in ``--out`` (default ``examples/out/``):

* ``collision_clearance.png``: smallest clearance over time, pinv vs QP, with ``d_s``;
* ``collision_joints.png``: joint trajectories of both arms, pinv vs QP.

Run::

    python examples/collision_avoidance.py [--out DIR]
"""

from __future__ import annotations

import argparse
from pathlib import Path
from typing import Any

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt
import numpy as np

import kdqp
from kdqp.diagnostics import clearance_along
from kdqp.scenes import scene_request
from kdqp.viewer import write_html

HERE = Path(__file__).resolve().parent


def run(out: Path) -> dict[str, Any]:
    """Plan with pinv and QP, save the plots, return the figures of merit."""
    out.mkdir(parents=True, exist_ok=True)
    results: dict[str, Any] = {}
    for method in ("pinv", "qp"):
        request = scene_request(method, corrector_iterations=2)
        result = kdqp.plan(request).arrays()
        clearance, pairs = clearance_along(request, result)
        k = int(np.argmin(clearance))
        results[method] = {"result": result, "clearance": clearance,
                           "closest": pairs[k], "safety": request.get("collision", {}).get(
                               "safety_distance", 0.01)}
    d_s = results["qp"]["safety"]
    write_html(request, results["qp"]["result"], out / "collision_view.html")  # 3D, offline

    fig, ax = plt.subplots(figsize=(8, 4))
    for method, style in (("pinv", "C3"), ("qp", "C0")):
        r = results[method]
        ax.plot(r["result"].t, 1e3 * r["clearance"], style, label=f"{method} (closest: "
                f"{' – '.join(r['closest'])})")
    ax.axhline(1e3 * d_s, color="k", ls="--", lw=1, label="safety distance d_s")
    ax.axhline(0.0, color="0.5", lw=0.8)
    ax.set_xlabel("t [s]")
    ax.set_ylabel("smallest clearance [mm]")
    ax.set_title("Clearance over the task: pseudo-inverse vs QP with velocity dampers")
    ax.legend(loc="best", fontsize=8)
    fig.tight_layout()
    fig.savefig(out / "collision_clearance.png", dpi=120)
    plt.close(fig)

    fig, axes = plt.subplots(2, 1, figsize=(8, 7), sharex=True)
    for ax, robot in zip(axes, range(2), strict=True):
        for method, ls in (("pinv", ":"), ("qp", "-")):
            res = results[method]["result"]
            q = np.asarray(res.robots[robot].q)
            for j in range(q.shape[1]):
                ax.plot(res.t, q[:, j], ls, color=f"C{j}",
                        label=f"j{j + 1}" if method == "qp" else None)
        ax.set_ylabel(f"{results['qp']['result'].robots[robot].name}: q [rad] / [m]")
    axes[0].legend(ncol=7, fontsize=7, loc="upper right")
    axes[0].set_title("Joint trajectories: QP (solid) vs pinv (dotted)")
    axes[1].set_xlabel("t [s]")
    fig.tight_layout()
    fig.savefig(out / "collision_joints.png", dpi=120)
    plt.close(fig)

    summary = {}
    for method, r in results.items():
        d = r["result"].diagnostics
        summary[method] = {"status": r["result"].status,
                           "min_clearance_m": float(r["clearance"].min()),
                           "closest_pair": list(r["closest"]),
                           "max_task_error_m": d.max_task_error_m,
                           "max_joint_acceleration": d.max_joint_acceleration}
    return summary


def main(argv: list[str] | None = None) -> int:
    """Command line entry point."""
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--out", type=Path, default=HERE / "out")
    args = parser.parse_args(argv)
    summary = run(args.out)
    for method, row in summary.items():
        print(f"{method:5s} status {row['status']}, min clearance "
              f"{1e3 * row['min_clearance_m']:7.3f} mm ({' – '.join(row['closest_pair'])}), "
              f"task error {row['max_task_error_m']:.2e} m, "
              f"max joint acceleration {row['max_joint_acceleration']:.2f}")
    print(f"plots in {args.out}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
