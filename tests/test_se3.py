"""Unit tests of :mod:`kdqp.se3`: conventions, exp/log, adjoints, brackets, quaternions.

Independent references used here: ``scipy.linalg.expm`` of the 4×4 twist matrix, scipy's
``Rotation`` (scalar-last quaternions), the matrix commutator of twist matrices, finite
differences, and the Rodrigues matrix of the paper's eq. 18 written out by hand.
"""

from __future__ import annotations

import math

import numpy as np
import pytest
import scipy.linalg
from hypothesis import given, settings
from hypothesis import strategies as st
from scipy.spatial.transform import Rotation

from kdqp import se3

SETTINGS = settings(max_examples=50, deadline=None)


# -- independent helpers -------------------------------------------------------------------
def hat3(w: np.ndarray) -> np.ndarray:
    """Cross-product matrix written out (independent of se3.skew)."""
    return np.array([[0.0, -w[2], w[1]], [w[2], 0.0, -w[0]], [-w[1], w[0], 0.0]])


def hat6(xi: np.ndarray) -> np.ndarray:
    """4×4 matrix of a twist [ω; v_O]: p ↦ ω×p + v_O."""
    m = np.zeros((4, 4))
    m[:3, :3] = hat3(xi[:3])
    m[:3, 3] = xi[3:]
    return m


def vee6(m: np.ndarray) -> np.ndarray:
    return np.array([m[2, 1], m[0, 2], m[1, 0], m[0, 3], m[1, 3], m[2, 3]])


def expm6(xi: np.ndarray) -> np.ndarray:
    return scipy.linalg.expm(hat6(np.asarray(xi, dtype=float)))


def make_pose(rotvec, position) -> np.ndarray:
    out = np.eye(4)
    out[:3, :3] = Rotation.from_rotvec(rotvec).as_matrix()
    out[:3, 3] = position
    return out


def adjoint_by_definition(t: np.ndarray) -> np.ndarray:
    """Ad_T from its definition hat(Ad_T ξ) = T hat(ξ) T⁻¹, column by column."""
    out = np.zeros((6, 6))
    for k in range(6):
        e = np.zeros(6)
        e[k] = 1.0
        out[:, k] = vee6(t @ hat6(e) @ np.linalg.inv(t))
    return out


# -- strategies ----------------------------------------------------------------------------
coord = st.floats(-1.0, 1.0, allow_nan=False)
vec3 = st.tuples(coord, coord, coord).map(np.array)
unit3 = vec3.filter(lambda v: np.linalg.norm(v) > 0.1).map(lambda v: v / np.linalg.norm(v))
angle = st.one_of(
    st.floats(0.0, math.pi, allow_nan=False),
    st.floats(0.0, 1e-5),  # around the series switch of exp/log
    st.floats(math.pi - 1e-5, math.pi - 1e-12),  # just below π
)
translation = st.tuples(*[st.floats(-2.0, 2.0)] * 3).map(np.array)


@st.composite
def twists(draw, max_angle_below_pi: bool = True):
    a = draw(unit3)
    th = draw(angle)
    return np.concatenate([a * th, draw(translation)])


@st.composite
def poses(draw):
    a = draw(unit3)
    th = draw(st.one_of(st.floats(0.0, math.pi), st.just(math.pi), st.floats(0, 1e-7)))
    return make_pose(a * th, draw(translation))


# -- conventions ---------------------------------------------------------------------------
def test_revolute_screw_about_z_through_100_pins_twist_order():
    # A body turning at ω about the z axis through (1, 0, 0): the body point momentarily
    # at the origin sits at r = O − (1,0,0) = (−1,0,0) from the axis and moves at
    # ω ẑ × r = (0, −1, 0) ω. So the twist is [ω; v_O] = [0, 0, 1; 0, −1, 0] ω.
    screw = se3.revolute_screw([0, 0, 1], [1, 0, 0])
    np.testing.assert_allclose(screw, [0, 0, 1, 0, -1, 0], atol=1e-15)
    # The same velocity from the motion itself: d/dθ of exp(θ ξ) applied to the origin.
    h = 1e-6
    origin = np.array([0.0, 0.0, 0.0, 1.0])
    vel = (se3.screw_displacement(screw, h) @ origin - se3.screw_displacement(screw, -h)
           @ origin) / (2 * h)
    np.testing.assert_allclose(vel[:3], [0, -1, 0], atol=1e-9)
    # A point on the axis does not move; a body point p moves at v_O + ω × p.
    on_axis = np.array([1.0, 0.0, 0.7, 1.0])
    np.testing.assert_allclose(se3.screw_displacement(screw, 0.8) @ on_axis, on_axis,
                               atol=1e-15)
    p = np.array([0.3, -0.4, 0.2])
    vel_p = (se3.screw_displacement(screw, h) @ np.append(p, 1)
             - se3.screw_displacement(screw, -h) @ np.append(p, 1)) / (2 * h)
    np.testing.assert_allclose(vel_p[:3], screw[3:] + np.cross(screw[:3], p), atol=1e-9)


def test_angles_are_radians_and_right_handed():
    # π/2 (radians) about +z carries x onto y.
    r = se3.rotation_about([0, 0, 2.0], math.pi / 2)
    np.testing.assert_allclose(r @ [1, 0, 0], [0, 1, 0], atol=1e-15)
    t = se3.exp6([0, 0, math.pi / 2, 0, 0, 0])
    np.testing.assert_allclose(t[:3, :3] @ [1, 0, 0], [0, 1, 0], atol=1e-15)


def test_prismatic_screw_is_zero_rotation_unit_translation():
    np.testing.assert_allclose(se3.prismatic_screw([0, 3, 4]), [0, 0, 0, 0, 0.6, 0.8])
    # Displacement by 0.25 m translates by 0.25 s, no rotation (SI: metres).
    t = se3.screw_displacement(se3.prismatic_screw([0, 3, 4]), 0.25)
    np.testing.assert_allclose(t[:3, :3], np.eye(3), atol=1e-15)
    np.testing.assert_allclose(t[:3, 3], [0, 0.15, 0.2], atol=1e-15)


def test_helical_screw_and_displacement():
    s = np.array([0.0, 0.0, 1.0])
    s_o = np.array([1.0, 2.0, 0.0])
    h = 0.05  # m/rad
    screw = se3.revolute_screw(s, s_o, pitch=h)
    np.testing.assert_allclose(screw, np.concatenate([s, np.cross(s_o, s) + h * s]))
    # θ = π: a point on the axis advances by h π along the axis; a point at distance 1
    # from the axis ends diametrically opposite.
    t = se3.screw_displacement(screw, math.pi)
    np.testing.assert_allclose(t @ [1, 2, 0.3, 1], [1, 2, 0.3 + h * math.pi, 1], atol=1e-14)
    np.testing.assert_allclose(t @ [2, 2, 0, 1], [0, 2, h * math.pi, 1], atol=1e-14)


def test_zero_axis_raises():
    with pytest.raises(ValueError):
        se3.revolute_screw([0, 0, 0], [1, 0, 0])
    with pytest.raises(ValueError):
        se3.prismatic_screw([0, 0, 0])


def test_skew_is_cross_product():
    a, b = np.array([0.3, -1.2, 0.5]), np.array([2.0, 0.1, -0.7])
    np.testing.assert_allclose(se3.skew(a) @ b, np.cross(a, b), atol=1e-15)
    np.testing.assert_allclose(se3.skew(a), -se3.skew(a).T)


def test_planar_rows_are_wz_vx_vy():
    assert se3.PLANAR_ROWS == (2, 3, 4)


# -- quaternions ---------------------------------------------------------------------------
def test_quaternion_is_scalar_last_with_known_rotation():
    # [x, y, z, w] = [0, 0, sin 45°, cos 45°]: a quarter turn about +z.
    q = [0.0, 0.0, math.sin(math.pi / 4), math.cos(math.pi / 4)]
    expected = np.array([[0.0, -1.0, 0.0], [1.0, 0.0, 0.0], [0.0, 0.0, 1.0]])
    np.testing.assert_allclose(se3.quat_to_matrix(q), expected, atol=1e-15)
    np.testing.assert_allclose(se3.matrix_to_quat(expected), q, atol=1e-15)
    # π about x: [1, 0, 0, 0] (w = 0 is the last entry).
    np.testing.assert_allclose(se3.quat_to_matrix([1, 0, 0, 0]), np.diag([1.0, -1, -1]),
                               atol=1e-15)
    # Identity quaternion.
    np.testing.assert_allclose(se3.quat_to_matrix([0, 0, 0, 1]), np.eye(3), atol=1e-15)
    pose = se3.pose_from([1.0, 2.0, 3.0], q)
    np.testing.assert_allclose(pose[:3, :3], expected, atol=1e-15)
    np.testing.assert_allclose(pose[:, 3], [1, 2, 3, 1])
    np.testing.assert_allclose(pose[3, :3], 0)


def test_quat_to_matrix_normalises():
    q = np.array([0.1, -0.2, 0.3, 0.9])
    np.testing.assert_allclose(se3.quat_to_matrix(3.0 * q), se3.quat_to_matrix(q), atol=1e-15)
    np.testing.assert_allclose(se3.quat_to_matrix(q),
                               Rotation.from_quat(q / np.linalg.norm(q)).as_matrix(), atol=1e-14)


@SETTINGS
@given(st.tuples(*[st.floats(-1, 1)] * 4).map(np.array).filter(lambda q: np.linalg.norm(q) > 0.1))
def test_quaternion_matrix_round_trip(q):
    q = q / np.linalg.norm(q)
    r = se3.quat_to_matrix(q)
    np.testing.assert_allclose(r, Rotation.from_quat(q).as_matrix(), atol=1e-13)  # scalar last
    np.testing.assert_allclose(r.T @ r, np.eye(3), atol=1e-13)
    assert np.linalg.det(r) == pytest.approx(1.0, abs=1e-12)
    back = se3.matrix_to_quat(r)
    assert back[3] >= 0.0
    assert np.linalg.norm(back) == pytest.approx(1.0, abs=1e-14)
    # Equal up to the sign of the double cover.
    assert min(np.abs(back - q).max(), np.abs(back + q).max()) < 1e-12
    np.testing.assert_allclose(se3.quat_to_matrix(back), r, atol=1e-13)


@pytest.mark.parametrize("axis", [[1, 0, 0], [0, 1, 0], [0, 0, 1], [1, 1, 0], [1, -2, 3]])
def test_matrix_to_quat_half_turns(axis):
    # trace = −1: the branch that reads the largest diagonal entry.
    a = np.asarray(axis, float) / np.linalg.norm(axis)
    r = Rotation.from_rotvec(math.pi * a).as_matrix()
    q = se3.matrix_to_quat(r)
    assert abs(q[3]) < 1e-12
    assert min(np.abs(q[:3] - a).max(), np.abs(q[:3] + a).max()) < 1e-12


# -- exp / log -----------------------------------------------------------------------------
@SETTINGS
@given(twists())
def test_exp6_matches_matrix_exponential(xi):
    np.testing.assert_allclose(se3.exp6(xi), expm6(xi), atol=1e-12)


@SETTINGS
@given(twists())
def test_log6_inverts_exp6(xi):
    # ‖ω‖ < π here (π itself is ambiguous in sign; see the pose round trip).
    np.testing.assert_allclose(se3.log6(se3.exp6(xi)), xi, atol=1e-10)


@SETTINGS
@given(poses())
def test_exp6_inverts_log6_every_angle(pose):
    xi = se3.log6(pose)
    assert np.all(np.isfinite(xi))
    assert np.linalg.norm(xi[:3]) <= math.pi + 1e-12
    np.testing.assert_allclose(expm6(xi), pose, atol=1e-10)


@SETTINGS
@given(unit3, st.floats(0.0, math.pi))
def test_log_so3_matches_scipy(axis, theta):
    r = Rotation.from_rotvec(theta * axis).as_matrix()
    w = se3.log_so3(r)
    assert np.all(np.isfinite(w))
    np.testing.assert_allclose(scipy.linalg.expm(hat3(w)), r, atol=1e-12)
    assert np.linalg.norm(w) == pytest.approx(theta, abs=1e-10)
    if theta < math.pi - 1e-6:
        np.testing.assert_allclose(w, theta * axis, atol=1e-10)


@pytest.mark.parametrize("axis", [[1, 0, 0], [0, 1, 0], [0, 0, 1], [1, 1, 1], [-0.3, 0.2, 0.9]])
def test_log_so3_at_pi_is_finite_and_correct(axis):
    a = np.asarray(axis, float) / np.linalg.norm(axis)
    r = 2.0 * np.outer(a, a) - np.eye(3)  # π about a, exactly symmetric
    w = se3.log_so3(r)
    assert np.all(np.isfinite(w))
    assert np.linalg.norm(w) == pytest.approx(math.pi, abs=1e-14)
    assert min(np.abs(w - math.pi * a).max(), np.abs(w + math.pi * a).max()) < 1e-12
    # Just below π the sign of the axis is determined, and must be kept.
    for eps in (1e-3, 1e-7, 1e-10):
        r2 = Rotation.from_rotvec((math.pi - eps) * a).as_matrix()
        np.testing.assert_allclose(se3.log_so3(r2), (math.pi - eps) * a, atol=1e-9)


def test_log_near_zero():
    for theta in (0.0, 1e-14, 1e-9, 1e-7, 1e-6, 2e-6):
        a = np.array([0.6, 0.0, 0.8])
        r = Rotation.from_rotvec(theta * a).as_matrix()
        np.testing.assert_allclose(se3.log_so3(r), theta * a, atol=1e-15)
    np.testing.assert_allclose(se3.log6(np.eye(4)), 0.0, atol=0)
    pure = np.eye(4)
    pure[:3, 3] = [0.1, -0.2, 0.3]
    np.testing.assert_allclose(se3.log6(pure), [0, 0, 0, 0.1, -0.2, 0.3], atol=1e-15)


def test_exp6_small_angles_are_accurate():
    # Steps of a planner turn by tiny angles: exp6 must stay exact near the series switch.
    rng = np.random.default_rng(3)
    for theta in np.logspace(-8, -3, 60):
        a = rng.normal(size=3)
        a /= np.linalg.norm(a)
        xi = np.concatenate([theta * a, rng.normal(size=3)])
        np.testing.assert_allclose(se3.exp6(xi), expm6(xi), atol=2e-15, rtol=0)
        np.testing.assert_allclose(se3.log6(se3.exp6(xi)), xi, atol=2e-15, rtol=0)


@SETTINGS
@given(unit3, st.floats(0.0, math.pi))
def test_rotation_angle(axis, theta):
    r = Rotation.from_rotvec(theta * axis).as_matrix()
    assert se3.rotation_angle(r) == pytest.approx(theta, abs=1e-12)


# -- screw displacement: the paper's eq. 18 --------------------------------------------------
def paper_rodrigues(s: np.ndarray, s_o: np.ndarray, theta: float, t: float) -> np.ndarray:
    """Tsai's screw displacement matrix (the paper's eq. 18), entry by entry.

    The printed matrix has two typos (a32's sign and a33's s_x); this is the corrected
    form of Tsai (1999), eq. 3.84: rotation by θ about the axis s through s_o, then a
    translation t along s, with s_oᵀ s = 0 (the paper's eq. 1).
    """
    sx, sy, sz = s
    c, sn = math.cos(theta), math.sin(theta)
    v = 1.0 - c
    a11 = (sx**2 - 1) * v + 1
    a12 = sx * sy * v - sz * sn
    a13 = sx * sz * v + sy * sn
    a21 = sx * sy * v + sz * sn
    a22 = (sy**2 - 1) * v + 1
    a23 = sy * sz * v - sx * sn
    a31 = sx * sz * v - sy * sn
    a32 = sy * sz * v + sx * sn
    a33 = (sz**2 - 1) * v + 1
    ox, oy, oz = s_o
    return np.array([
        [a11, a12, a13, t * sx - ox * (a11 - 1) - oy * a12 - oz * a13],
        [a21, a22, a23, t * sy - ox * a21 - oy * (a22 - 1) - oz * a23],
        [a31, a32, a33, t * sz - ox * a31 - oy * a32 - oz * (a33 - 1)],
        [0.0, 0.0, 0.0, 1.0],
    ])


@SETTINGS
@given(unit3, vec3, st.floats(-math.pi, math.pi), st.floats(-0.2, 0.2))
def test_screw_displacement_is_the_paper_rodrigues_matrix(s, point, theta, pitch):
    s_o = point - (point @ s) * s  # perpendicular to s (eq. 1)
    screw = se3.revolute_screw(s, s_o, pitch)
    np.testing.assert_allclose(se3.screw_displacement(screw, theta),
                               paper_rodrigues(s, s_o, theta, pitch * theta), atol=1e-12)
    # Any other point on the axis gives the same screw and displacement.
    screw2 = se3.revolute_screw(s, s_o + 0.7 * s, pitch)
    np.testing.assert_allclose(se3.screw_displacement(screw2, theta),
                               paper_rodrigues(s, s_o, theta, pitch * theta), atol=1e-12)


@SETTINGS
@given(unit3, st.floats(-2.0, 2.0))
def test_prismatic_displacement_is_the_paper_rodrigues_matrix_at_zero_angle(s, t):
    np.testing.assert_allclose(se3.screw_displacement(se3.prismatic_screw(s), t),
                               paper_rodrigues(s, np.zeros(3), 0.0, t), atol=1e-14)


# -- adjoints and brackets -----------------------------------------------------------------
@SETTINGS
@given(poses())
def test_adjoint_matches_definition(t):
    np.testing.assert_allclose(se3.adjoint(t), adjoint_by_definition(t), atol=1e-12)


@SETTINGS
@given(poses(), poses())
def test_adjoint_of_product(a, b):
    np.testing.assert_allclose(se3.adjoint(a @ b), se3.adjoint(a) @ se3.adjoint(b), atol=1e-12)


@SETTINGS
@given(poses())
def test_adjoint_of_inverse(t):
    np.testing.assert_allclose(se3.adjoint(se3.inverse(t)), np.linalg.inv(se3.adjoint(t)),
                               atol=1e-11)


@SETTINGS
@given(poses(), twists())
def test_exp_of_adjoint_is_conjugation(t, xi):
    np.testing.assert_allclose(se3.exp6(se3.adjoint(t) @ xi),
                               t @ se3.exp6(xi) @ se3.inverse(t), atol=1e-11)


@SETTINGS
@given(twists(), twists())
def test_bracket_is_ad_and_matrix_commutator(a, b):
    br = se3.bracket(a, b)
    np.testing.assert_allclose(br, se3.ad(a) @ b, atol=1e-14)
    # The Lie bracket of se(3): hat([a, b]) = hat(a) hat(b) − hat(b) hat(a).
    np.testing.assert_allclose(hat6(br), hat6(a) @ hat6(b) - hat6(b) @ hat6(a), atol=1e-13)
    np.testing.assert_allclose(se3.bracket(b, a), -br, atol=1e-14)


@SETTINGS
@given(twists(), twists(), twists())
def test_jacobi_identity(a, b, c):
    total = (se3.bracket(a, se3.bracket(b, c)) + se3.bracket(b, se3.bracket(c, a))
             + se3.bracket(c, se3.bracket(a, b)))
    np.testing.assert_allclose(total, 0.0, atol=1e-12)


@SETTINGS
@given(twists())
def test_ad_is_derivative_of_adjoint(xi):
    h = 1e-6
    fd = (se3.adjoint(expm6(h * xi)) - se3.adjoint(expm6(-h * xi))) / (2 * h)
    np.testing.assert_allclose(fd, se3.ad(xi), atol=1e-8)


# -- inverse, pose error, distance ---------------------------------------------------------
@SETTINGS
@given(poses())
def test_inverse_single(t):
    inv = se3.inverse(t)
    np.testing.assert_allclose(inv @ t, np.eye(4), atol=1e-14)
    np.testing.assert_allclose(inv, np.linalg.inv(t), atol=1e-12)
    np.testing.assert_array_equal(inv[3], [0, 0, 0, 1])


def test_inverse_stack():
    rng = np.random.default_rng(7)
    for shape in [(5,), (2, 3), (1,)]:
        stack = np.empty((*shape, 4, 4))
        for idx in np.ndindex(*shape):
            stack[idx] = make_pose(rng.normal(size=3), rng.normal(size=3))
        inv = se3.inverse(stack)
        assert inv.shape == stack.shape
        np.testing.assert_allclose(inv, np.linalg.inv(stack), atol=1e-12)
        for idx in np.ndindex(*shape):
            np.testing.assert_allclose(inv[idx], se3.inverse(stack[idx]), atol=1e-15)
    empty = se3.inverse(np.zeros((0, 4, 4)))
    assert empty.shape == (0, 4, 4)


@SETTINGS
@given(poses(), poses())
def test_pose_error_carries_actual_onto_desired(desired, actual):
    err = se3.pose_error(desired, actual)
    assert np.all(np.isfinite(err))
    np.testing.assert_allclose(expm6(err) @ actual, desired, atol=1e-10)


@SETTINGS
@given(poses(), st.tuples(*[st.floats(-1e-3, 1e-3)] * 6).map(np.array))
def test_pose_error_of_small_world_perturbation(actual, eps):
    desired = expm6(eps) @ actual
    np.testing.assert_allclose(se3.pose_error(desired, actual), eps, atol=1e-12)
    np.testing.assert_allclose(se3.pose_error(actual, actual), 0.0, atol=1e-12)


def test_pose_distance():
    a = make_pose([0, 0, 0.3], [1.0, 2.0, 3.0])
    b = make_pose([0, 0, 0.3 + 0.5], [1.0, 2.0 + 0.3, 3.0 - 0.4])
    d, ang = se3.pose_distance(a, b)
    assert d == pytest.approx(0.5, abs=1e-15)
    assert ang == pytest.approx(0.5, abs=1e-14)
    assert se3.pose_distance(b, a) == pytest.approx((d, ang), abs=1e-14)
    # Near and at π.
    for theta in (math.pi, math.pi - 1e-9, 1e-10):
        c = make_pose([theta, 0, 0], [1.0, 2.0, 3.0])
        assert se3.pose_distance(make_pose([0, 0, 0], [1, 2, 3]), c)[1] == pytest.approx(
            theta, abs=1e-12)
