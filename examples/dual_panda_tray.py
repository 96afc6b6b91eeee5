"""Two Franka Pandas carrying a tray: the seed paper's cooperative example on real arms.

Two shipped ``panda`` models stand 1.4 m apart across the tray, facing each other
(``left`` at y = +0.7 m turned by −π/2 about z, ``right`` at y = −0.7 m turned by +π/2).
Both start in Franka's "ready" pose, hands pointing down, holding the tray's handles
rigidly (a carry task: one object, two grasps, the paper's Figure 4 network). The tray
then sways 0.15 m along x, rises 0.10 m and yaws by ±0.25 rad over ``duration`` seconds
(one period of a sine, starting and ending at rest). kdqp resolves the 14 joint speeds
per step by its QP (daqp) with joint position and speed limits and, by default, the
capsule collision model of both arms.

Plots (headless, matplotlib Agg) go to ``--out`` (default ``examples/out/``):
``dual_panda_tray_joints.png`` (joint positions and speeds against their limits) and
``dual_panda_tray_task.png`` (tray path and the closure error of the two grasps), and
the 3D viewer page ``dual_panda_tray_view.html`` (one file, opens offline).

Run ``python examples/dual_panda_tray.py [--duration S] [--dt S] [--out DIR]``.
"""

from __future__ import annotations

import argparse
import math
from pathlib import Path
from typing import Any

import numpy as np

import kdqp
from kdqp.compile import robot_from_spec
from kdqp.models.panda import Q_READY, panda
from kdqp.schemas import Pose
from kdqp.se3 import Array, inverse, pose_distance, rotation_about
from kdqp.viewer import write_html

#: Base placements: (position [m], yaw [rad]).
BASES = {"left": ((0.0, 0.7, 0.0), -math.pi / 2.0), "right": ((0.0, -0.7, 0.0), math.pi / 2.0)}
DEFAULT_OUT = Path(__file__).resolve().parent / "out"


def _base(name: str) -> Array:
    (x, y, z), yaw = BASES[name]
    out = np.eye(4)
    out[:3, :3] = rotation_about([0.0, 0.0, 1.0], yaw)
    out[:3, 3] = [x, y, z]
    return out


def tray_path(t: float, duration: float, start: Array) -> Array:
    """Tray pose in the world at ``t`` [s] (4×4): sway, lift and yaw, at rest at both ends."""
    s = 0.5 * (1.0 - math.cos(2.0 * math.pi * t / duration))  # 0 → 1 → 0, zero speed at ends
    w = math.sin(2.0 * math.pi * t / duration) * s  # sway there and back, also from rest
    pose = start.copy()
    pose[:3, 3] += [0.15 * w, 0.0, 0.10 * s]
    pose[:3, :3] = rotation_about([0.0, 0.0, 1.0], 0.25 * w) @ start[:3, :3]
    return pose


def build_request(duration: float = 6.0, dt: float = 0.01, *, collision: bool = True,
                  waypoints: int = 31) -> tuple[dict[str, Any], dict[str, Array]]:
    """The carry request and the grasps (tool in tray frame, 4×4 per robot)."""
    arm = robot_from_spec(panda("p"), "p")
    hands = {n: _base(n) @ arm.tool_in_world(np.array(Q_READY)) for n in BASES}
    tray = np.eye(4)
    tray[:3, 3] = 0.5 * (hands["left"][:3, 3] + hands["right"][:3, 3])
    grasps = {n: inverse(tray) @ h for n, h in hands.items()}
    robots = []
    for n in BASES:
        spec = panda(n, Pose.from_matrix(_base(n)), collision=collision)
        robots.append(spec.model_dump(exclude_defaults=True) | {"q0": list(Q_READY)})
    times = list(np.linspace(0.0, duration, waypoints))
    half_width = float(np.linalg.norm(grasps["left"][:3, 3]))
    req = {
        "robots": robots,
        "task": {
            "kind": "carry",
            "trajectory": {"times": times, "boundary": "clamped",
                           "poses": [Pose.from_matrix(tray_path(t, duration, tray)).model_dump()
                                     for t in times]},
            "grasps": [{"robot": n, "tool_in_object": Pose.from_matrix(g).model_dump()}
                       for n, g in grasps.items()],
            "virtual_chain": {"type": "3P3R", "free": []},
            "object_links": [{"name": "tray", "after_joint": -1,
                              "shape": {"type": "box", "size": [0.3, 2.0 * half_width - 0.1,
                                                                0.02]},
                              "pose": {"position": [0.0, 0.0, -0.08]}}],
        },
        "dt": dt,
        "solver": {"method": "qp", "backend": "daqp"},
        "collision": {"enabled": collision},
    }
    return req, grasps


def closure_errors(req: dict[str, Any], q: dict[str, Array], grasps: dict[str, Array]
                   ) -> tuple[Array, Array, Array]:
    """Per sample: tray position from the left grasp (K×3), and the disagreement of the
    two grasps' tray poses [m] and [rad] (K,)."""
    robots = {r["name"]: robot_from_spec(kdqp.parse_request(req).robots[i], r["name"])
              for i, r in enumerate(req["robots"])}
    k = next(iter(q.values())).shape[0]
    pos, err_m, err_rad = np.zeros((k, 3)), np.zeros(k), np.zeros(k)
    for i in range(k):
        trays = {n: robots[n].tool_in_world(q[n][i]) @ inverse(grasps[n]) for n in q}
        pos[i] = trays["left"][:3, 3]
        err_m[i], err_rad[i] = pose_distance(trays["left"], trays["right"])
    return pos, err_m, err_rad


#: Line styles cycled over the joints of one axis (with their colours C0…C6).
STYLES = ("-", "--", "-.", ":")


def figures(t: Array, q: dict[str, Array], qd: dict[str, Array], pos: Array, err_m: Array,
            err_rad: Array) -> dict[str, Any]:
    """The two figures by file name (matplotlib figures, not yet saved)."""
    import matplotlib.pyplot as plt

    from kdqp.models.panda import Q_MAX, Q_MIN, QD_MAX

    fig, axes = plt.subplots(2, 2, figsize=(13, 7), sharex=True)
    for c, name in enumerate(q):
        for j in range(7):
            style = {"color": f"C{j}", "ls": STYLES[j % len(STYLES)]}
            axes[0, c].plot(t, q[name][:, j], label=f"q{j + 1}", **style)
            for bound in (Q_MIN[j], Q_MAX[j]):  # the joint's limits, in its colour
                axes[0, c].axhline(bound, color=f"C{j}", lw=1.2, ls=(0, (1, 3)), alpha=0.9)
            axes[1, c].plot(t, qd[name][:, j] / QD_MAX[j], label=f"q{j + 1}", **style)
        shared: dict[float, list[int]] = {}  # joints sharing a limit value
        for j in range(7):
            for bound in (Q_MIN[j], Q_MAX[j]):
                shared.setdefault(round(float(bound), 4), []).append(j)
        for bound, joints in shared.items():
            axes[0, c].annotate(" ".join(f"q{j + 1}" for j in joints), (1.0, bound),
                                xycoords=("axes fraction", "data"), ha="right", va="bottom",
                                fontsize=6, color=f"C{joints[0]}" if len(joints) == 1 else "k")
        axes[0, c].set_title(f"{name}: joint positions (dotted, same colour: that joint's "
                             "limits, named at the right)", fontsize=9)
        axes[0, c].set_ylabel("q [rad]")
        axes[1, c].set_title(f"{name}: joint speed / speed limit", fontsize=9)
        axes[1, c].set_ylabel("q̇ / q̇_max [1]")
        axes[1, c].set_xlabel("t [s]")
        for bound in (1.0, -1.0):
            axes[1, c].axhline(bound, color="k", lw=0.8)
    for row in axes:
        row[-1].legend(ncol=1, fontsize=7, loc="upper left", bbox_to_anchor=(1.0, 1.0))
    joints = fig
    fig, axes = plt.subplots(1, 3, figsize=(14, 4))
    axes[0].plot(pos[:, 0], pos[:, 2])
    axes[0].set_xlabel("tray x [m]")
    axes[0].set_ylabel("tray z [m]")
    axes[0].set_title("tray path (side view)")
    axes[0].axis("equal")
    axes[1].semilogy(t, np.maximum(err_m, 1e-17), color="C0")
    axes[1].set_ylabel("closure position error [m]")
    axes[2].semilogy(t, np.maximum(err_rad, 1e-17), color="C1", ls="--")
    axes[2].set_ylabel("closure orientation error [rad]")
    for ax in axes[1:]:
        ax.set_xlabel("t [s]")
        ax.set_title("closure error between the two grasps", fontsize=9)
    return {"dual_panda_tray_joints.png": joints, "dual_panda_tray_task.png": fig}


def plot(out_dir: Path, t: Array, q: dict[str, Array], qd: dict[str, Array],
         pos: Array, err_m: Array, err_rad: Array) -> list[Path]:
    """Write the two figures; returns their paths."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    out_dir.mkdir(parents=True, exist_ok=True)
    paths = []
    for name, fig in figures(t, q, qd, pos, err_m, err_rad).items():
        fig.tight_layout()
        fig.savefig(out_dir / name, dpi=100)
        plt.close(fig)
        paths.append(out_dir / name)
    return paths


def run(out_dir: Path | str = DEFAULT_OUT, duration: float = 6.0, dt: float = 0.01, *,
        collision: bool = True, verbose: bool = True) -> dict[str, Any]:
    """Plan the tray carry, plot it and return a summary.

    Args:
        out_dir: Folder for the figures.
        duration: Length of the tray motion [s].
        dt: Step [s].
        collision: Whether to avoid collisions with the capsule models.
        verbose: Print the summary.

    Returns:
        ``{"status", "steps", "max_closure_error_m", "max_closure_error_rad",
        "max_task_error_m", "max_joint_limit_violation", "max_speed_violation",
        "min_clearance_m", "plan_time_s", "figures", "q"}``.
    """
    req, grasps = build_request(duration, dt, collision=collision)
    result = kdqp.plan(req).arrays()
    q = {r.name: np.asarray(r.q) for r in result.robots}
    qd = {r.name: np.asarray(r.qd) for r in result.robots}
    pos, err_m, err_rad = closure_errors(req, q, grasps)
    figures = plot(Path(out_dir), np.asarray(result.t), q, qd, pos, err_m, err_rad)
    write_html(req, result, Path(out_dir) / "dual_panda_tray_view.html")  # 3D, offline
    d = result.diagnostics
    summary = {
        "status": result.status, "steps": d.steps,
        "max_closure_error_m": float(err_m.max()), "max_closure_error_rad": float(err_rad.max()),
        "max_task_error_m": d.max_task_error_m,
        "max_joint_limit_violation": d.max_joint_limit_violation,
        "max_speed_violation": d.max_speed_violation, "min_clearance_m": d.min_clearance_m,
        "plan_time_s": d.plan_time_s, "figures": [str(f) for f in figures], "q": q,
    }
    if verbose:
        print(f"status {result.status}, {d.steps} steps in {d.plan_time_s:.3f} s; closure "
              f"error ≤ {err_m.max():.2e} m / {err_rad.max():.2e} rad; task error ≤ "
              f"{d.max_task_error_m:.2e} m; min clearance {d.min_clearance_m}")
        for f in figures:
            print(f"wrote {f}")
    return summary


def main(argv: list[str] | None = None) -> None:
    """Command line entry point."""
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--duration", type=float, default=6.0)
    parser.add_argument("--dt", type=float, default=0.01)
    parser.add_argument("--out", type=Path, default=DEFAULT_OUT)
    parser.add_argument("--no-collision", action="store_true")
    args = parser.parse_args(argv)
    run(args.out, args.duration, args.dt, collision=not args.no_collision)


if __name__ == "__main__":
    main()
