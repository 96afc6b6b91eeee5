"""Unit tests of :mod:`kdqp.constraints.limits`: speed limits and position limits over a step."""

from __future__ import annotations

import importlib

import numpy as np
import pytest

from kdqp.compile import robot_from_spec
from kdqp.constraints import PositionLimit, VelocityLimit
from kdqp.models.roboturb import roboturb
from kdqp.objectives import SpeedNorm
from kdqp.qp.problem import build_qp
from kdqp.robot import Joint, JointType, Robot
from kdqp.terms import Constraint, StepContext
from tests.conftest import step_context

solve_mod = importlib.import_module("kdqp.qp.solve")


def make_context(robots: list[Robot], q: np.ndarray, dt: float = 0.01,
                 extra: int = 0) -> StepContext:
    return step_context(robots, q, dt, extra)


def mixed_robot() -> Robot:
    return Robot("m", [
        Joint(JointType.REVOLUTE, (0, 0, 1), lower=-1.0, upper=2.0, max_velocity=1.5),
        Joint(JointType.PRISMATIC, (1, 0, 0), lower=-0.2, upper=0.3),  # no speed limit
        Joint(JointType.REVOLUTE, (0, 1, 0), max_velocity=0.7),  # no position limits
        Joint(JointType.HELICAL, (1, 0, 0), pitch=0.01, lower=0.0, upper=np.inf),
    ])


def test_constraint_base_defaults_to_nothing():
    ctx = make_context([mixed_robot()], np.zeros(4))
    assert Constraint().bounds(ctx) is None
    assert Constraint().inequalities(ctx) is None
    assert Constraint().labels(ctx) is None


def test_velocity_limit_bounds():
    robots = [mixed_robot(), robot_from_spec(roboturb("r"), "robots[1]")]
    ctx = make_context(robots, np.zeros(11), extra=2)
    lb, ub = VelocityLimit().bounds(ctx)
    expected = np.array([1.5, np.inf, 0.7, np.inf, 0.5, 2, 2, 2, 2, 2, 2, np.inf, np.inf])
    np.testing.assert_array_equal(ub, expected)
    np.testing.assert_array_equal(lb, -expected)


def test_velocity_limit_follows_the_context():
    limit = VelocityLimit()
    a = make_context([mixed_robot()], np.zeros(4))
    b = make_context([robot_from_spec(roboturb("r"), "robots[0]")], np.zeros(7), extra=1)
    limit.bounds(a)
    lb, ub = limit.bounds(b)
    np.testing.assert_array_equal(ub, [0.5, 2, 2, 2, 2, 2, 2, np.inf])
    np.testing.assert_array_equal(lb, -ub)
    lb, ub = limit.bounds(a)
    np.testing.assert_array_equal(ub, [1.5, np.inf, 0.7, np.inf])
    np.testing.assert_array_equal(lb, -ub)


@pytest.mark.parametrize("gain", [1.0, 0.95, 0.3])
@pytest.mark.parametrize("dt", [0.01, 0.2])
def test_position_limit_keeps_the_next_step_within_limits(gain, dt):
    rng = np.random.default_rng(0)
    robot = mixed_robot()
    lower, upper = robot.lower, robot.upper
    limit = PositionLimit(gain)
    for _ in range(20):
        q = np.array([rng.uniform(-1, 2), rng.uniform(-0.2, 0.3), rng.normal(), rng.uniform(0, 5)])
        lb, ub = limit.bounds(make_context([robot], q, dt, extra=1))
        assert lb.shape == ub.shape == (5,)
        assert np.all(lb <= 0.0) and np.all(ub >= 0.0)
        for qd in (lb[:4], ub[:4], rng.uniform(np.maximum(lb[:4], -9), np.minimum(ub[:4], 9))):
            nxt = q + dt * qd
            assert np.all(nxt >= lower - 1e-12) and np.all(nxt <= upper + 1e-12)
        # The step closes exactly ``gain`` of the margin to a finite limit.
        fin_u, fin_l = np.isfinite(upper), np.isfinite(lower)
        np.testing.assert_allclose((q + dt * ub[:4])[fin_u], (q + gain * (upper - q))[fin_u],
                                   atol=1e-12)
        np.testing.assert_allclose((q + dt * lb[:4])[fin_l], (q + gain * (lower - q))[fin_l],
                                   atol=1e-12)
        # Unlimited sides and extra variables stay unbounded.
        assert ub[2] == np.inf and lb[2] == -np.inf and ub[3] == np.inf
        assert lb[4] == -np.inf and ub[4] == np.inf


def test_position_limit_outside_the_range_never_pushes_further():
    robot = mixed_robot()
    q = np.array([2.5, -0.4, 0.0, -0.1])  # joint 0 above, joints 1 and 3 below their range
    lb, ub = PositionLimit(0.9).bounds(make_context([robot], q, 0.01))
    assert ub[0] == 0.0 and lb[0] < 0.0  # may come back, may not go further
    assert lb[1] == 0.0 and ub[1] > 0.0
    assert lb[3] == 0.0 and ub[3] == np.inf


@pytest.mark.parametrize("gain", [0.0, -0.1, 1.5])
def test_position_limit_gain_must_lie_in_0_1(gain):
    with pytest.raises(ValueError):
        PositionLimit(gain)


def test_limits_in_a_qp_step():
    # A task pulling joints toward their limits: the QP keeps speeds and next positions in.
    robot = robot_from_spec(roboturb("r"), "robots[0]")
    rng = np.random.default_rng(1)
    q = np.array([0.999, 3.14, -3.14, 0.0, 0.5, -0.5, 0.2])
    dt = 0.01
    ctx = make_context([robot], q, dt)
    a = rng.normal(size=(3, 7))
    b = a @ np.array([0.09, 0.14, -0.14, 1.9, -1.9, 1.9, -1.9])  # reachable within the limits
    qp = build_qp(ctx, [SpeedNorm(np.ones(7))], [VelocityLimit(), PositionLimit(0.95)], a, b)
    x = solve_mod.solve(qp, "daqp").x
    assert np.abs(a @ x - b).max() <= 1e-9
    assert np.all(np.abs(x) <= robot.max_velocity + 1e-9)
    nxt = q + dt * x
    assert np.all(nxt <= robot.upper + 1e-12) and np.all(nxt >= robot.lower - 1e-12)
    # Without the limits the minimum-norm step would break them.
    free = np.linalg.pinv(a) @ b
    q_free = q + dt * free
    assert (np.any(q_free > robot.upper) or np.any(q_free < robot.lower)
            or np.any(np.abs(free) > robot.max_velocity))
