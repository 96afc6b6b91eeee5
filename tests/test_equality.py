"""The step equality A x = b: its definition, the BCH term, and the C path against numpy.

Tests that take ``kernel_path`` run on numpy and on the C kernels (:mod:`kdqp.kernels`).
"""

from __future__ import annotations

import copy
import math
from typing import Any

import numpy as np
import pytest

import kdqp
from kdqp import kernels
from kdqp.api import planner_of
from kdqp.compile import compile_request
from kdqp.equality import (
    NUMPY_EQUALITY,
    NativeEquality,
    NumpyEquality,
    StepEquality,
    relative_poses,
    sample_error,
    second_order_term,
)
from kdqp.paper import paper_request
from kdqp.planner import Planner
from kdqp.robot import RobotGroup
from kdqp.se3 import bracket, exp6, inverse, log6, pose_error
from tests.conftest import planar_bar_request, single_roboturb_track, three_robot_request
from tests.test_kernels import kernel_path  # noqa: F401


def test_the_c_extension_is_built() -> None:
    """The package builds kdqp._kinematics (gcc is on every machine it targets); the
    numpy path is chosen explicitly (``kernel_path``, ``kernels="numpy"``)."""
    assert kernels.kinematics_extension("native") is not None


def unequal_robots_request() -> dict[str, Any]:
    """Two tracking robots with 7 and 6 joints (the padded C layout must hold both)."""
    req = single_roboturb_track()
    short = copy.deepcopy(req["robots"][0])
    short["name"] = "short"
    short["joints"] = short["joints"][:6]
    short["base"] = {"position": [0.0, 1.5, 0.0]}
    req["robots"].append(short)
    tool = copy.deepcopy(req["task"]["tools"][0])
    tool["robot"] = "short"
    req["task"]["tools"].append(tool)
    return req


def _prepare(request: dict[str, Any], seed: int) -> tuple[Planner, dict[str, Any]]:
    """A planner, and the arguments of one step's equality at a perturbed state."""
    planner = planner_of(compile_request(request))
    system = planner.system
    rng = np.random.default_rng(seed)
    q = rng.uniform(-0.5, 0.5, planner.n_joints)
    for i, r in enumerate(system.robots):  # stay inside prismatic ranges
        sl = planner.slices[i]
        q[sl] = np.clip(q[sl], r.lower + 1e-3, r.upper - 1e-3)
    free = system.initial_free() + 0.1 * rng.normal(size=system.n_free)
    tools, screws, _ = planner.group.kinematics(q)
    targets, poses, ends = planner.desired_tools(1, free)
    predicted = rng.normal(size=planner.n_vars)
    return planner, {"screws": screws, "tools": tools, "targets": targets, "h": 0.01,
                     "free": free, "poses": poses, "ends": ends, "predicted": predicted}


REQUESTS = {
    "paper": paper_request,
    "planar": lambda: planar_bar_request(False),
    "planar_free": lambda: planar_bar_request(True),
    "three": three_robot_request,
    "free_rz": lambda: single_roboturb_track(["Rz"]),
    "unequal": unequal_robots_request,
}


@pytest.mark.parametrize("name", sorted(REQUESTS))
@pytest.mark.parametrize("with_prediction", [False, True])
def test_native_equality_matches_numpy(name: str, with_prediction: bool) -> None:
    for seed in range(5):
        planner, args = _prepare(REQUESTS[name](), seed)
        if not with_prediction:
            args["predicted"] = None
        eq = StepEquality(planner.system, planner.group, kernels="native")
        eq_np = StepEquality(planner.system, planner.group, kernels="numpy")
        assert isinstance(eq._kernels, NativeEquality)
        assert isinstance(eq_np._kernels, NumpyEquality)
        a_c, b_c = eq(**args)
        a_np, b_np = eq_np(**args)
        assert a_c.shape == a_np.shape == (eq.lam * len(planner.system.circuits),
                                           planner.n_vars)
        assert np.abs(a_c - a_np).max() <= 1e-14
        assert np.abs(b_c - b_np).max() <= 1e-9 * max(1.0, np.abs(b_np).max())


@pytest.mark.usefixtures("kernel_path")
def test_equality_is_the_paper_circuit_law() -> None:
    """Without prediction: A's robot block is σ J_i, b = σ log(D A⁻¹)/h (eq. 14)."""
    path = kernels.default()
    planner, args = _prepare(paper_request(), 1)
    assert planner.equality.kernels == path
    args["predicted"] = None
    a, b = planner.equality(**args)
    for r, circ in enumerate(planner.system.circuits):
        rows = slice(6 * r, 6 * r + 6)
        sl = planner.slices[circ.robot]
        assert np.array_equal(a[rows, sl], circ.sign * args["screws"][circ.robot])
        others = np.delete(a[rows], np.r_[sl], axis=1)
        assert not others.any()
        eps = pose_error(args["targets"][circ.robot], args["tools"][circ.robot])
        assert np.allclose(b[rows], circ.sign * eps / args["h"], rtol=0, atol=1e-12)


@pytest.mark.usefixtures("kernel_path")
def test_prediction_removes_the_second_order_term() -> None:
    """With a prediction, b changes by exactly −σ/h · ½Σ[$Δ, $Δ] of the predicted step."""
    path = kernels.default()
    planner, args = _prepare(paper_request(), 2)
    assert planner.equality.kernels == path
    _, b_pred = planner.equality(**args)
    pred = args.pop("predicted")
    _, b_plain = planner.equality(**args, predicted=None)
    for r, circ in enumerate(planner.system.circuits):
        step = pred[planner.slices[circ.robot]] * args["h"]
        term = second_order_term(args["screws"][circ.robot], step)
        change = b_pred[6 * r: 6 * r + 6] - b_plain[6 * r: 6 * r + 6]
        assert np.allclose(change, -circ.sign * term / args["h"], rtol=0, atol=1e-12)


@pytest.mark.usefixtures("kernel_path")
def test_rotation_error_near_pi_falls_back_to_numpy() -> None:
    """The C log refuses cos θ ≤ −0.99; the numpy log then gives the right answer."""
    planner, args = _prepare(single_roboturb_track(), 0)
    assert planner.equality.kernels == kernels.default()
    turn = np.eye(4)
    turn[:3, :3] = exp6(np.array([0.0, 0.0, 3.1, 0.0, 0.0, 0.0]))[:3, :3]
    targets = np.asarray(args["targets"]).copy()
    targets[0] = turn @ args["tools"][0]  # D A⁻¹ = a 3.1 rad turn about z
    args["targets"] = targets
    args["predicted"] = None
    a, b = planner.equality(**args)
    expected = np.array([0.0, 0.0, 3.1, 0.0, 0.0, 0.0])
    assert np.allclose(log6(targets[0] @ inverse(args["tools"][0])), expected, atol=1e-12)
    assert np.allclose(b * args["h"], expected, rtol=0, atol=1e-9)
    assert np.isfinite(a).all()


def test_free_chain_bch_term_enters_b() -> None:
    """A free chain adds ½[F, ε_raw] (σ/h) to b, F its predicted motion over the step."""
    planner, args = _prepare(single_roboturb_track(["Rz"]), 4)
    eq: StepEquality = planner.equality
    a, b = eq(**args)
    sysm = planner.system
    circ = sysm.circuits[0]
    # A holds s·C_e; the free motion over the step is F = −σ h s C_e θ̇_pred.
    start = planner.n_joints
    motion = -(circ.sign * args["h"]) * (a[:, start:] @ args["predicted"][start:])
    raw = log6(relative_poses(np.asarray(args["targets"]), np.asarray(args["tools"]))[0])
    step = args["predicted"][: planner.n_joints] * args["h"]
    eps = raw - second_order_term(args["screws"][0], step) + 0.5 * bracket(motion, raw)
    assert np.allclose(b, circ.sign * eps / args["h"], rtol=0, atol=1e-9)


def test_second_order_term_is_the_bch_remainder() -> None:
    """Σ$Δ + the term matches log(Π exp($_i Δ_i)) to third order."""
    rng = np.random.default_rng(3)
    screws = rng.normal(size=(6, 7))
    delta = 1e-2 * rng.normal(size=7)
    product = np.eye(4)
    for j in range(7):
        product = product @ exp6(screws[:, j] * delta[j])
    exact = log6(product)
    linear = screws @ delta
    term = second_order_term(screws, delta)
    assert np.abs(exact - linear - term).max() < 0.05 * np.abs(exact - linear).max()
    manual = 0.5 * sum(bracket(screws[:, i] * delta[i], screws[:, j] * delta[j])
                       for i in range(7) for j in range(i + 1, 7))
    assert np.allclose(term, manual)


def test_second_order_term_batches_over_chains() -> None:
    rng = np.random.default_rng(5)
    screws = rng.normal(size=(3, 6, 5))
    delta = rng.normal(size=(3, 5))
    batched = second_order_term(screws, delta)
    for r in range(3):
        assert np.allclose(batched[r], second_order_term(screws[r], delta[r]))


def _random_poses(rng: np.random.Generator, count: int) -> np.ndarray:
    return np.stack([exp6(rng.normal(size=6)) for _ in range(count)])


def test_sample_error_is_position_or_rotation_gap() -> None:
    rng = np.random.default_rng(7)
    actual = _random_poses(rng, 3)
    desired = actual.copy()
    desired[1, 1, 3] += 2e-3  # 2 mm along y on the second robot
    assert math.isclose(sample_error(actual, desired), 2e-3, rel_tol=1e-9)
    desired[2] = desired[2] @ exp6(np.array([0.0, 0.0, 1e-2, 0.0, 0.0, 0.0]))
    # ‖R_d − R_a‖_F/√2 = ‖Rz(θ) − I‖_F/√2 = 2 sin(θ/2) for a turn θ = 0.01 rad
    assert math.isclose(sample_error(actual, desired), 2 * math.sin(5e-3), rel_tol=1e-9)
    assert sample_error(actual, actual) == 0.0


@pytest.mark.parametrize("seed", range(4))
def test_sample_error_native_matches_numpy(seed: int) -> None:
    rng = np.random.default_rng(seed)
    actual = _random_poses(rng, 1 + seed)
    desired = _random_poses(rng, 1 + seed)
    numpy_value = sample_error(actual, desired, kernels="numpy")
    assert numpy_value == NUMPY_EQUALITY.pose_gap(actual, desired) > 0.0
    assert math.isclose(sample_error(actual, desired, kernels="native"), numpy_value,
                        rel_tol=1e-12)


@pytest.mark.usefixtures("kernel_path")
def test_sample_error_of_nan_is_nan() -> None:
    path = kernels.default()
    actual = np.stack([np.eye(4)] * 2)
    desired = actual.copy()
    desired[1, 0, 3] = np.nan
    assert math.isnan(sample_error(actual, desired))
    assert math.isnan(sample_error(actual, desired, kernels=path))


@pytest.mark.usefixtures("kernel_path")
def test_equality_uses_the_screws_it_is_given() -> None:
    """No "last kinematics call" state: A's robot blocks are the screws passed in, also
    after the group has evaluated another configuration, and b's second-order term is
    computed from them (both paths agree with numpy on the same inputs)."""
    path = kernels.default()
    planner, args = _prepare(unequal_robots_request(), 3)
    eq = planner.equality
    assert eq.kernels == path
    other = args["screws"]
    planner.group.kinematics(np.zeros(planner.n_joints))  # another state in between
    rng = np.random.default_rng(4)
    args["screws"] = [s + 0.01 * rng.normal(size=s.shape) for s in other]
    a, b = eq(**args)
    a_np, b_np = StepEquality(planner.system, planner.group, kernels="numpy")(**args)
    for r, circ in enumerate(planner.system.circuits):
        block = a[6 * r: 6 * r + 6, planner.slices[circ.robot]]
        assert np.array_equal(block, circ.sign * args["screws"][circ.robot])
    assert np.abs(a - a_np).max() == 0.0
    assert np.abs(b - b_np).max() <= 1e-9 * max(1.0, np.abs(b_np).max())
    # the second-order term follows the screws given: other screws, other b
    args["screws"] = other
    _, b_other = eq(**args)
    assert np.abs(b_other - b).max() > 1e-6


def test_explicit_kernels_and_the_groups_choice() -> None:
    """StepEquality takes its group's choice unless given one."""
    parsed = kdqp.parse_request(paper_request())
    system = compile_request(parsed).system
    for choice in ("numpy", "native"):
        group = RobotGroup(system.robots, kernels=choice)
        assert StepEquality(system, group).kernels == choice
        other = "native" if choice == "numpy" else "numpy"
        assert StepEquality(system, group, kernels=other).kernels == other
