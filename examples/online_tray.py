"""Online control of the dual-Panda tray: kdqp's controller at 1 kHz on a simulated robot.

The two Pandas of ``examples/dual_panda_tray.py`` carry the tray along its sway, lift and
yaw motion (one ``--period`` of ``tray_path``), driven tick by tick by
:class:`kdqp.Controller` (one QP per tick, daqp, Franka's position, speed, acceleration
and jerk limits, hard closure) instead of a plan made beforehand. The simulated robot is
not perfect:

* **measurement noise**: the controller sees ``q + n`` with ``n`` Gaussian, standard
  deviation ``--noise`` [rad] per joint, seeded (``--seed``);
* **speed-tracking lag**: each joint's real speed follows the commanded one through a
  first-order lag of time constant ``--lag`` [s] (``τ v̇ = v_cmd − v``, integrated
  exactly over each tick).

The controller closes the loop on the measured joints (``solver.feedback_gain``,
``--gain``, default 0.2) and is given the tray's pose and feedforward twist at each tick.
The closure error (the two grasps' disagreement on the tray pose) and the task error
(tool poses against their targets) are measured on the true joints: the lag, not the
noise, dominates them (≈1e-5 m with τ = 3 ms).

The defaults (σ = 1e-6 rad, gain 0.2) keep every tick ``ok``. More noise asks, now and
then, for a correction whose jerk exceeds Franka's jerk limits (3750 rad/s³ on joint 2):
that tick is ``relaxed`` (the closure kept, the tray's target missed by the least slack)
and the next ticks catch up (measured over the 4 s, gain 0.2: σ = 3e-6 rad, 60 of 4000
ticks relaxed, largest task error 1.4e-5 m). At σ = 1e-5 rad the noise's share of every
correction leaves too little of the jerk limit to follow the tray: 3992 ticks are
relaxed and the tray lags by up to 0.18 m, the closure still within 2e-5 m. The
summary's "not ok" count shows it.

Figures (headless, matplotlib Agg) go to ``--out`` (default ``examples/out/``):
``online_tray_closure.png`` (closure and task error against time) and
``online_tray_speeds.png`` (the real joint speeds of both arms, each joint's speed
limits dotted in its colour). A summary is printed (largest closure and task errors,
tick median and 90th percentile, ticks not ``ok``).

Run ``python examples/online_tray.py [--duration S] [--period S] [--dt S] [--noise RAD]
[--lag S] [--gain G] [--seed N] [--out DIR]``; ``--duration`` (default: one period) may
stop the run early (the tests run a fraction of a second).
"""

from __future__ import annotations

import argparse
import math
import sys
import time
from pathlib import Path
from typing import Any

import numpy as np

import kdqp
from kdqp.compile import robot_from_spec
from kdqp.models.panda import Q_READY, QD_MAX, panda
from kdqp.robot import Robot
from kdqp.schemas import Pose
from kdqp.se3 import Array, inverse, log6, pose_distance

HERE = Path(__file__).resolve().parent
sys.path.insert(0, str(HERE))
from dual_panda_tray import STYLES, build_request, tray_path  # noqa: E402

DEFAULT_OUT = HERE / "out"


class LaggingRobot:
    """Joints whose speeds follow the commands through a first-order lag.

    Args:
        q0: Start joints (n,) [rad], at rest.
        lag: Time constant τ of the speed tracking [s] (0: perfect tracking).
    """

    def __init__(self, q0: Array, lag: float) -> None:
        self.q = np.array(q0, dtype=float)
        self.v = np.zeros_like(self.q)
        self.lag = float(lag)

    def hold(self, command: Array, dt: float) -> None:
        """Apply a speed command over ``dt`` [s]: ``τ v̇ = command − v``, exactly."""
        if self.lag <= 0.0:
            self.v = np.array(command, dtype=float)
            self.q = self.q + dt * self.v
            return
        decay = math.exp(-dt / self.lag)
        gap = self.v - command
        self.q = self.q + dt * command + self.lag * (1.0 - decay) * gap
        self.v = command + decay * gap


def _robots(req: dict[str, Any]) -> list[Robot]:
    """kdqp's models of the request's two Pandas (to measure the true errors)."""
    return [robot_from_spec(panda(r["name"], Pose.model_validate(r["base"])), r["name"])
            for r in req["robots"]]


def tray_targets(period: float, dt: float, ticks: int, start: Array) -> tuple[Array, Array]:
    """The tray's poses at the ticks (ticks+1 × 4 × 4) and the twists between them
    (ticks × 6, world ``[ω; v]`` [rad/s], [m/s])."""
    poses = np.stack([tray_path(k * dt, period, start) for k in range(ticks + 1)])
    twists = np.stack([log6(poses[k + 1] @ inverse(poses[k])) / dt for k in range(ticks)])
    return poses, twists


def simulate(period: float, duration: float, dt: float, *, noise: float, lag: float,
             gain: float, seed: int) -> dict[str, Any]:
    """Run the controller on the lagging, noisy robot.

    Returns:
        ``{"t" (K+1,), "q" (K+1 × 14) true joints, "qd" (K+1 × 14) real speeds,
        "tick_s" (K,) wall time of each tick, "status" (K,) tick statuses, "trays",
        "grasps", "req"}``.
    """
    req, grasps = build_request(period, dt, collision=False)
    del req["task"]["trajectory"], req["task"]["object_links"]
    req["solver"]["feedback_gain"] = gain
    controller = kdqp.Controller(req)
    start = _robots(req)[0].tool_in_world(np.array(Q_READY)) @ inverse(grasps["left"])
    ticks = round(duration / dt)
    trays, twists = tray_targets(period, dt, ticks, start)
    rng = np.random.default_rng(seed)
    robot = LaggingRobot(np.tile(Q_READY, 2), lag)
    qs, vs, wall, status = [robot.q.copy()], [robot.v.copy()], np.zeros(ticks), []
    for k in range(ticks):
        measured = robot.q + rng.normal(0.0, noise, robot.q.shape)
        begin = time.perf_counter()
        tick = controller.step(measured, trays[k], twists[k], dt)
        wall[k] = time.perf_counter() - begin
        status.append(tick.status)
        robot.hold(np.concatenate(tick.qd), dt)
        qs.append(robot.q.copy())
        vs.append(robot.v.copy())
    return {"t": np.arange(ticks + 1) * dt, "q": np.asarray(qs), "qd": np.asarray(vs),
            "tick_s": wall, "status": status, "trays": trays, "grasps": grasps, "req": req}


def errors(run: dict[str, Any]) -> tuple[Array, Array, Array]:
    """Per tick time, on the true joints: closure error [m] and [rad] (the two grasps'
    tray poses) and task error [m] (largest tool position gap to its target)."""
    req, grasps, trays, q = run["req"], run["grasps"], run["trays"], run["q"]
    robots = _robots(req)
    g = [grasps[r["name"]] for r in req["robots"]]
    k = q.shape[0]
    closure_m, closure_rad, task_m = np.zeros(k), np.zeros(k), np.zeros(k)
    for i in range(k):
        tools = [r.tool_in_world(q[i, 7 * a:7 * a + 7]) for a, r in enumerate(robots)]
        implied = [t @ inverse(ga) for t, ga in zip(tools, g, strict=True)]
        closure_m[i], closure_rad[i] = pose_distance(implied[0], implied[1])
        task_m[i] = max(pose_distance(t, trays[i] @ ga)[0]
                        for t, ga in zip(tools, g, strict=True))
    return closure_m, closure_rad, task_m


def _speed_figure(t: Array, qd: Array, names: list[str]) -> Any:
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(1, len(names), figsize=(13, 4.5), sharey=True)
    for a, (ax, name) in enumerate(zip(axes, names, strict=True)):
        for j in range(7):
            colour = f"C{j}"
            ax.plot(t, qd[:, 7 * a + j], color=colour, ls=STYLES[j % len(STYLES)],
                    label=f"q{j + 1}")
            for bound in (-QD_MAX[j], QD_MAX[j]):  # the joint's speed limits, its colour
                ax.axhline(bound, color=colour, lw=1.2, ls=(j % 4, (1, 3)), alpha=0.9)
        for bound in sorted(set(QD_MAX)):  # which joints share each limit line
            joints = [j for j in range(7) if QD_MAX[j] == bound]
            label = f"q{joints[0] + 1}–q{joints[-1] + 1}: ±{bound:g} rad/s"
            ax.annotate(label, (1.0, bound), xycoords=("axes fraction", "data"),
                        ha="right", va="bottom", fontsize=7, color=f"C{joints[-1]}")
        ax.set_title(f"{name}: real joint speeds (dotted, same colour: that joint's "
                     "limits)", fontsize=9)
        ax.set_xlabel("t [s]")
    axes[0].set_ylabel("q̇ [rad/s]")
    axes[-1].legend(fontsize=7, loc="upper left", bbox_to_anchor=(1.0, 1.0))
    return fig


def _error_figure(t: Array, closure_m: Array, closure_rad: Array, task_m: Array) -> Any:
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(1, 3, figsize=(14, 4))
    floor = 1e-17
    t, closure_m, closure_rad, task_m = t[1:], closure_m[1:], closure_rad[1:], task_m[1:]
    axes[0].semilogy(t, np.maximum(closure_m, floor), color="C0")
    axes[0].set_ylabel("closure position error [m]")
    axes[1].semilogy(t, np.maximum(closure_rad, floor), color="C1", ls="--")
    axes[1].set_ylabel("closure orientation error [rad]")
    axes[2].semilogy(t, np.maximum(task_m, floor), color="C2", ls="-.")
    axes[2].set_ylabel("task position error [m]")
    titles = ("closure: the two grasps' tray poses", "closure: the two grasps' tray poses",
              "task: tools against their targets")
    for ax, title in zip(axes, titles, strict=True):
        ax.set_xlabel("t [s]")
        ax.set_title(f"{title} (true joints)", fontsize=9)
    return fig


def plot(out_dir: Path, run: dict[str, Any], closure_m: Array, closure_rad: Array,
         task_m: Array) -> list[Path]:
    """Write the two figures; returns their paths."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    out_dir.mkdir(parents=True, exist_ok=True)
    names = [r["name"] for r in run["req"]["robots"]]
    figures = {"online_tray_closure.png": _error_figure(run["t"], closure_m, closure_rad,
                                                        task_m),
               "online_tray_speeds.png": _speed_figure(run["t"], run["qd"], names)}
    paths = []
    for name, fig in figures.items():
        fig.tight_layout()
        fig.savefig(out_dir / name, dpi=100)
        plt.close(fig)
        paths.append(out_dir / name)
    return paths


def run(out_dir: Path | str = DEFAULT_OUT, *, duration: float | None = None,
        period: float = 4.0, dt: float = 1e-3, noise: float = 1e-6, lag: float = 0.003,
        gain: float = 0.2, seed: int = 0, verbose: bool = True) -> dict[str, Any]:
    """Simulate, plot and summarise (module docstring).

    Args:
        out_dir: Folder for the figures.
        duration: Run length [s] (default: one period).
        period: Length of the tray motion [s].
        dt: Tick [s].
        noise: Standard deviation of the measurement noise [rad].
        lag: Time constant of the speed tracking [s].
        gain: The controller's feedback gain (share of the measured error removed per
            tick).
        seed: Seed of the noise.
        verbose: Print the summary.

    Returns:
        ``{"ticks", "not_ok", "max_closure_error_m", "max_closure_error_rad",
        "max_task_error_m", "tick_median_us", "tick_p90_us", "max_speed_ratio",
        "figures"}``.
    """
    length = period if duration is None else duration
    sim = simulate(period, length, dt, noise=noise, lag=lag, gain=gain, seed=seed)
    closure_m, closure_rad, task_m = errors(sim)
    figures = plot(Path(out_dir), sim, closure_m, closure_rad, task_m)
    summary = {
        "ticks": len(sim["status"]),
        "not_ok": sum(s != "ok" for s in sim["status"]),
        "max_closure_error_m": float(closure_m.max()),
        "max_closure_error_rad": float(closure_rad.max()),
        "max_task_error_m": float(task_m.max()),
        "tick_median_us": float(np.median(sim["tick_s"])) * 1e6,
        "tick_p90_us": float(np.percentile(sim["tick_s"], 90)) * 1e6,
        "max_speed_ratio": float(np.max(np.abs(sim["qd"]) / np.tile(QD_MAX, 2))),
        "figures": [str(f) for f in figures],
    }
    if verbose:
        print(f"{summary['ticks']} ticks of {dt * 1e3:g} ms (noise σ = {noise:g} rad, lag "
              f"τ = {lag * 1e3:g} ms, feedback gain {gain:g}), {summary['not_ok']} not ok")
        print(f"max closure error {summary['max_closure_error_m']:.2e} m / "
              f"{summary['max_closure_error_rad']:.2e} rad; max task error "
              f"{summary['max_task_error_m']:.2e} m")
        print(f"tick median {summary['tick_median_us']:.1f} µs, p90 "
              f"{summary['tick_p90_us']:.1f} µs; largest speed / limit "
              f"{summary['max_speed_ratio']:.3f}")
        for f in figures:
            print(f"wrote {f}")
    return summary


def main(argv: list[str] | None = None) -> None:
    """Command line entry point."""
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--duration", type=float, default=None, help="run length [s]")
    parser.add_argument("--period", type=float, default=4.0, help="tray motion [s]")
    parser.add_argument("--dt", type=float, default=1e-3, help="tick [s]")
    parser.add_argument("--noise", type=float, default=1e-6, help="σ of q noise [rad]")
    parser.add_argument("--lag", type=float, default=0.003, help="speed lag τ [s]")
    parser.add_argument("--gain", type=float, default=0.2, help="feedback gain")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--out", type=Path, default=DEFAULT_OUT)
    args = parser.parse_args(argv)
    run(args.out, duration=args.duration, period=args.period, dt=args.dt, noise=args.noise,
        lag=args.lag, gain=args.gain, seed=args.seed)


if __name__ == "__main__":
    main()
