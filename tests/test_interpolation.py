"""Unit tests of :mod:`kdqp.interpolation`: waypoints, exact twists, boundary conditions."""

from __future__ import annotations

import math

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from kdqp.interpolation import PoseTrajectory
from kdqp.se3 import pose_from


def spatial_twist(t_dot: np.ndarray, t: np.ndarray) -> np.ndarray:
    """[ω; v_O] from a pose and its derivative: ω̂ = Ṙ Rᵀ, v_O = ṗ − ω × p."""
    r, p = t[:3, :3], t[:3, 3]
    wk = t_dot[:3, :3] @ r.T
    w = np.array([wk[2, 1] - wk[1, 2], wk[0, 2] - wk[2, 0], wk[1, 0] - wk[0, 1]]) / 2
    return np.concatenate([w, t_dot[:3, 3] - np.cross(w, p)])


def random_waypoints(rng: np.random.Generator, n: int) -> tuple[np.ndarray, np.ndarray]:
    times = np.cumsum(rng.uniform(0.2, 1.0, n)) - 0.3
    poses = np.zeros((n, 4, 4))
    rot = Rotation.from_rotvec(rng.normal(size=3))
    for i in range(n):
        rot = Rotation.from_rotvec(rng.normal(size=3) * 0.5) * rot
        poses[i, :3, :3] = rot.as_matrix()
        poses[i, :3, 3] = rng.normal(size=3)
        poses[i, 3, 3] = 1.0
    return times, poses


@pytest.mark.parametrize("boundary", ["not-a-knot", "clamped", "natural"])
@pytest.mark.parametrize("n", [2, 3, 6])
def test_passes_through_waypoints(boundary, n):
    rng = np.random.default_rng(n)
    times, poses = random_waypoints(rng, n)
    traj = PoseTrajectory(times, poses, boundary)
    np.testing.assert_allclose(traj.poses(times), poses, atol=1e-12)
    assert traj.start == times[0]
    assert traj.end == times[-1]


@pytest.mark.parametrize("boundary", ["not-a-knot", "clamped", "natural"])
def test_twists_are_finite_differences_of_poses(boundary):
    rng = np.random.default_rng(10)
    times, poses = random_waypoints(rng, 6)
    traj = PoseTrajectory(times, poses, boundary)
    h = 1e-6
    ts = np.concatenate([rng.uniform(times[0] + h, times[-1] - h, 10),
                         times[1:-1] + 2 * h])  # include just past interior waypoints
    tw = traj.twists(ts)
    assert tw.shape == (ts.size, 6)
    for t, twist in zip(ts, tw, strict=True):
        t_dot = (traj.poses(t + h)[0] - traj.poses(t - h)[0]) / (2 * h)
        np.testing.assert_allclose(twist, spatial_twist(t_dot, traj.poses(t)[0]), atol=1e-7)


def test_poses_are_rigid():
    rng = np.random.default_rng(11)
    times, poses = random_waypoints(rng, 5)
    traj = PoseTrajectory(times, poses)
    for t in np.linspace(times[0], times[-1], 17):
        pose = traj.poses(t)[0]
        np.testing.assert_allclose(pose[:3, :3].T @ pose[:3, :3], np.eye(3), atol=1e-12)
        np.testing.assert_array_equal(pose[3], [0, 0, 0, 1])


def test_clamped_boundary_starts_and_stops_at_rest():
    rng = np.random.default_rng(12)
    times, poses = random_waypoints(rng, 4)
    for p in poses[1:]:
        p[:3, :3] = poses[0, :3, :3]  # constant orientation: the twist must vanish
    traj = PoseTrajectory(times, poses, "clamped")
    ends = traj.twists([times[0], times[-1]])
    np.testing.assert_allclose(ends, 0.0, atol=1e-12)
    # In between it does move.
    assert np.abs(traj.twists(0.5 * (times[0] + times[-1]))).max() > 1e-3
    # With orientation changes, the point velocity ṗ = v_O + ω × p still vanishes.
    times, poses = random_waypoints(rng, 4)
    traj = PoseTrajectory(times, poses, "clamped")
    for t in (times[0], times[-1]):
        tw = traj.twists(t)[0]
        p = traj.poses(t)[0][:3, 3]
        np.testing.assert_allclose(tw[3:] + np.cross(tw[:3], p), 0.0, atol=1e-12)


def test_two_waypoints_give_a_straight_line():
    p0, p1 = np.array([0.0, 1.0, 2.0]), np.array([1.0, -1.0, 0.5])
    poses = [pose_from(p0, [0, 0, 0, 1]), pose_from(p1, [0, 0, 0, 1])]
    traj = PoseTrajectory([1.0, 3.0], poses)
    for s in (0.25, 0.5, 0.9):
        np.testing.assert_allclose(traj.poses(1.0 + 2.0 * s)[0][:3, 3], p0 + s * (p1 - p0),
                                   atol=1e-14)
        np.testing.assert_allclose(traj.twists(1.0 + 2.0 * s)[0], [0, 0, 0, *((p1 - p0) / 2)],
                                   atol=1e-14)


def test_constant_rotation_rate():
    # Waypoints on a uniform turn about z at 0.5 rad/s through the origin: ω = (0,0,0.5).
    times = np.linspace(0.0, 4.0, 9)
    poses = [pose_from([0, 0, 0], Rotation.from_rotvec([0, 0, 0.5 * t]).as_quat()) for t in times]
    traj = PoseTrajectory(times, poses)
    tw = traj.twists(np.linspace(0.0, 4.0, 13))
    np.testing.assert_allclose(tw, np.tile([0, 0, 0.5, 0, 0, 0], (13, 1)), atol=1e-12)


def test_quaternion_sign_flips_are_harmless():
    # Successive quaternions of a slow turn, with alternating signs (the same rotations).
    times = np.linspace(0.0, 3.0, 7)
    quats = [Rotation.from_rotvec([0.1 * t, 0.0, 0.3 * t]).as_quat() for t in times]
    flipped = [q * (-1) ** i for i, q in enumerate(quats)]
    a = PoseTrajectory(times, [pose_from([0, 0, 0], q) for q in quats])
    b = PoseTrajectory(times, [pose_from([0, 0, 0], q) for q in flipped])
    ts = np.linspace(0, 3, 31)
    np.testing.assert_allclose(b.poses(ts), a.poses(ts), atol=1e-12)
    np.testing.assert_allclose(b.twists(ts), a.twists(ts), atol=1e-12)
    # No spurious full turn: the angular speed stays that of the turn (≈ √0.1 rad/s).
    assert np.linalg.norm(b.twists(ts)[:, :3], axis=1).max() < 0.5


def test_turning_through_pi_takes_the_short_way():
    # A turn about z from 0 to 2.5π in steps of π/4: matrix_to_quat would flip signs at π.
    times = np.arange(11, dtype=float)
    poses = [pose_from([0, 0, 0], Rotation.from_rotvec([0, 0, math.pi / 4 * t]).as_quat())
             for t in times]
    traj = PoseTrajectory(times, poses)
    tw = traj.twists(np.linspace(0, 10, 41))
    np.testing.assert_allclose(tw[:, 2], math.pi / 4, atol=1e-9)


def test_times_outside_are_clamped():
    rng = np.random.default_rng(13)
    times, poses = random_waypoints(rng, 3)
    traj = PoseTrajectory(times, poses)
    np.testing.assert_allclose(traj.poses([times[0] - 1.0, times[-1] + 1.0]), poses[[0, -1]],
                               atol=1e-12)


def test_invalid_waypoints_raise():
    eye = np.eye(4)
    with pytest.raises(ValueError, match="increase"):
        PoseTrajectory([0.0, 1.0, 1.0], [eye, eye, eye])
    with pytest.raises(ValueError, match="increase"):
        PoseTrajectory([0.0, 2.0, 1.0], [eye, eye, eye])
    with pytest.raises(ValueError):
        PoseTrajectory([0.0], [eye])
    with pytest.raises(ValueError):
        PoseTrajectory([0.0, 1.0], [eye, eye, eye])


def test_smooth_timing_is_the_window_mean_of_a_bang_bang_one():
    """Rest to rest: the duration grows by exactly the window, the path acceleration is
    continuous, stays within the base's range and changes by at most its jump per window;
    speeds and accelerations are the derivatives of s (finite differences)."""
    from kdqp.interpolation import PathTiming, SmoothTiming

    grid = np.linspace(0.0, 2.0, 5)
    base = PathTiming(grid, [0.0, 1.0, np.sqrt(2.0), 1.0, 0.0])  # ±0.5 path units/s²
    window = 0.05
    smooth = SmoothTiming(base, window)
    assert smooth.duration == pytest.approx(base.duration + window, rel=1e-12)
    t = np.linspace(0.0, smooth.duration, 20001)
    s, sd, sdd = smooth.at(t)
    assert s[0] == 0.0 and s[-1] == 2.0 and sd[0] == 0.0 and abs(sd[-1]) < 1e-12
    assert np.all(np.diff(s) >= 0.0)
    jump = np.ptp(base.accelerations)
    assert sdd.min() >= base.accelerations.min() - 1e-12
    assert sdd.max() <= base.accelerations.max() + 1e-12
    step = t[1] - t[0]
    assert np.abs(np.diff(sdd)).max() <= jump / window * step * (1 + 1e-6)
    assert np.abs(np.gradient(s, t)[1:-1] - sd[1:-1]).max() < 1e-6
    assert np.abs(np.gradient(sd, t)[1:-1] - sdd[1:-1]).max() < 1e-3 * jump
    assert np.abs(smooth.jerk(t)).max() <= jump / window * (1 + 1e-12)


def test_smooth_timing_keeps_a_given_pace_at_its_ends():
    from kdqp.interpolation import PathTiming, SmoothTiming

    grid = np.linspace(0.0, 1.0, 11)
    base = PathTiming(grid, [1, 1, 1, 0.8, 0.7, 0.8, 1, 1, 1, 1, 1])
    smooth = SmoothTiming(base, 0.05)
    s, sd, _ = smooth.at(np.array([0.0, smooth.duration]))
    assert list(s) == [0.0, 1.0] and np.allclose(sd, 1.0, atol=1e-12)
    assert base.duration <= smooth.duration <= base.duration + 0.05
    assert smooth.at(np.linspace(0.0, smooth.duration, 999))[1].max() <= 1.0 + 1e-12


def test_slowed_timing_scales_speed_acceleration_and_duration():
    """``s(k t)``: the same path, ``1/k`` the duration, speeds × k, accelerations × k²
    (and the derivatives are those of s, by finite differences)."""
    from kdqp.interpolation import PathTiming, SlowedTiming

    base = PathTiming(np.linspace(0.0, 2.0, 5), [0.0, 1.0, np.sqrt(2.0), 1.0, 0.0])
    slow = SlowedTiming(base, 0.8)
    assert slow.duration == pytest.approx(base.duration / 0.8, rel=1e-15)
    t = np.linspace(0.0, slow.duration, 4001)
    s, sd, sdd = slow.at(t)
    s0, sd0, sdd0 = base.at(0.8 * t)
    np.testing.assert_array_equal(s, s0)
    np.testing.assert_allclose(sd, 0.8 * sd0, rtol=1e-15, atol=0)
    np.testing.assert_allclose(sdd, 0.64 * sdd0, rtol=1e-15, atol=0)
    assert s[-1] == 2.0 and abs(sd[-1]) < 1e-12
    assert np.abs(np.gradient(s, t)[1:-1] - sd[1:-1]).max() < 1e-3  # (kinks of s̈)
    for bad in (0.0, -0.5, 1.5, float("nan")):
        with pytest.raises(ValueError, match="slowing factor"):
            SlowedTiming(base, bad)
