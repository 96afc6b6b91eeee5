"""The examples' and ``kdqp plan --plot``'s figures: every axis labelled with one unit,
overlaid curves told apart by style, limit lines in their joint's colour."""

from __future__ import annotations

import importlib.util
import re
import sys
from collections.abc import Iterator
from pathlib import Path
from types import ModuleType
from typing import Any

import matplotlib
import numpy as np
import pytest

import kdqp
from kdqp.cli import plot_figure
from kdqp.paper import paper_request

matplotlib.use("Agg")
import matplotlib.pyplot as plt

ROOT = Path(__file__).resolve().parents[1]
UNIT = re.compile(r"\[([^\]]+)\]")


def example(name: str) -> ModuleType:
    spec = importlib.util.spec_from_file_location(f"example_{name}", ROOT / "examples" /
                                                  f"{name}.py")
    assert spec is not None and spec.loader is not None
    module = importlib.util.module_from_spec(spec)
    sys.modules[spec.name] = module
    spec.loader.exec_module(module)
    return module


@pytest.fixture(autouse=True)
def close_figures() -> Iterator[None]:
    yield
    plt.close("all")


def check_axes(fig: Any) -> None:
    """Each axis: a y label with exactly one unit, an x label with one unit on the bottom
    row, and its curves distinct in (colour, line style, marker)."""
    for ax in fig.axes:
        if not ax.get_lines() and not ax.get_ylabel():
            continue  # a colour bar or an empty panel
        units = UNIT.findall(ax.get_ylabel())
        assert len(units) == 1, ax.get_ylabel()
        if ax.get_subplotspec() is None or ax.get_subplotspec().is_last_row():
            assert len(UNIT.findall(ax.get_xlabel())) == 1, (ax.get_title(), ax.get_xlabel())
        curves = [ln for ln in ax.get_lines() if len(ln.get_xdata()) > 2]
        looks = {(ln.get_color(), ln.get_linestyle(), ln.get_marker()) for ln in curves}
        assert len(looks) == len(curves), ax.get_title()


@pytest.fixture(scope="module")
def paper() -> tuple[dict[str, Any], kdqp.PlanResult, kdqp.PlanResult]:
    request = paper_request(dt=0.1)
    return (request, kdqp.plan(request).arrays(),
            kdqp.plan(paper_request(dt=0.1, method="pinv")).arrays())


def test_paper_figures(paper: tuple[dict[str, Any], kdqp.PlanResult, kdqp.PlanResult]
                       ) -> None:
    request, qp, pinv = paper
    figs = example("paper_dual_roboturb").figures(qp, pinv, request)
    assert set(figs) == {"paper_joints.png", "paper_qp_vs_pinv.png", "paper_task_error.png"}
    for fig in figs.values():
        check_axes(fig)
    joints = {UNIT.findall(ax.get_ylabel())[0] for ax in figs["paper_joints.png"].axes}
    assert joints == {"m", "rad"}  # the carriage's [m] and the arms' [rad] split
    differences = {UNIT.findall(ax.get_ylabel())[0] for ax in figs["paper_qp_vs_pinv.png"].axes}
    assert differences == {"m", "rad"}
    error = figs["paper_task_error.png"].axes[0]
    lines = {ln.get_label(): ln for ln in error.get_lines()}
    qp_task, pinv_task = lines["QP task"], lines["pinv task"]
    # the QP curve is not hidden under the pinv one: another style, and pinv is marked
    assert qp_task.get_linestyle() != pinv_task.get_linestyle()
    assert pinv_task.get_marker() not in (None, "None", "")
    assert error.get_legend() is not None


def test_tray_figures() -> None:
    tray = example("dual_panda_tray")
    req, grasps = tray.build_request(0.6, 0.1, collision=False)
    result = kdqp.plan(req).arrays()
    q = {r.name: np.asarray(r.q) for r in result.robots}
    qd = {r.name: np.asarray(r.qd) for r in result.robots}
    pos, err_m, err_rad = tray.closure_errors(req, q, grasps)
    figs = tray.figures(np.asarray(result.t), q, qd, pos, err_m, err_rad)
    for fig in figs.values():
        check_axes(fig)
    from kdqp.models.panda import Q_MAX, Q_MIN

    positions = figs["dual_panda_tray_joints.png"].axes[0]
    curves = {ln.get_label(): ln for ln in positions.get_lines() if ln.get_label() in
              {f"q{j + 1}" for j in range(7)}}
    for j in range(7):
        colour = curves[f"q{j + 1}"].get_color()
        limits = [ln for ln in positions.get_lines() if len(ln.get_xdata()) == 2
                  and ln.get_color() == colour]
        assert sorted(float(ln.get_ydata()[0]) for ln in limits) == pytest.approx(
            sorted((Q_MIN[j], Q_MAX[j])))


def test_cli_plot_splits_units_and_keeps_the_legend_outside(
        paper: tuple[dict[str, Any], kdqp.PlanResult, kdqp.PlanResult]) -> None:
    request, qp, _ = paper
    units = [["m" if j["type"] == "prismatic" else "rad" for j in r["joints"]]
             for r in request["robots"]]
    fig = plot_figure(qp, units)
    check_axes(fig)
    assert len(fig.axes) == 4  # two robots × ([m], [rad])
    fig.canvas.draw()
    for ax in fig.axes:
        legend = ax.get_legend()
        assert legend is not None
        box, frame = legend.get_window_extent(), ax.get_window_extent()
        assert box.x0 >= frame.x1 - 1.0  # right of the plotting area, over no curve
