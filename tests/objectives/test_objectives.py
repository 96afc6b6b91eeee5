"""Unit tests of :mod:`kdqp.objectives`: speed norm, centering and manipulability terms."""

from __future__ import annotations

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from kdqp.compile import robot_from_spec
from kdqp.models.roboturb import roboturb
from kdqp.objectives import (
    JointCentering,
    Manipulability,
    SlackPenalty,
    SpeedNorm,
    manipulability,
    manipulability_gradient,
)
from kdqp.robot import Joint, JointType, Robot
from kdqp.schemas import Pose
from kdqp.terms import StepContext
from tests.conftest import add_cost, step_context


def random_robot(rng: np.random.Generator, n: int = 7) -> Robot:
    kinds = [JointType.REVOLUTE, JointType.PRISMATIC, JointType.HELICAL, JointType.REVOLUTE]
    joints = [Joint(kinds[i % 4], tuple(rng.normal(size=3)), tuple(rng.normal(size=3) * 0.5),
                    0.05 if kinds[i % 4] is JointType.HELICAL else 0.0,
                    lower=-1.0 - i, upper=2.0 + 0.5 * i)
              for i in range(n)]
    base = np.eye(4)
    base[:3, :3] = Rotation.from_rotvec(rng.normal(size=3)).as_matrix()
    base[:3, 3] = rng.normal(size=3)
    return Robot("rand", joints, np.eye(4), base)


def roboturb_robot(name: str = "a", base: Pose | None = None) -> Robot:
    return robot_from_spec(roboturb(name, base), "robots[0]")


def make_context(robots: list[Robot], q: np.ndarray, extra: int = 0) -> StepContext:
    return step_context(robots, q, 0.01, extra)


def fd_gradient(f, q: np.ndarray, h: float = 1e-6) -> np.ndarray:
    out = np.zeros(q.size)
    for i in range(q.size):
        dq = np.zeros(q.size)
        dq[i] = h
        out[i] = (f(q + dq) - f(q - dq)) / (2 * h)
    return out


# -- manipulability ------------------------------------------------------------------------
def test_manipulability_is_yoshikawa():
    rng = np.random.default_rng(0)
    j = rng.normal(size=(6, 7))
    assert manipulability(j) == pytest.approx(np.sqrt(np.linalg.det(j @ j.T)), rel=1e-12)
    # Product of singular values.
    assert manipulability(j) == pytest.approx(np.prod(np.linalg.svd(j)[1]), rel=1e-10)
    # Rank deficient: zero, never NaN.
    j[5] = j[4]
    assert manipulability(j) == pytest.approx(0.0, abs=1e-10)


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_manipulability_gradient_random_robot(seed):
    rng = np.random.default_rng(seed)
    robot = random_robot(rng)
    q = rng.uniform(-1.5, 1.5, robot.dof)
    grad = manipulability_gradient(robot, robot.screws_in_world(q))
    fd = fd_gradient(lambda x: manipulability(robot.screws_in_world(x)), q)
    np.testing.assert_allclose(grad, fd, atol=1e-7 * max(1.0, np.abs(fd).max()))
    assert np.abs(fd).max() > 1e-4  # not a trivially flat configuration


def test_manipulability_gradient_roboturb():
    rng = np.random.default_rng(3)
    robot = roboturb_robot(base=Pose(position=[0.35, -0.3, 0.0], quat_xyzw=[0, 0, 0.1, 0.995]))
    for _ in range(3):
        q = rng.uniform(-1.0, 1.0, 7)
        grad = manipulability_gradient(robot, robot.screws_in_world(q))
        fd = fd_gradient(lambda x, r=robot: manipulability(r.screws_in_world(x)), q)
        np.testing.assert_allclose(grad, fd, atol=1e-9)
        assert np.abs(fd).max() > 1e-4


def test_manipulability_objective_descends_minus_gradient():
    rng = np.random.default_rng(4)
    robots = [roboturb_robot("a"), random_robot(rng, 3), random_robot(rng, 7)]
    q = rng.uniform(-1, 1, 17)
    ctx = make_context(robots, q, extra=2)
    p, c = np.zeros((19, 19)), np.ones(19)
    add_cost(Manipulability(0.5), ctx, p, c)
    np.testing.assert_array_equal(p, 0.0)
    expected = np.ones(19)
    expected[0:7] -= 0.5 * manipulability_gradient(robots[0], ctx.screws[0])
    expected[10:17] -= 0.5 * manipulability_gradient(robots[2], ctx.screws[2])
    np.testing.assert_allclose(c, expected, atol=1e-15)  # the 3-DOF robot is skipped
    assert np.all(c[7:10] == 1.0) and np.all(c[17:] == 1.0)


# -- joint centering -----------------------------------------------------------------------
def test_joint_centering_is_gradient_of_h():
    rng = np.random.default_rng(5)
    joints = [Joint(JointType.REVOLUTE, (0, 0, 1), lower=-1.0, upper=3.0),
              Joint(JointType.PRISMATIC, (1, 0, 0)),  # no limits: skipped
              Joint(JointType.REVOLUTE, (0, 1, 0), lower=-0.5, upper=0.5),
              Joint(JointType.REVOLUTE, (1, 0, 0), lower=0.0, upper=np.inf)]  # one-sided
    robots = [Robot("a", joints), roboturb_robot("b")]
    q = rng.uniform(-1, 1, 11)
    ctx = make_context(robots, q, extra=1)
    lower = np.concatenate([r.lower for r in robots])
    upper = np.concatenate([r.upper for r in robots])
    finite = np.isfinite(lower) & np.isfinite(upper)
    m = (lower[finite] + upper[finite]) / 2
    r = (upper[finite] - lower[finite]) / 2

    def h(x):  # ½ Σ ((q − m)/r)² over joints with two finite limits
        return 0.5 * np.sum(((x[finite] - m) / r) ** 2)

    p, c = np.zeros((12, 12)), np.zeros(12)
    add_cost(JointCentering(2.0), ctx, p, c)
    np.testing.assert_allclose(c[:11], 2.0 * fd_gradient(h, q), atol=1e-8)
    assert c[1] == 0.0 and c[3] == 0.0 and c[11] == 0.0
    np.testing.assert_array_equal(p, 0.0)
    # At the middle of every range the term vanishes.
    mid = np.full(11, 0.3)
    mid[finite] = m
    c = np.zeros(12)
    add_cost(JointCentering(2.0), make_context(robots, mid, 1), p, c)
    np.testing.assert_allclose(c, 0.0, atol=1e-15)


# -- speed norm and slack ------------------------------------------------------------------
def test_speed_norm_and_slack_penalty():
    ctx = make_context([roboturb_robot()], np.zeros(7), extra=3)
    p, c = np.eye(10), np.zeros(10)
    add_cost(SpeedNorm(np.arange(1.0, 8.0)), ctx, p, c)
    add_cost(SlackPenalty(1e6, 3, 7), ctx, p, c)
    np.testing.assert_array_equal(np.diag(p), [2, 3, 4, 5, 6, 7, 8, 1e6 + 1, 1e6 + 1, 1e6 + 1])
    np.testing.assert_array_equal(p - np.diag(np.diag(p)), 0.0)
    np.testing.assert_array_equal(c, 0.0)
    p = np.zeros((10, 10))
    add_cost(SpeedNorm([5.0, 6.0], offset=4), ctx, p, c)
    np.testing.assert_array_equal(np.diag(p), [0, 0, 0, 0, 5, 6, 0, 0, 0, 0])
