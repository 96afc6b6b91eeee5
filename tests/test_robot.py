"""Unit tests of :mod:`kdqp.robot`: forward kinematics, current screws, their derivatives.

References: forward kinematics as a product of ``scipy.linalg.expm`` of twist matrices
built here from ``(s, s_o, h)``; finite differences of that forward kinematics; the
paper's Table 1 evaluated by hand.
"""

from __future__ import annotations

import math

import numpy as np
import pytest
import scipy.linalg
from scipy.spatial.transform import Rotation

from kdqp import kernels
from kdqp.compile import robot_from_spec
from kdqp.models.roboturb import roboturb
from kdqp.robot import Joint, JointType, Robot
from kdqp.schemas import Pose
from tests.test_kernels import kernel_path  # noqa: F401

A1, A2, A3, D4 = 0.150, 0.300, 0.300, 0.089


# -- independent helpers -------------------------------------------------------------------
def hat6(xi: np.ndarray) -> np.ndarray:
    w, v = xi[:3], xi[3:]
    m = np.zeros((4, 4))
    m[:3, :3] = [[0.0, -w[2], w[1]], [w[2], 0.0, -w[0]], [-w[1], w[0], 0.0]]
    m[:3, 3] = v
    return m


def joint_screw(j: Joint) -> np.ndarray:
    s = np.asarray(j.axis, float) / np.linalg.norm(j.axis)
    if j.type is JointType.PRISMATIC:
        return np.concatenate([np.zeros(3), s])
    h = j.pitch if j.type is JointType.HELICAL else 0.0
    return np.concatenate([s, np.cross(np.asarray(j.point, float), s) + h * s])


def fk_reference(robot: Robot, q: np.ndarray, upto: int | None = None) -> np.ndarray:
    """base · Π expm(hat(S_i) q_i) · tool, with S_i in the base frame (eq. 17)."""
    t = robot.base_in_world.copy()
    n = robot.dof if upto is None else upto
    for j, qj in zip(robot.joints[:n], q[:n], strict=True):
        t = t @ scipy.linalg.expm(hat6(joint_screw(j) * qj))
    return t


def spatial_twist(t_dot: np.ndarray, t: np.ndarray) -> np.ndarray:
    """World twist [ω; v_O] from a pose and its time derivative."""
    r, p = t[:3, :3], t[:3, 3]
    wk = t_dot[:3, :3] @ r.T
    w = np.array([wk[2, 1] - wk[1, 2], wk[0, 2] - wk[2, 0], wk[1, 0] - wk[0, 1]]) / 2
    return np.concatenate([w, t_dot[:3, 3] - np.cross(w, p)])


def random_pose(rng: np.random.Generator, scale: float = 1.0) -> np.ndarray:
    t = np.eye(4)
    t[:3, :3] = Rotation.from_rotvec(rng.normal(size=3)).as_matrix()
    t[:3, 3] = scale * rng.normal(size=3)
    return t


def random_robot(rng: np.random.Generator, n: int = 7) -> Robot:
    kinds = [JointType.REVOLUTE, JointType.PRISMATIC, JointType.HELICAL]
    types = [kinds[i % 3] for i in range(n)]  # every kind present
    rng.shuffle(types)
    joints = []
    for kind in types:
        axis = rng.normal(size=3)
        joints.append(Joint(kind, tuple(axis * rng.uniform(0.5, 2.0)),  # non-unit axes too
                            tuple(rng.normal(size=3) * 0.5),
                            float(rng.uniform(-0.1, 0.1)) if kind is JointType.HELICAL else 0.0))
    return Robot("random", joints, random_pose(rng, 0.3), random_pose(rng))


def paper_robot(base: Pose | None = None) -> Robot:
    return robot_from_spec(roboturb("r", base), "robots[0]")


SEEDS = [0, 1, 2, 3, 4]


# -- forward kinematics --------------------------------------------------------------------
@pytest.mark.parametrize("seed", SEEDS)
def test_fk_matches_product_of_exponentials(seed):
    rng = np.random.default_rng(seed)
    robot = random_robot(rng)
    for _ in range(5):
        q = rng.uniform(-3, 3, robot.dof)
        t_ref = fk_reference(robot, q) @ robot.tool_in_base
        np.testing.assert_allclose(robot.tool_in_world(q), t_ref, atol=1e-12)
    np.testing.assert_allclose(robot.tool_in_world(np.zeros(robot.dof)),
                               robot.base_in_world @ robot.tool_in_base, atol=1e-15)


@pytest.mark.parametrize("seed", SEEDS)
def test_screws_are_finite_differences_of_fk(seed):
    rng = np.random.default_rng(100 + seed)
    robot = random_robot(rng)
    q = rng.uniform(-3, 3, robot.dof)
    tool, screws = robot.kinematics(q)
    h = 1e-6
    for j in range(robot.dof):
        dq = np.zeros(robot.dof)
        dq[j] = h
        t_dot = (fk_reference(robot, q + dq) - fk_reference(robot, q - dq)) @ robot.tool_in_base
        np.testing.assert_allclose(screws[:, j], spatial_twist(t_dot / (2 * h), tool), atol=1e-8,
                                   err_msg=f"joint {j} ({robot.joints[j].type})")
    np.testing.assert_array_equal(robot.screws_in_world(q), screws)


@pytest.mark.parametrize("seed", SEEDS)
def test_screws_are_unit_screws_of_the_right_kind(seed):
    rng = np.random.default_rng(200 + seed)
    robot = random_robot(rng)
    screws = robot.screws_in_world(rng.uniform(-3, 3, robot.dof))
    for j, joint in enumerate(robot.joints):
        w, v = screws[:3, j], screws[3:, j]
        if joint.type is JointType.PRISMATIC:
            np.testing.assert_allclose(w, 0.0, atol=1e-15)
            assert np.linalg.norm(v) == pytest.approx(1.0, abs=1e-12)
        else:
            assert np.linalg.norm(w) == pytest.approx(1.0, abs=1e-12)
            # The pitch ω·v is invariant under rigid motions.
            assert w @ v == pytest.approx(joint.pitch if joint.type is JointType.HELICAL else 0.0,
                                          abs=1e-12)


@pytest.mark.parametrize("seed", SEEDS)
def test_tool_twist_is_derivative_along_joint_speeds(seed):
    rng = np.random.default_rng(300 + seed)
    robot = random_robot(rng)
    q, qd = rng.uniform(-2, 2, robot.dof), rng.normal(size=robot.dof)
    h = 1e-6
    t_dot = (robot.tool_in_world(q + h * qd) - robot.tool_in_world(q - h * qd)) / (2 * h)
    np.testing.assert_allclose(robot.twist_in_world(q, qd),
                               spatial_twist(t_dot, robot.tool_in_world(q)), atol=1e-8)


def test_screws_at_zero_are_base_screws_carried_to_world():
    rng = np.random.default_rng(9)
    robot = random_robot(rng)
    base = robot.base_in_world
    for j, joint in enumerate(robot.joints):
        # A world screw's line: axis R s through base·s_o (prismatic: direction R s).
        s = base[:3, :3] @ (np.asarray(joint.axis) / np.linalg.norm(joint.axis))
        col = robot.screws_at_zero[:, j]
        if joint.type is JointType.PRISMATIC:
            np.testing.assert_allclose(col, np.concatenate([np.zeros(3), s]), atol=1e-14)
        else:
            point = base[:3, :3] @ np.asarray(joint.point) + base[:3, 3]
            np.testing.assert_allclose(col, np.concatenate([s, np.cross(point, s)
                                                            + joint.pitch * s]), atol=1e-14)
    np.testing.assert_allclose(robot.screws_in_world(np.zeros(robot.dof)), robot.screws_at_zero,
                               atol=1e-15)


def test_joint_displacements_and_bodies():
    rng = np.random.default_rng(11)
    robot = random_robot(rng)
    q = rng.uniform(-3, 3, robot.dof)
    disp = robot.joint_displacements(q)
    for j in range(robot.dof):
        np.testing.assert_allclose(disp[j], scipy.linalg.expm(hat6(robot.screws_at_zero[:, j]
                                                                   * q[j])), atol=1e-12)
    tool, screws, bodies = robot.kinematics_with_bodies(q)
    assert bodies.shape == (robot.dof + 1, 4, 4)
    np.testing.assert_array_equal(bodies[0], np.eye(4))
    np.testing.assert_allclose(bodies[-1] @ robot.tool_at_zero_in_world, tool, atol=1e-13)
    # A frame on body k (moved by joints 0..k-1) is where FK of the first k joints puts it.
    frame_base = random_pose(rng)  # in the base frame at q = 0
    for k in range(robot.dof + 1):
        ref = fk_reference(robot, q, upto=k) @ frame_base
        np.testing.assert_allclose(bodies[k] @ robot.base_in_world @ frame_base, ref, atol=1e-12)
    # Joint j's screw is its reference screw moved by the body carrying it.
    from kdqp.se3 import adjoint

    for j in range(robot.dof):
        np.testing.assert_allclose(screws[:, j], adjoint(bodies[j]) @ robot.screws_at_zero[:, j],
                                   atol=1e-12)


@pytest.mark.parametrize("seed", SEEDS)
def test_screw_derivatives_match_finite_differences(seed):
    rng = np.random.default_rng(400 + seed)
    robot = random_robot(rng)
    q = rng.uniform(-3, 3, robot.dof)
    deriv = robot.screw_derivatives(robot.screws_in_world(q))
    assert deriv.shape == (robot.dof, 6, robot.dof)
    h = 1e-6
    for i in range(robot.dof):
        dq = np.zeros(robot.dof)
        dq[i] = h
        fd = (robot.screws_in_world(q + dq) - robot.screws_in_world(q - dq)) / (2 * h)
        np.testing.assert_allclose(deriv[i], fd, atol=1e-8, err_msg=f"d/dq_{i}")
    # Joints at or before i do not move with q_i.
    for i in range(robot.dof):
        np.testing.assert_array_equal(deriv[i][:, : i + 1], 0.0)


def test_limits_and_speeds_are_collected():
    joints = [Joint(JointType.REVOLUTE, (0, 0, 1), lower=-1.0, upper=2.0, max_velocity=3.0),
              Joint(JointType.PRISMATIC, (1, 0, 0))]
    robot = Robot("r", joints)
    assert robot.dof == 2
    np.testing.assert_array_equal(robot.lower, [-1.0, -np.inf])
    np.testing.assert_array_equal(robot.upper, [2.0, np.inf])
    np.testing.assert_array_equal(robot.max_velocity, [3.0, np.inf])


# -- the Roboturb of the paper ---------------------------------------------------------------
# Table 1 of the paper, and the screws [s; s_o × s] worked out by hand:
#   (a1,0,0) × (0,0,1) = (0, −a1, 0);  (a1+a2,0,0) × (0,0,1) = (0, −(a1+a2), 0);
#   (a1+a2,0,−d4) × (1,0,0) = (0, −d4, 0);  (a1+a2+a3,0,−d4) × (0,0,1) = (0, −(a1+a2+a3), 0);
#   (a1+a2+a3,0,−d4) × (1,0,0) = (0, −d4, 0). Joint 1 is the prismatic rail: [0; s].
TABLE1 = [
    ((0, -1, 0), (0, 0, 0)),
    ((0, -1, 0), (0, 0, 0)),
    ((0, 0, 1), (A1, 0, 0)),
    ((0, 0, 1), (A1 + A2, 0, 0)),
    ((1, 0, 0), (A1 + A2, 0, -D4)),
    ((0, 0, 1), (A1 + A2 + A3, 0, -D4)),
    ((1, 0, 0), (A1 + A2 + A3, 0, -D4)),
]
TABLE1_SCREWS = np.array([
    [0, 0, 0, 0, -1, 0],
    [0, -1, 0, 0, 0, 0],
    [0, 0, 1, 0, -A1, 0],
    [0, 0, 1, 0, -(A1 + A2), 0],
    [1, 0, 0, 0, -D4, 0],
    [0, 0, 1, 0, -(A1 + A2 + A3), 0],
    [1, 0, 0, 0, -D4, 0],
]).T


def test_roboturb_is_table_1():
    robot = paper_robot()
    assert robot.dof == 7
    types = [j.type for j in robot.joints]
    assert types == [JointType.PRISMATIC] + [JointType.REVOLUTE] * 6
    for j, (joint, (s, s_o)) in enumerate(zip(robot.joints, TABLE1, strict=True)):
        np.testing.assert_allclose(joint.axis, s, err_msg=f"joint {j + 1} axis")
        if joint.type is JointType.REVOLUTE:
            np.testing.assert_allclose(joint.point, s_o, atol=1e-15, err_msg=f"joint {j + 1}")
    np.testing.assert_allclose(robot.screws_in_world(np.zeros(7)), TABLE1_SCREWS, atol=1e-15)
    # Tool where the last two axes meet, base orientation, in metres.
    np.testing.assert_allclose(robot.tool_in_world(np.zeros(7)),
                               [[1, 0, 0, 0.75], [0, 1, 0, 0], [0, 0, 1, -0.089], [0, 0, 0, 1]],
                               atol=1e-15)


def test_roboturb_with_a_base_pose():
    base = Pose(position=[1.65, -0.3, 0.0], quat_xyzw=[0.0, 0.0, 1.0, 0.0])  # π about z
    robot = paper_robot(base)
    # π about z maps (x, y, z) → (−x, −y, z); a screw [s; s_o×s] with s_o moved to
    # b + R s_o becomes [R s; (b + R s_o) × R s].
    b = np.array([1.65, -0.3, 0.0])
    r = np.diag([-1.0, -1.0, 1.0])
    for j, (s, s_o) in enumerate(TABLE1):
        s_w = r @ np.asarray(s, float)
        if j == 0:
            expected = np.concatenate([np.zeros(3), s_w])
        else:
            expected = np.concatenate([s_w, np.cross(b + r @ np.asarray(s_o, float), s_w)])
        np.testing.assert_allclose(robot.screws_at_zero[:, j], expected, atol=1e-15)
    np.testing.assert_allclose(robot.tool_in_world(np.zeros(7))[:3, 3], [1.65 - 0.75, -0.3, -0.089],
                               atol=1e-15)


def test_roboturb_single_joint_motions_by_hand():
    robot = paper_robot()
    tool0 = np.array([0.75, 0.0, -0.089])
    # The rail slides the tool along −y by q1 metres.
    q = np.zeros(7)
    q[0] = 0.2
    np.testing.assert_allclose(robot.tool_in_world(q)[:3, 3], tool0 + np.array([0, -0.2, 0]),
                               atol=1e-15)
    # Joint 2, +π/2 about −y through the origin: (x, 0, z) → (−z, 0, x).
    q = np.zeros(7)
    q[1] = math.pi / 2
    np.testing.assert_allclose(robot.tool_in_world(q)[:3, 3], [0.089, 0, 0.75], atol=1e-15)
    # Joint 3, +π/2 about z through (a1, 0, 0): (0.6, 0) from the axis turns to (0, 0.6).
    q = np.zeros(7)
    q[2] = math.pi / 2
    np.testing.assert_allclose(robot.tool_in_world(q)[:3, 3], [A1, 0.6, -0.089], atol=1e-15)
    # Joint 7 turns the tool about its own x axis: position stays, orientation turns.
    q = np.zeros(7)
    q[6] = 0.4
    t = robot.tool_in_world(q)
    np.testing.assert_allclose(t[:3, 3], tool0, atol=1e-15)
    np.testing.assert_allclose(t[:3, :3], Rotation.from_rotvec([0.4, 0, 0]).as_matrix(),
                               atol=1e-15)


def test_roboturb_screws_finite_differences_at_random_configurations():
    rng = np.random.default_rng(5)
    robot = paper_robot(Pose(position=[0.35, -0.3, 0.0], quat_xyzw=[0, 0, 0.2, 0.98]))
    h = 1e-6
    for _ in range(3):
        q = rng.uniform(-1, 1, 7)
        tool, screws = robot.kinematics(q)
        for j in range(7):
            dq = np.zeros(7)
            dq[j] = h
            t_dot = (robot.tool_in_world(q + dq) - robot.tool_in_world(q - dq)) / (2 * h)
            np.testing.assert_allclose(screws[:, j], spatial_twist(t_dot, tool), atol=1e-8)
        np.testing.assert_allclose(tool, fk_reference(robot, q) @ robot.tool_in_base, atol=1e-12)


def test_native_kinematics_is_built_and_matches_numpy() -> None:
    """The C path of RobotGroup.kinematics (kdqp/_kinematics.c) equals the numpy path."""
    from kdqp import kernels
    from kdqp.robot import NativeKinematics, NumpyKinematics, RobotGroup

    assert kernels.available(), "the C extensions (kdqp._kinematics) were not built"
    short = Robot("short", [Joint(JointType.REVOLUTE, (0.0, 0.0, 1.0)),
                            Joint(JointType.HELICAL, (1.0, 0.0, 0.0), (0.0, 0.2, 0.0), 0.05),
                            Joint(JointType.PRISMATIC, (0.0, 1.0, 0.0))])
    robots = [robot_from_spec(roboturb("a"), "robots[0]"), short]
    native = RobotGroup(robots, kernels="native")  # unequal joint counts: the padded path
    numpy = RobotGroup(robots, kernels="numpy")
    assert isinstance(native._kernels, NativeKinematics)
    assert isinstance(numpy._kernels, NumpyKinematics)
    rng = np.random.default_rng(11)
    for _ in range(50):
        q = rng.uniform(-3.0, 3.0, size=10)
        tools, screws, bodies = native.kinematics(q)
        tools_np, screws_np, bodies_np = numpy.kinematics(q)
        np.testing.assert_allclose(tools, tools_np, atol=1e-12)
        for a, b in zip(screws + bodies, screws_np + bodies_np, strict=True):
            assert a.shape == b.shape
            np.testing.assert_allclose(a, b, atol=1e-12)


@pytest.mark.usefixtures("kernel_path")
def test_group_kinematics_match_each_robot() -> None:
    """The batched kinematics of a group equal each robot's own, on both paths."""
    path = kernels.default()
    from kdqp.robot import RobotGroup

    short = Robot("short", [Joint(JointType.PRISMATIC, (0.0, 1.0, 0.0)),
                            Joint(JointType.REVOLUTE, (1.0, 0.0, 0.0), (0.0, 0.1, 0.0))])
    robots = [robot_from_spec(roboturb("a"), "robots[0]"), short]
    group = RobotGroup(robots, kernels=path)
    assert group.kernels == path
    q = np.random.default_rng(12).uniform(-1.0, 1.0, size=9)
    tools, screws, bodies = group.kinematics(q)
    for i, (r, sl) in enumerate(zip(robots, group.slices, strict=True)):
        np.testing.assert_allclose(tools[i], fk_reference(r, q[sl]) @ r.tool_in_base,
                                   atol=1e-12)
        assert screws[i].shape == (6, r.dof) and bodies[i].shape == (r.dof + 1, 4, 4)
    with pytest.raises(ValueError, match="expected 9 joint values"):
        group.kinematics(np.zeros(8))


def test_robot_without_joints_is_refused() -> None:
    with pytest.raises(ValueError, match="at least one joint"):
        Robot("empty", [])
