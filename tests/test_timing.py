"""Acceleration and jerk limits, and the timing modes (given, scaled, optimal by TOPP-RA),
checked independently: finite differences of the returned q against the limits, forward
kinematics (tests/oracle.py) against the task."""

from __future__ import annotations

import copy
import sys
from pathlib import Path

import numpy as np
import pytest

import kdqp
from kdqp import export, timing
from kdqp.errors import RequestError
from kdqp.paper import paper_request
from kdqp.start import start_configuration
from tests import oracle
from tests.conftest import planar_arm, yaw_quat

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "examples"))
from dual_panda_tray import build_request

EXCESS = 1e-9  # relative excess over a limit allowed by the finite-difference check


def limited_paper(mode: str, accel: float = 2.0, **settings) -> dict:
    """The paper's carry with an acceleration limit on every joint."""
    req = paper_request(**settings)
    req["task"]["timing"] = mode
    for r in req["robots"]:
        for j in r["joints"]:
            j["max_acceleration"] = accel
    return req


@pytest.fixture(scope="module")
def paper_modes() -> dict[str, tuple[dict, kdqp.PlanResult]]:
    out = {}
    for mode in ("given", "scaled", "optimal"):
        req = limited_paper(mode)
        out[mode] = (req, kdqp.plan(req))
    return out


def assert_follows(req: dict, result: kdqp.PlanResult, *, at_rest: bool = False,
                   spin_free: bool = False) -> None:
    """Within every limit by finite differences, and on the task by forward kinematics."""
    assert result.status == "ok", result.message
    excess = oracle.limit_excess(req, result, at_rest=at_rest)
    assert max(excess.values()) <= EXCESS, excess
    task = copy.deepcopy(req)
    # the oracle evaluates the task at task_time: where on the trajectory each sample is
    retimed = result.model_copy(update={"t": result.task_time})
    dist, ang = oracle.task_errors(task, retimed)
    assert dist <= 1e-6 and (spin_free or ang <= 1e-6)


def test_every_mode_keeps_the_limits_and_the_task(paper_modes) -> None:
    for mode, (req, result) in paper_modes.items():
        assert_follows(req, result, at_rest=mode == "optimal")
        d = result.diagnostics
        assert d.max_closure_error_m <= 1e-6
        assert max(max(r) for r in d.peak_acceleration_ratio) <= 1.0 + EXCESS


def test_scaled_equals_given_when_no_limit_binds(paper_modes) -> None:
    _, given = paper_modes["given"]
    _, scaled = paper_modes["scaled"]
    assert abs(scaled.diagnostics.delay_s) < 1e-5
    assert len(scaled.t) == len(given.t)
    q_given = np.hstack([np.asarray(r.q) for r in given.robots])
    q_scaled = np.hstack([np.asarray(r.q) for r in scaled.robots])
    assert np.abs(q_given - q_scaled).max() < 1e-5
    np.testing.assert_allclose(scaled.task_time, given.t, atol=1e-5)


def test_optimal_is_faster_than_a_feasible_given(paper_modes) -> None:
    _, given = paper_modes["given"]
    _, optimal = paper_modes["optimal"]
    assert optimal.diagnostics.duration_s < given.diagnostics.duration_s
    # it starts and ends at rest, and spends its acceleration budget somewhere
    assert max(max(r) for r in optimal.diagnostics.peak_acceleration_ratio) > 0.9
    assert np.abs(np.asarray(optimal.robots[0].qd)[-1]).max() <= 1e-6


def test_optimal_duration_is_toppra_on_the_same_path(paper_modes) -> None:
    """TOPP-RA run directly (toppra, full limits) on the joint path kdqp resolved: kdqp's
    ``optimal`` is never faster, and slower by at most 5 %, the price of an export a
    controller can interpolate within the limits (README, timing): the smooth timing's
    window (``WINDOW_STEPS · dt`` = 0.03 s here, 1.3 %), TOPP-RA's share of the limits
    (0.995) and the uniform slowing that keeps the splined export within them
    (:func:`kdqp.timing.slowed_to_export`, here by 2.3 %); 3.9 % measured."""
    import toppra
    import toppra.algorithm as algo
    import toppra.constraint as constraint

    req, optimal = paper_modes["optimal"]
    problem = kdqp.compile_request(req)
    path = timing.path_of(problem, start_configuration(problem.system, problem.q0))
    n = path.q.shape[1]
    limits = [constraint.JointVelocityConstraint(np.tile([-1e9, 1e9], (n, 1))),
              constraint.JointAccelerationConstraint(np.tile([-2.0, 2.0], (n, 1)))]
    spline = toppra.SplineInterpolator(path.grid, path.q)
    grid = np.linspace(path.grid[0], path.grid[-1], 2001)
    direct = algo.TOPPRA(limits, spline, gridpoints=grid).compute_trajectory(0.0, 0.0)
    assert 0.999 * direct.duration <= optimal.diagnostics.duration_s <= 1.05 * direct.duration
    # kdqp's own TOPP-RA timing of that path, at the full limits, is TOPP-RA's (within 1 %);
    # the rest is the price of the interpolable export named above
    ours = timing.time_path(problem, path, 1.0).duration
    assert abs(ours - direct.duration) <= 0.01 * direct.duration


def test_fast_panda_tray_breaks_given_and_holds_scaled_and_optimal() -> None:
    """Two Pandas (Franka's acceleration and jerk limits): at 1.3 s the given timing breaks
    them; scaled and optimal timing keep every limit."""
    req, _ = build_request(duration=1.3, dt=0.01, collision=False, waypoints=16)
    given = kdqp.plan(req)
    assert given.status == "infeasible"
    assert "binding: the acceleration limit of right" in given.message
    results = {}
    for mode in ("scaled", "optimal"):
        timed = copy.deepcopy(req)
        timed["task"]["timing"] = mode
        results[mode] = kdqp.plan(timed)
        assert_follows(timed, results[mode], at_rest=mode == "optimal")
    assert results["scaled"].diagnostics.delay_s > 0.0
    assert results["optimal"].diagnostics.duration_s <= results["scaled"].diagnostics.duration_s


def test_untimed_waypoints_are_for_optimal_only() -> None:
    req = limited_paper("optimal")
    req["task"]["trajectory"]["times"] = None
    result = kdqp.plan(req)
    assert result.status == "ok" and result.diagnostics.duration_s > 0.0
    req["task"]["timing"] = "given"
    with pytest.raises(RequestError) as info:
        kdqp.plan(req)
    assert info.value.field == "task.trajectory.times"


def test_repeated_untimed_waypoint_is_refused() -> None:
    req = limited_paper("optimal")
    poses = req["task"]["trajectory"]["poses"]
    poses.insert(3, copy.deepcopy(poses[2]))
    req["task"]["trajectory"]["times"] = None
    with pytest.raises(RequestError) as info:
        kdqp.plan(req)
    assert info.value.field == "task.trajectory.poses[3]"


def test_optimal_without_any_limit_is_refused() -> None:
    req = paper_request()
    req["task"]["timing"] = "optimal"
    for r in req["robots"]:
        for j in r["joints"]:
            j.pop("max_velocity", None)
    with pytest.raises(RequestError) as info:
        kdqp.plan(req)
    assert info.value.field == "task.timing"


@pytest.mark.parametrize("field", ["max_acceleration", "max_jerk"])
@pytest.mark.parametrize("value", [0.0, -1.0])
def test_non_positive_limits_are_refused(field: str, value: float) -> None:
    req = paper_request()
    req["robots"][0]["joints"][2][field] = value
    with pytest.raises(RequestError) as info:
        kdqp.plan(req)
    assert info.value.field == f"robots[0].joints[2].{field}"


def test_zero_object_speed_is_refused() -> None:
    req = limited_paper("optimal")
    req["task"]["max_object_speed"] = {"linear": 0.0}
    with pytest.raises(RequestError) as info:
        kdqp.plan(req)
    assert info.value.field == "task.max_object_speed.linear"


def test_object_speed_limit_holds_in_optimal_timing() -> None:
    req = limited_paper("optimal")
    req["task"]["max_object_speed"] = {"linear": 0.02}
    result = kdqp.plan(req)
    assert_follows(req, result, at_rest=True)
    times = np.asarray(result.task_time)
    poses = oracle.trajectory_at(req["task"]["trajectory"], times)
    speed = np.linalg.norm(np.diff(poses[:, :3, 3], axis=0), axis=1) / np.diff(result.t)
    assert speed.max() <= 0.02 * (1 + 1e-6)
    assert speed.max() >= 0.9 * 0.02  # the limit binds


# -- acceleration, jerk and braking in given timing --------------------------------------------
def planar_sweep(accel: float | None, jerk: float | None = None, upper: float | None = None,
                 duration: float = 2.0) -> dict:
    """A redundant planar 4R arm sweeping its tool along a line (position only)."""
    arm = planar_arm("arm", 0.0, 0.0, 0.0, links=(0.4, 0.4, 0.3, 0.2))
    for j in arm["joints"]:
        if accel is not None:
            j["max_acceleration"] = accel
        if jerk is not None:
            j["max_jerk"] = jerk
    if upper is not None:
        arm["joints"][1]["upper"] = upper
    times = [duration * i / 8 for i in range(9)]
    poses = [{"position": [0.9, -0.4 + 0.8 * i / 8, 0.0], "quat_xyzw": yaw_quat(0.0)}
             for i in range(9)]
    return {"space": "planar", "robots": [arm],
            "task": {"kind": "track", "tools": [{
                "robot": "arm", "trajectory": {"times": times, "poses": poses,
                                               "boundary": "clamped"},
                "virtual_chain": {"type": "PPR", "free": ["Rz"]}}]},
            "dt": 0.01}


def test_acceleration_limit_is_held_from_rest_to_rest() -> None:
    free = kdqp.plan(planar_sweep(None))
    peak = max(free.diagnostics.peak_joint_acceleration[0])
    req = planar_sweep(0.9 * peak)
    result = kdqp.plan(req)
    assert_follows(req, result, at_rest=True, spin_free=True)
    # it binds (a little below the limit: planned again with it lowered by the export's
    # excess, test_a_given_export_past_a_limit_is_planned_again_within_it)
    assert max(result.diagnostics.peak_acceleration_ratio[0]) > 0.94
    qd = np.asarray(result.robots[0].qd)
    assert np.abs(qd[-1]).max() <= 1e-5  # ends at rest (but for the closure feedback)


def test_acceleration_the_task_itself_needs_is_infeasible_naming_the_joint() -> None:
    req = planar_sweep(0.01)
    result = kdqp.plan(req)
    assert result.status == "infeasible"
    assert "binding: the acceleration limit of arm" in result.message


def test_jerk_limit_is_held() -> None:
    free = kdqp.plan(planar_sweep(None))
    peak = max(free.diagnostics.peak_joint_jerk[0])
    req = planar_sweep(None, jerk=0.7 * peak)
    result = kdqp.plan(req)
    assert_follows(req, result, at_rest=True, spin_free=True)
    assert max(result.diagnostics.peak_jerk_ratio[0]) > 0.99


def _interpolated_excess(req: dict, result: kdqp.PlanResult) -> float:
    """The oracle's largest excess of the export interpolated cubic and quintic."""
    points = export.to_joint_trajectory(result, 0)["points"]
    joints = req["robots"][0]["joints"]
    return max(max(oracle.interpolation_excess(points, joints, quintic=q).values())
               for q in (False, True))


def test_a_given_export_past_a_limit_is_planned_again_within_it() -> None:
    """At the given times, with the acceleration limit binding: the plan at the limits
    keeps them at its samples, but a controller's spline through them rings ~3 % past
    one; kdqp plans again with the limit lowered by the excess, and returns that plan:
    on the task, within the limits at its samples and when interpolated."""
    from kdqp.api import planner_of
    from kdqp.diagnostics import to_result

    free = kdqp.plan(planar_sweep(None))
    req = planar_sweep(0.95 * max(free.diagnostics.peak_joint_acceleration[0]))
    problem = kdqp.compile_request(req)
    at_limits = to_result(problem, planner_of(problem).run(
        start_configuration(problem.system, problem.q0)))
    assert at_limits.status == "ok" and timing.export_ratio(problem, at_limits) > 1.01
    assert _interpolated_excess(req, at_limits) > 0.01  # the oracle agrees
    result = kdqp.plan(req)
    assert result.message == ""
    assert_follows(req, result, at_rest=True, spin_free=True)
    assert _interpolated_excess(req, result) <= EXCESS
    assert set(result.diagnostics.export_excess.values()) == {0.0}
    assert max(result.diagnostics.peak_acceleration_ratio[0]) > 0.9  # still close to it


def test_a_given_export_the_task_keeps_past_a_limit_is_named() -> None:
    """Where lower limits cannot follow the task (the acceleration it needs is near the
    limit), the plan at the limits is returned, its message naming the export's excess."""
    free = kdqp.plan(planar_sweep(None))
    req = planar_sweep(0.86 * max(free.diagnostics.peak_joint_acceleration[0]))
    result = kdqp.plan(req)
    assert_follows(req, result, at_rest=True, spin_free=True)
    excess = _interpolated_excess(req, result)
    assert excess > 0.0
    assert f"passes one by {100.0 * excess:.3g} %" in result.message
    figures = result.diagnostics.export_excess
    assert max(figures.values()) == pytest.approx(excess, rel=1e-6)
    assert figures["acceleration"] == max(figures.values())  # it is the acceleration's
    # and the figures are those measured from the returned result itself
    problem = kdqp.compile_request(req)
    bare = result.model_copy(update={"diagnostics": result.diagnostics.model_copy(
        update={"export_excess": None})})
    assert timing.export_excess(problem, bare).acceleration == figures["acceleration"]


def test_braking_starts_early_enough_near_a_position_limit() -> None:
    """With an acceleration limit the viability bound brakes the joint before its position
    limit as early as needed; the position-limit gain alone brakes in the last steps."""
    free = kdqp.plan(planar_sweep(None)).arrays()
    q2 = free.robots[0].q[:, 1]
    upper = float(q2.min() + 0.6 * (q2.max() - q2.min()))
    late = kdqp.plan(planar_sweep(None, upper=upper)).arrays()
    assert late.status == "ok"
    assert np.abs(late.robots[0].qdd[:-1, 1]).max() > 2.0 * 10.0  # hard braking at the end
    req = planar_sweep(10.0, upper=upper)
    result = kdqp.plan(req)
    assert_follows(req, result, at_rest=True, spin_free=True)
    assert np.asarray(result.robots[0].q)[:, 1].max() <= upper + 1e-12


# -- the arc-length parameter of optimal timing ----------------------------------------------
def rest_path() -> timing.PathSamples:
    """A joint path at rest at both ends (q' = 0 there), like a clamped task's."""
    grid = np.linspace(0.0, 2.0, 41)
    u = grid / 2.0
    bump = u**2 * (3.0 - 2.0 * u)  # 0 → 1 with zero slope at both ends
    q = np.column_stack([bump, 0.5 * bump**2, np.sin(np.pi * u) ** 2])
    return timing.PathSamples(grid, q, None)  # type: ignore[arg-type]


def test_arc_length_is_the_joint_arc_near_rest_ends_and_s_inside() -> None:
    path = rest_path()
    arc = timing.ArcLength(path, np.array([0.0, 0.5, 1.0, 1.5, 2.0]))
    s = np.linspace(0.0, 2.0, 801)
    sigma = arc.value(s)
    assert sigma[0] == 0.0 and np.all(np.diff(sigma) > 0.0)
    assert np.allclose(arc.inverse(sigma), s, atol=1e-12)
    from scipy.interpolate import CubicSpline

    speed = np.linalg.norm(CubicSpline(path.grid, path.q, axis=0)(s, 1), axis=1)
    rate = arc.rate(s)
    assert np.allclose(rate[s <= 0.0], speed[s <= 0.0]) and rate[-1] == pytest.approx(speed[-1])
    inside = (s >= 0.5) & (s <= 1.5)
    assert np.ptp(rate[inside]) < 1e-12  # s itself, scaled, between the end intervals
    # σ' and σ'' are the derivatives of σ (central differences)
    h = s[1] - s[0]
    assert np.abs(np.gradient(sigma, h)[1:-1] - rate[1:-1]).max() < 1e-4
    assert np.abs(np.gradient(rate, h)[2:-2] - arc.rate_slope(s)[2:-2]).max() < 1e-2


def test_arc_timing_reads_s_through_sigma() -> None:
    """ṡ and s̈ of an ArcTiming are the derivatives of its s(t), and it starts and ends at
    the path's ends at rest."""
    from kdqp.interpolation import ArcTiming, PathTiming, SmoothTiming

    path = rest_path()
    arc = timing.ArcLength(path, np.array([0.0, 0.5, 1.0, 1.5, 2.0]))
    length = arc.knots[-1]
    grid = np.linspace(0.0, length, 21)
    speeds = np.sqrt(np.minimum(grid, length - grid) * 2.0)  # ±1 σ-units/s², rest ends
    law = ArcTiming(SmoothTiming(PathTiming(grid, speeds), 0.05), arc)
    t = np.linspace(0.0, law.duration, 4001)
    s, sd, sdd = law.at(t)
    assert s[0] == 0.0 and s[-1] == 2.0 and sd[0] == 0.0 and sd[-1] == 0.0
    step = t[1] - t[0]
    # (at the rest ends s − s_end ∝ |t − t_end|^{3/2}: differences are poor there)
    middle = (t > 0.1 * law.duration) & (t < 0.9 * law.duration)
    assert np.abs(np.gradient(s, step) - sd)[middle].max() < 1e-4
    assert np.abs(np.gradient(sd, step) - sdd)[middle].max() < 1e-2
    assert np.all(np.diff(s) >= 0.0)


@pytest.mark.parametrize("mode", ["optimal", "scaled"])
def test_retimed_plans_keep_the_tight_accuracy_promise(mode: str) -> None:
    """With sample_tolerance 1e-10 the smooth, retimed plan is on the task to 1e-9 at every
    sample (forward kinematics at its task_time), and its export keeps the limits."""
    req = limited_paper(mode, sample_tolerance=1e-10)
    result = kdqp.plan(req)
    assert result.status == "ok", result.message
    retimed = result.model_copy(update={"t": result.task_time})
    dist, ang = oracle.task_errors(copy.deepcopy(req), retimed)
    assert dist <= 1e-9 and ang <= 1e-9
    assert result.diagnostics.max_closure_error_m <= 1e-9
    joints = {r["name"]: r["joints"] for r in req["robots"]}
    for i, traj in enumerate(result.robots):
        points = export.to_joint_trajectory(result, i)["points"]
        excess = oracle.interpolation_excess(points, joints[traj.name], quintic=True)
        assert max(excess.values()) <= EXCESS, excess


def test_next_share_walks_down_the_shares_and_by_the_excess() -> None:
    shares = timing.LIMIT_SHARES
    assert timing.next_share(shares[0], "infeasible", 0.0) == shares[1]
    assert timing.next_share(shares[-1], "infeasible", 0.0) is None
    assert timing.next_share(shares[0], "ok", 1.0) is None  # within: keep it
    assert timing.next_share(shares[0], "solver_failed", 2.0) is None
    # a small excess: at least one step down the list; a large one: by the excess
    assert timing.next_share(shares[0], "ok", 1.001) == shares[1]
    assert timing.next_share(shares[0], "ok", 1.2) == pytest.approx(
        shares[0] * timing.RATIO_MARGIN / 1.2)
    assert timing.next_share(0.6, "ok", 1.5) is None  # never below MIN_SHARE


def test_the_predicted_export_is_the_plans_and_slowing_keeps_it(paper_modes) -> None:
    """``optimal`` predicts the export of its timing before planning it (the joint path
    splined on the samples of dt): here TOPP-RA's smoothed timing would pass the 2 rad/s²
    by about 4 % once splined; the prediction matches the export of the plan along that
    timing, and the uniformly slowed timing keeps the limits, so one plan suffices."""
    from kdqp.api import REFERENCE_WEIGHT, planner_of
    from kdqp.diagnostics import to_result
    from kdqp.interpolation import SlowedTiming
    from kdqp.objectives import PathReference

    req, optimal = paper_modes["optimal"]
    problem = kdqp.compile_request(req)
    q0 = start_configuration(problem.system, problem.q0)
    path = timing.path_of(problem, q0)
    law = timing.fitted_timing(problem, path, timing.LIMIT_SHARES[0])
    predicted = timing.predicted_excess(problem, path, law)
    assert predicted.acceleration > 0.01
    timed = timing.retime(problem, law, None)
    follow = PathReference(path.along(timed.timing), timed.problem.times,
                           np.concatenate(problem.weights), REFERENCE_WEIGHT)
    out = planner_of(timed.problem, [follow]).run(q0)
    actual = timing.export_ratio(timed.problem, to_result(timed.problem, out,
                                                          timed.task_time, timed.delay))
    assert actual - 1.0 == pytest.approx(predicted.acceleration, rel=0.05)
    slowed = timing.slowed_to_export(problem, path, law)
    assert isinstance(slowed, SlowedTiming) and slowed.factor < 1.0
    after = timing.predicted_excess(problem, path, slowed)
    assert max(after.velocity, after.acceleration, after.jerk) <= 0.0
    assert optimal.diagnostics.duration_s == pytest.approx(slowed.duration, abs=problem.dt)
    assert timing.slowed_to_export(problem, path, slowed) is slowed  # nothing left to slow
