"""Online control over the service's WebSocket: loopback round trip of a tick at 500 Hz.

Starts its own ``kdqp serve`` (1 planning worker) on a free 127.0.0.1 port, opens a
control session (``/v1/control``, through :meth:`kdqp.Client.control`) for the two Pandas
carrying a tray (``examples/dual_panda_tray.py``: 14 joints, hard closure, daqp), with and
without the 14-capsule collision model, and sends one tick every 2 ms (500 Hz, paced on
the clock) for ``--seconds`` seconds, in JSON and in binary framing. The robot is simulated
as perfect (``q += dt · qd``); the target is the tray's path and the twist reaching its
next pose within the tick. Each tick's round trip is timed in the client, from before the
send to after the answer is decoded; the server-side tick (``time_s``, the controller's own
time) is reported beside it.

Prints a table (median, p90, p99, max round trip [µs]; target p99 ≤ 1 ms, reported, not
asserted) and writes the figures as JSON (``--json``, default ``bench_control_ws.json``)::

    python examples/bench_control_ws.py [--seconds 3] [--json bench_control_ws.json]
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


def run_session(client: kdqp.Client, collision: bool, framing: str, seconds: float
                ) -> dict[str, Any]:
    """One paced session; its round-trip and server-tick figures."""
    desc, start = description(collision)
    dt = 1.0 / RATE_HZ
    q = np.tile(np.asarray(Q_READY, dtype=float), 2)
    rtt, server, statuses, task_error = [], [], Counter[str](), 0.0
    with client.control(desc, framing=framing) as session:
        count = int(seconds * RATE_HZ)
        began = time.perf_counter()
        for k in range(count):
            t = k * dt
            pose, after = tray_path(t, PERIOD_S, start), tray_path(t + dt, PERIOD_S, start)
            twist = log6(after @ inverse(pose)) / dt
            wait = began + t - time.perf_counter()
            if wait > 0:
                time.sleep(wait)
            sent = time.perf_counter()
            tick = session.step(q, pose, twist, dt)
            rtt.append(time.perf_counter() - sent)
            server.append(tick.time_s)
            statuses[tick.status] += 1
            task_error = max(task_error, tick.task_error)
            q = q + dt * np.concatenate(tick.qd)
        elapsed = time.perf_counter() - began
    r = np.asarray(rtt)
    return {"collision": collision, "framing": framing, "ticks": count,
            "achieved_rate_hz": count / elapsed,
            "rtt_median_us": 1e6 * float(np.median(r)),
            "rtt_p90_us": 1e6 * float(np.percentile(r, 90)),
            "rtt_p99_us": 1e6 * float(np.percentile(r, 99)),
            "rtt_max_us": 1e6 * float(r.max()),
            "server_tick_median_us": 1e6 * float(np.median(server)),
            "meets_p99": bool(np.percentile(r, 99) <= TARGET_P99_S),
            "statuses": dict(statuses), "max_task_error": task_error}


def run(seconds: float = 3.0) -> dict[str, Any]:
    """Every case: with and without capsules, JSON and binary framing."""
    rows = []
    with serve(ENV, workers=1) as server, kdqp.Client(server.url) as client:
        run_session(client, False, "json", 0.5)  # warm up the server and the connection
        for collision in (False, True):
            for framing in ("json", "binary"):
                rows.append(run_session(client, collision, framing, seconds))
    return {"rate_hz": RATE_HZ, "seconds": seconds, "target_p99_us": 1e6 * TARGET_P99_S,
            "machine": {"cpus": os.cpu_count(), "python": platform.python_version()},
            "cases": rows}


def main() -> int:
    """Run, print the table, write the JSON."""
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--seconds", type=float, default=3.0, help="Length of each session.")
    parser.add_argument("--json", default="bench_control_ws.json", help="Output file.")
    args = parser.parse_args()
    out = run(args.seconds)
    print(f"kdqp control WebSocket, dual-Panda tray, {RATE_HZ:g} Hz, loopback round trip [µs]")
    print(f"{'case':22s} {'median':>8s} {'p90':>8s} {'p99':>8s} {'max':>8s} {'tick':>8s}  status")
    for row in out["cases"]:
        name = f"{'capsules' if row['collision'] else 'no collision'} {row['framing']}"
        print(f"{name:22s} {row['rtt_median_us']:8.0f} {row['rtt_p90_us']:8.0f} "
              f"{row['rtt_p99_us']:8.0f} {row['rtt_max_us']:8.0f} "
              f"{row['server_tick_median_us']:8.0f}  {row['statuses']}")
    met = all(row["meets_p99"] for row in out["cases"])
    print(f"\np99 ≤ {out['target_p99_us']:.0f} µs: {'met' if met else 'NOT met'} in every case")
    Path(args.json).write_text(json.dumps(out, indent=2))
    return 0


if __name__ == "__main__":
    sys.exit(main())
