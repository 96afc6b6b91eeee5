"""Online control over the service's WebSocket: loopback round trip of a tick at 500 Hz.

Starts its own ``kdqp serve`` (1 planning worker) on a free 127.0.0.1 port, opens a
control session (``/v1/control``, through :meth:`kdqp.Client.control`) for the two Pandas
carrying a tray (``examples/dual_panda_tray.py``: 14 joints, hard closure, daqp), with and
without the 14-capsule collision model, and sends one tick every 2 ms (500 Hz) for
``--seconds`` seconds, in JSON and in binary framing. The robot is simulated as perfect
(``q += dt · qd``); the target is the tray's path and the twist reaching its next pose
within the tick. Each tick's round trip is timed in the client, from before the request is
encoded to after the answer is decoded; the server-side tick (``time_s``, the controller's
own time) is reported beside it. Nothing is left out: every tick counts in the figures.

Pacing is on absolute deadlines (tick ``k`` is sent at ``start + k / 500 s``): the client
sleeps until ``--spin-us`` before the deadline, then busy-waits to it (a sleep alone
overshoots by the timer slack); how late each send was is reported too (``late_p99_us``).
With ``--runs N`` every case runs N times, the cases alternating, and the figures of each
run and of all runs pooled are given. The load average of the machine before and after is
printed and kept: on a shared machine, other processes make the tails.

Prints a table (median, p90, p99, max round trip [µs]; target p99 ≤ 1 ms, reported, not
asserted) and writes the figures as JSON (``--json``, default ``bench_control_ws.json``)::

    python examples/bench_control_ws.py [--seconds 3] [--runs 1] [--spin-us 100]
                                        [--json bench_control_ws.json]
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import sys
import time
from collections import Counter
from pathlib import Path
from typing import Any

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
sys.path.insert(0, str(Path(__file__).resolve().parent))

from dual_panda_tray import build_request, tray_path

import kdqp
from kdqp.models.panda import Q_READY
from kdqp.schemas import Pose
from kdqp.se3 import inverse, log6
from kdqp.service.testing import serve

#: Tick rate [Hz] and the round-trip target [s].
RATE_HZ = 500.0
TARGET_P99_S = 1e-3
#: Period of the tray's motion [s] (the example's default duration).
PERIOD_S = 6.0
ENV = {"KDQP_LOG_LEVEL": "warning", "KDQP_CONTROL_MAX_RATE_HZ": "5000"}


def description(collision: bool) -> tuple[dict[str, Any], Any]:
    """The tray controller's description (no trajectory) and the tray's start pose."""
    req, _ = build_request(PERIOD_S, 1.0 / RATE_HZ, collision=collision)
    start = Pose.model_validate(req["task"].pop("trajectory")["poses"][0]).matrix()
    return req, start


def _pace(deadline: float, spin_s: float) -> None:
    """Wait until ``deadline`` (``time.perf_counter``): sleep, then busy-wait ``spin_s``."""
    wait = deadline - spin_s - time.perf_counter()
    if wait > 0:
        time.sleep(wait)
    while time.perf_counter() < deadline:
        pass


def _figures(rtt: np.ndarray, late: np.ndarray) -> dict[str, Any]:
    """Round-trip figures [µs] of a set of ticks (all of them: no outlier dropped)."""
    return {"ticks": int(rtt.size),
            "rtt_median_us": 1e6 * float(np.median(rtt)),
            "rtt_p90_us": 1e6 * float(np.percentile(rtt, 90)),
            "rtt_p99_us": 1e6 * float(np.percentile(rtt, 99)),
            "rtt_max_us": 1e6 * float(rtt.max()),
            "late_p99_us": 1e6 * float(np.percentile(late, 99)),
            "meets_p99": bool(np.percentile(rtt, 99) <= TARGET_P99_S)}


def run_session(client: kdqp.Client, collision: bool, framing: str, seconds: float,
                spin_s: float = 1e-4) -> dict[str, Any]:
    """One paced session; its round-trip and server-tick figures (``rtt_s``: every round
    trip [s], ``late_s``: how late each send was [s])."""
    desc, start = description(collision)
    dt = 1.0 / RATE_HZ
    q = np.tile(np.asarray(Q_READY, dtype=float), 2)
    rtt, late, server, statuses, task_error = [], [], [], Counter[str](), 0.0
    with client.control(desc, framing=framing) as session:
        count = int(seconds * RATE_HZ)
        began = time.perf_counter() + dt
        for k in range(count):
            t = k * dt
            pose, after = tray_path(t, PERIOD_S, start), tray_path(t + dt, PERIOD_S, start)
            twist = log6(after @ inverse(pose)) / dt
            _pace(began + t, spin_s)
            sent = time.perf_counter()
            tick = session.step(q, pose, twist, dt)
            rtt.append(time.perf_counter() - sent)
            late.append(sent - began - t)
            server.append(tick.time_s)
            statuses[tick.status] += 1
            task_error = max(task_error, tick.task_error)
            q = q + dt * np.concatenate(tick.qd)
        elapsed = time.perf_counter() - began
    return {"collision": collision, "framing": framing, "achieved_rate_hz": count / elapsed,
            **_figures(np.asarray(rtt), np.asarray(late)),
            "server_tick_median_us": 1e6 * float(np.median(server)),
            "statuses": dict(statuses), "max_task_error": task_error,
            "rtt_s": rtt, "late_s": late}


CASES = ((False, "json"), (False, "binary"), (True, "json"), (True, "binary"))


def run(seconds: float = 3.0, runs: int = 1, spin_s: float = 1e-4) -> dict[str, Any]:
    """Every case (with and without capsules, JSON and binary framing) ``runs`` times,
    alternating; each run's figures and all runs' pooled."""
    rows, load_before = [], os.getloadavg()
    with serve(ENV, workers=1) as server, kdqp.Client(server.url) as client:
        run_session(client, False, "json", 0.5, spin_s)  # warm up the server and the path
        for k in range(runs):
            for collision, framing in CASES:
                row = run_session(client, collision, framing, seconds, spin_s)
                rows.append({"run": k, **row})
    pooled = []
    for collision, framing in CASES:
        mine = [r for r in rows if (r["collision"], r["framing"]) == (collision, framing)]
        pooled.append({"collision": collision, "framing": framing, "runs": len(mine),
                       **_figures(np.concatenate([r["rtt_s"] for r in mine]),
                                  np.concatenate([r["late_s"] for r in mine])),
                       "statuses": dict(sum((Counter(r["statuses"]) for r in mine),
                                            Counter[str]()))})
    for r in rows:
        del r["rtt_s"], r["late_s"]
    return {"rate_hz": RATE_HZ, "seconds": seconds, "runs": runs, "spin_us": 1e6 * spin_s,
            "target_p99_us": 1e6 * TARGET_P99_S,
            "machine": {"cpus": os.cpu_count(), "python": platform.python_version(),
                        "loadavg_before": list(load_before),
                        "loadavg_after": list(os.getloadavg())},
            "cases": rows, "pooled": pooled}


def _print(rows: list[dict[str, Any]], run_column: bool) -> None:
    print(f"{'case':22s} {'run':>4s} {'median':>7s} {'p90':>7s} {'p99':>7s} {'max':>7s} "
          f"{'late99':>7s} {'tick':>5s}  status")
    for row in rows:
        name = f"{'capsules' if row['collision'] else 'no collision'} {row['framing']}"
        tick = f"{row['server_tick_median_us']:5.0f}" if "server_tick_median_us" in row \
            else f"{'':5s}"
        run = str(row["run"]) if run_column else "all"
        print(f"{name:22s} {run:>4s} {row['rtt_median_us']:7.0f} {row['rtt_p90_us']:7.0f} "
              f"{row['rtt_p99_us']:7.0f} {row['rtt_max_us']:7.0f} {row['late_p99_us']:7.0f} "
              f"{tick}  {row['statuses']}")


def main() -> int:
    """Run, print the table, write the JSON."""
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--seconds", type=float, default=3.0, help="Length of each session.")
    parser.add_argument("--runs", type=int, default=1, help="Sessions per case (alternating).")
    parser.add_argument("--spin-us", type=float, default=100.0,
                        help="Busy-wait before each send's deadline [µs].")
    parser.add_argument("--json", default="bench_control_ws.json", help="Output file.")
    args = parser.parse_args()
    out = run(args.seconds, max(args.runs, 1), 1e-6 * args.spin_us)
    machine = out["machine"]
    print(f"kdqp control WebSocket, dual-Panda tray, {RATE_HZ:g} Hz, loopback round trip [µs] "
          f"(load average {machine['loadavg_before'][0]:.2f} before, "
          f"{machine['loadavg_after'][0]:.2f} after; {machine['cpus']} CPUs)")
    _print(out["cases"], True)
    if out["runs"] > 1:
        print()
        _print(out["pooled"], False)
    met = all(row["meets_p99"] for row in out["pooled"])
    print(f"\np99 ≤ {out['target_p99_us']:.0f} µs: {'met' if met else 'NOT met'} in every case "
          f"(all runs pooled)")
    Path(args.json).write_text(json.dumps(out, indent=2))
    return 0


if __name__ == "__main__":
    sys.exit(main())
