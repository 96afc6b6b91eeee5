"""Unit tests of :mod:`kdqp.virtual_chains`: end poses, joint screws and speeds of Assur chains.

The reference for the columns is the motion itself: with joint ``k`` free, the end pose
moves as that joint's value changes, and its world (tail-frame) twist, obtained by finite
differences of :meth:`VirtualChain.end_pose`, must be the column ``k``.
"""

from __future__ import annotations

import math

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from kdqp.se3 import PLANAR_ROWS, adjoint
from kdqp.virtual_chains import CHAIN_KINDS, MIN_RADIUS, VirtualChain

SPATIAL = ["3P3R", "PPPS", "RPPS", "RRPS"]
PLANAR = ["PPR", "RPR"]
ALL = SPATIAL + PLANAR


def spatial_twist(t_dot: np.ndarray, t: np.ndarray) -> np.ndarray:
    r, p = t[:3, :3], t[:3, 3]
    wk = t_dot[:3, :3] @ r.T
    w = np.array([wk[2, 1] - wk[1, 2], wk[0, 2] - wk[2, 0], wk[1, 0] - wk[0, 1]]) / 2
    return np.concatenate([w, t_dot[:3, 3] - np.cross(w, p)])


def task_pose(kind: str, rng: np.random.Generator) -> np.ndarray:
    """A task pose away from the z axis (polar chains) and planar for planar chains."""
    x = np.eye(4)
    r, phi = rng.uniform(0.4, 1.5), rng.uniform(-math.pi, math.pi)
    x[:3, 3] = [r * math.cos(phi), r * math.sin(phi), rng.uniform(-0.8, 0.8)]
    if CHAIN_KINDS[kind].planar:
        x[:3, :3] = Rotation.from_rotvec([0, 0, rng.uniform(-3, 3)]).as_matrix()
    else:
        x[:3, :3] = Rotation.from_rotvec(rng.normal(size=3)).as_matrix()
    return x


def check_columns_are_derivatives(chain: VirtualChain, x: np.ndarray, free: np.ndarray) -> None:
    end = chain.end_pose(x, free)
    cols = chain.columns(end, free)
    assert cols.shape == (6, chain.dof)
    free_joints = np.flatnonzero(chain.free_mask)
    h = 1e-6
    for k, j in enumerate(free_joints):
        df = np.zeros(free.size)
        df[k] = h
        t_dot = (chain.end_pose(x, free + df) - chain.end_pose(x, free - df)) / (2 * h)
        np.testing.assert_allclose(
            cols[:, j], spatial_twist(t_dot, end), atol=1e-8,
            err_msg=f"{chain.kind.name}: joint {chain.kind.joints[j]} (free {list(free)})")


@pytest.mark.parametrize("kind", ALL)
def test_end_pose_without_free_joints_is_the_task_pose(kind):
    rng = np.random.default_rng(0)
    x = task_pose(kind, rng)
    chain = VirtualChain(kind)
    assert chain.n_free == 0
    np.testing.assert_array_equal(chain.end_pose(x, np.zeros(0)), x)
    assert chain.dof == (3 if kind in PLANAR else 6)


@pytest.mark.parametrize("kind", ALL)
def test_end_pose_at_initial_free_values_is_the_task_pose(kind):
    rng = np.random.default_rng(1)
    x = task_pose(kind, rng)
    chain = VirtualChain(kind, list(CHAIN_KINDS[kind].joints))  # all free
    np.testing.assert_allclose(chain.end_pose(x, chain.initial_free(x)), x, atol=1e-14)


@pytest.mark.parametrize("kind", ALL)
def test_each_column_is_the_derivative_of_its_joint(kind):
    rng = np.random.default_rng(2)
    for joint in CHAIN_KINDS[kind].joints:
        chain = VirtualChain(kind, [joint])
        x = task_pose(kind, rng)
        f0 = chain.initial_free(x)
        check_columns_are_derivatives(chain, x, f0)
        # ... and away from the task value of that joint.
        check_columns_are_derivatives(chain, x, f0 + rng.uniform(-0.3, 0.3, 1))


@pytest.mark.parametrize("kind", ALL)
def test_columns_with_all_joints_free_at_random_values(kind):
    rng = np.random.default_rng(3)
    chain = VirtualChain(kind, list(CHAIN_KINDS[kind].joints))
    for _ in range(3):
        x = task_pose(kind, rng)
        free = chain.initial_free(x) + rng.uniform(-0.3, 0.3, chain.dof)
        check_columns_are_derivatives(chain, x, free)


@pytest.mark.parametrize("kind", SPATIAL)
def test_columns_with_a_free_rotation_pair(kind):
    rng = np.random.default_rng(4)
    names = CHAIN_KINDS[kind].joints
    for pair in [(names[3], names[5]), (names[4], names[5]), (names[0], names[4])]:
        chain = VirtualChain(kind, list(pair))
        x = task_pose(kind, rng)
        check_columns_are_derivatives(chain, x, chain.initial_free(x)
                                      + rng.uniform(-0.5, 0.5, 2))


def test_3p3r_columns_are_table_2():
    # Table 2: P_x, P_y, P_z along the tail axes, R_x, R_y, R_z about the held frame's
    # axes through the held point p (held frame aligned with the tail here).
    x = np.eye(4)
    p = np.array([1.0, -0.3, -0.05])
    x[:3, 3] = p
    cols = VirtualChain("3P3R").columns(x)
    expected = np.zeros((6, 6))
    expected[3:, :3] = np.eye(3)
    expected[:3, 3:] = np.eye(3)
    expected[3:, 3:] = np.column_stack([np.cross(p, e) for e in np.eye(3)])
    np.testing.assert_allclose(cols, expected, atol=1e-15)
    # PPPS has the same screws.
    np.testing.assert_allclose(VirtualChain("PPPS").columns(x), expected, atol=1e-15)


@pytest.mark.parametrize("kind", ALL)
def test_columns_are_independent(kind):
    rng = np.random.default_rng(5)
    x = task_pose(kind, rng)
    chain = VirtualChain(kind)
    cols = chain.columns(x)
    rows = list(PLANAR_ROWS) if kind in PLANAR else list(range(6))
    assert np.linalg.matrix_rank(cols[rows]) == chain.dof


@pytest.mark.parametrize("kind", ALL)
def test_speeds_invert_the_columns(kind):
    rng = np.random.default_rng(6)
    chain = VirtualChain(kind, [CHAIN_KINDS[kind].joints[-1]])
    x = task_pose(kind, rng)
    free = chain.initial_free(x) + 0.2
    end = chain.end_pose(x, free)
    cols = chain.columns(end, free)
    if kind in PLANAR:
        twist3 = rng.normal(size=3)
        s = chain.speeds(end, twist3, free)
        np.testing.assert_allclose(cols[list(PLANAR_ROWS)] @ s, twist3, atol=1e-12)
        twist6 = np.zeros(6)
        twist6[list(PLANAR_ROWS)] = twist3
        np.testing.assert_allclose(chain.speeds(end, twist6, free), s, atol=1e-14)
    else:
        twist = rng.normal(size=6)
        s = chain.speeds(end, twist, free)
        assert s.shape == (6,)
        np.testing.assert_allclose(cols @ s, twist, atol=1e-12)


def test_columns_in_world():
    rng = np.random.default_rng(7)
    tail = np.eye(4)
    tail[:3, :3] = Rotation.from_rotvec([0.2, -0.4, 1.0]).as_matrix()
    tail[:3, 3] = [0.3, 0.1, -0.2]
    chain = VirtualChain("RRPS")
    x = task_pose("RRPS", rng)
    np.testing.assert_allclose(chain.columns_in_world(tail, x),
                               adjoint(tail) @ chain.columns(x), atol=1e-15)


def test_coordinates_by_hand():
    p = np.array([1.0, 1.0, 0.5])
    np.testing.assert_allclose(VirtualChain("3P3R").coordinates(p), p)
    np.testing.assert_allclose(VirtualChain("PPR").coordinates(p), [1.0, 1.0])
    np.testing.assert_allclose(VirtualChain("RPPS").coordinates(p),
                               [math.pi / 4, math.sqrt(2), 0.5])
    np.testing.assert_allclose(VirtualChain("RPR").coordinates(p), [math.pi / 4, math.sqrt(2)])
    # Spherical: azimuth, elevation, radius.
    np.testing.assert_allclose(VirtualChain("RRPS").coordinates(np.array([1.0, 0.0, 1.0])),
                               [0.0, math.pi / 4, math.sqrt(2)])
    np.testing.assert_allclose(VirtualChain("RRPS").coordinates(np.array([0.0, -2.0, 0.0])),
                               [-math.pi / 2, 0.0, 2.0])


@pytest.mark.parametrize("kind", ["RPPS", "RRPS", "RPR"])
def test_singular_radius_raises(kind):
    chain = VirtualChain(kind)
    for point in ([0.0, 0.0, 0.7], [0.1 * MIN_RADIUS, 0.0, 0.0]):
        with pytest.raises(ValueError, match="singular"):
            chain.coordinates(np.array(point))
    # Just outside the singular radius it works.
    chain.coordinates(np.array([2 * MIN_RADIUS, 0.0, 0.3]))


@pytest.mark.parametrize("kind", ["3P3R", "PPPS", "PPR"])
def test_cartesian_chains_have_no_singular_radius(kind):
    np.testing.assert_allclose(VirtualChain(kind).coordinates(np.zeros(3)), 0.0)


def test_unknown_names_raise():
    with pytest.raises(ValueError, match="unknown virtual chain type"):
        VirtualChain("4P2R")
    with pytest.raises(ValueError, match="no joint"):
        VirtualChain("3P3R", ["Sx"])
    with pytest.raises(ValueError, match="no joint"):
        VirtualChain("RPR", ["Pz"])


def test_free_mask_and_counts():
    chain = VirtualChain("RRPS", ["Ra", "Sz"])
    np.testing.assert_array_equal(chain.free_mask, [True, False, False, False, False, True])
    assert chain.n_free == 2
    assert chain.n_position == 3
    x = np.eye(4)
    x[:3, 3] = [0.0, 1.0, 1.0]
    np.testing.assert_allclose(chain.initial_free(x), [math.pi / 2, 0.0], atol=1e-15)


@pytest.mark.parametrize("axis", [0, 1, 2])
def test_principal_rotation_is_rotation_about_the_axis(axis: int) -> None:
    from kdqp.se3 import rotation_about
    from kdqp.virtual_chains import principal_rotation

    for angle in (-3.0, -0.4, 0.0, 1e-9, 0.7, 2.5):
        unit = np.eye(3)[axis]
        np.testing.assert_allclose(principal_rotation(axis, angle),
                                   rotation_about(unit, angle), rtol=0, atol=1e-15)
