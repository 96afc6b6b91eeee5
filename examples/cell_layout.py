"""Work-cell layout: where should the second Roboturb stand for the carry past the pillar?

The seed paper's two Roboturbs carry the part past a 6 cm pillar
(:func:`kdqp.scenes.scene_request`, capsules on every link). This example
sweeps the base of the second robot (``right``) over a 20 × 20 grid of positions
(400 plans through :func:`kdqp.batch`), scores each plan with
:func:`kdqp.studies.base_placement` (feasibility, smallest clearance, smallest
manipulability, distance to joint limits; the time-optimal duration is not available
yet), and saves, in ``--out`` (default ``examples/out/``):

* ``cell_layout.png``: feasibility map and score heat map over the base position x, y
  [m], the optimum marked with a star and the paper's placement with a circle;
* ``cell_layout_best.json``: the best placement's plan request;
* ``cell_layout.csv``: the ranked table.

Run::

    python examples/cell_layout.py [--grid 20] [--dt 0.01] [--workers N] [--ray [ADDRESS]]

``--grid 3 --dt 0.05`` makes a small, fast sweep (the test runs that).
"""

from __future__ import annotations

import argparse
import csv
import json
import math
import time
from pathlib import Path
from typing import Any

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt
import numpy as np
from matplotlib.colors import ListedColormap

from kdqp.scenes import scene_request
from kdqp.studies import Region, base_placement
from kdqp.studies.base_placement import placement_request

HERE = Path(__file__).resolve().parent
#: Where the right Roboturb's base may go (world frame) [m]; the paper puts it at (1.65, −0.3).
REGION = Region("right", x=(1.3, 2.0), y=(-0.75, 0.15))
PAPER_BASE = (1.65, -0.3)
#: Feasibility map codes: no plan (unreachable start, error), infeasible or failed, ok.
STATUS_CODES = {"error": 0, "infeasible": 1, "solver_failed": 1, "ok": 2}
STATUS_LABELS = ("no plan (start unreachable)", "infeasible", "feasible")


def sweep(grid: int, dt: float, executor: str, workers: int | None,
          address: str | None) -> tuple[dict[str, Any], list[dict[str, Any]], float]:
    """Plan every placement; the request, the ranked rows and the wall time [s]."""
    request = scene_request("qp")
    request["dt"] = dt
    tic = time.perf_counter()
    rows = base_placement(request, [REGION], grid=grid, executor=executor,
                          max_workers=workers, address=address, as_frame=False,
                          deadline_s=120.0)
    return request, rows, time.perf_counter() - tic


def _grids(rows: list[dict[str, Any]], grid: int) -> tuple[np.ndarray, ...]:
    """x, y axes and the feasibility / score arrays (grid × grid, [iy, ix])."""
    xs = np.linspace(*REGION.x, grid) if grid > 1 else np.array([sum(REGION.x) / 2])
    ys = np.linspace(*REGION.y, grid) if grid > 1 else np.array([sum(REGION.y) / 2])
    feasible = np.zeros((len(ys), len(xs)))
    score = np.full((len(ys), len(xs)), np.nan)
    for row in rows:
        ix, iy = divmod(row["index"], len(ys))  # candidates run y fastest
        feasible[iy, ix] = STATUS_CODES.get(row["status"], 0)
        score[iy, ix] = row["score"]
    return xs, ys, feasible, score


def plot(rows: list[dict[str, Any]], grid: int, path: Path) -> None:
    """Feasibility and score maps over the base position, optimum marked."""
    xs, ys, feasible, score = _grids(rows, grid)
    best = rows[0]
    fig, axes = plt.subplots(1, 2, figsize=(12, 4.8), sharey=True)
    status_map = ListedColormap(["0.25", "C3", "0.92"])
    panels = ((feasible, "Feasibility", status_map, (-0.5, 2.5)),
              (score, "Score (blank where infeasible)", "viridis", (None, None)))
    for ax, (data, title, cmap, (lo, hi)) in zip(axes, panels, strict=True):
        mesh = ax.pcolormesh(xs, ys, data, cmap=cmap, vmin=lo, vmax=hi, shading="nearest")
        if data is feasible:
            bar = fig.colorbar(mesh, ax=ax, ticks=[0, 1, 2])
            bar.ax.set_yticklabels(STATUS_LABELS, fontsize=8)
        else:
            fig.colorbar(mesh, ax=ax, label="score [0–1]")
        if best["feasible"]:
            ax.plot(best["right.x"], best["right.y"], "r*", ms=16, mec="w",
                    label=f"optimum ({best['right.x']:.2f}, {best['right.y']:.2f}) m")
        ax.plot(*PAPER_BASE, "o", mfc="none", mec="C1", ms=12, mew=2, label="paper placement")
        ax.set_title(title)
        ax.set_xlabel("right robot base x [m]")
        ax.set_aspect("equal")
        ax.legend(loc="lower left", fontsize=8)
    axes[0].set_ylabel("right robot base y [m]")
    fig.suptitle(f"Base placement of the second Roboturb: {len(rows)} plans of the carry "
                 "past the pillar")
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)


def save(request: dict[str, Any], rows: list[dict[str, Any]], out: Path) -> Path:
    """Write the ranked table and the best placement's request; returns the request path."""
    with (out / "cell_layout.csv").open("w", newline="", encoding="utf-8") as fh:
        writer = csv.DictWriter(fh, fieldnames=list(rows[0]))
        writer.writeheader()
        writer.writerows(rows)
    best = out / "cell_layout_best.json"
    best.write_text(json.dumps(placement_request(request, rows[0]), indent=1) + "\n",
                    encoding="utf-8")
    return best


def main(argv: list[str] | None = None) -> int:
    """Run the sweep, print the best placements, save the plot, table and request."""
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n", 1)[0])
    parser.add_argument("--grid", type=int, default=20, help="points per axis (default 20)")
    parser.add_argument("--dt", type=float, default=0.01, help="plan step [s]")
    parser.add_argument("--workers", type=int, help="local worker processes")
    parser.add_argument("--ray", nargs="?", const="local", help="run on Ray (ADDRESS)")
    parser.add_argument("--out", type=Path, default=HERE / "out")
    args = parser.parse_args(argv)
    args.out.mkdir(parents=True, exist_ok=True)
    address = None if args.ray in (None, "local") else args.ray
    request, rows, wall = sweep(args.grid, args.dt, "ray" if args.ray else "local",
                                args.workers, address)
    plot(rows, args.grid, args.out / "cell_layout.png")
    best = save(request, rows, args.out)
    feasible = sum(r["feasible"] for r in rows)
    print(f"{len(rows)} placements in {wall:.1f} s: {feasible} feasible")
    for row in rows[:5]:
        score = "nan" if math.isnan(row["score"]) else f"{row['score']:.3f}"
        print(f"  rank {row['rank']}: right base ({row['right.x']:.3f}, {row['right.y']:.3f}) m"
              f"  score {score}  manipulability {row['min_manipulability'] or 0:.3f}"
              f"  limit margin {row['min_limit_margin'] or 0:.3f}")
    print(f"best request: {best}")
    return 0 if feasible else 1


if __name__ == "__main__":
    raise SystemExit(main())
