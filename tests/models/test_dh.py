"""DH import: textbook link transforms, screws against partial products, DH against URDF."""

from __future__ import annotations

import math
from importlib.metadata import distribution
from pathlib import Path

import numpy as np
import pytest

from kdqp.compile import robot_from_spec
from kdqp.errors import RequestError
from kdqp.models import from_urdf
from kdqp.models.dh import Convention, DHRow, dh_forward, dh_transform, from_dh

ROBOTS = Path(str(distribution("example-robot-data").locate_file(
    "cmeel.prefix/share/example-robot-data/robots")))
CONFIGS = 100
TOL = 1e-10


def textbook_standard(a: float, alpha: float, d: float, theta: float) -> np.ndarray:
    """Spong/Siciliano's A_i = Rz(θ) Tz(d) Tx(a) Rx(α), written out."""
    ct, st, ca, sa = math.cos(theta), math.sin(theta), math.cos(alpha), math.sin(alpha)
    return np.array([[ct, -st * ca, st * sa, a * ct], [st, ct * ca, -ct * sa, a * st],
                     [0.0, sa, ca, d], [0.0, 0.0, 0.0, 1.0]])


def textbook_modified(a: float, alpha: float, d: float, theta: float) -> np.ndarray:
    """Craig's ^{i−1}T_i = Rx(α_{i−1}) Tx(a_{i−1}) Rz(θ_i) Tz(d_i), written out."""
    ct, st, ca, sa = math.cos(theta), math.sin(theta), math.cos(alpha), math.sin(alpha)
    return np.array([[ct, -st, 0.0, a], [st * ca, ct * ca, -sa, -sa * d],
                     [st * sa, ct * sa, ca, ca * d], [0.0, 0.0, 0.0, 1.0]])


@pytest.mark.parametrize("convention", ["standard", "modified"])
def test_link_transform_is_the_textbook_matrix(convention: Convention) -> None:
    rng = np.random.default_rng(0)
    book = textbook_standard if convention == "standard" else textbook_modified
    for _ in range(50):
        a, alpha, d, theta, q = rng.uniform(-2.0, 2.0, 5)
        rev = DHRow(a, alpha, d, theta, "revolute")
        pri = DHRow(a, alpha, d, theta, "prismatic")
        assert np.allclose(dh_transform(rev, q, convention), book(a, alpha, d, theta + q),
                           atol=1e-14)
        assert np.allclose(dh_transform(pri, q, convention), book(a, alpha, d + q, theta),
                           atol=1e-14)


@pytest.mark.parametrize("convention", ["standard", "modified"])
def test_random_tables_fk_and_screws(convention: Convention) -> None:
    """kdqp's screw FK equals the product of DH matrices; each screw is the z axis of the
    joint's frame at q, [z; o × z] (revolute) or [0; z] (prismatic)."""
    rng = np.random.default_rng(1 if convention == "standard" else 2)
    for _ in range(5):
        n = 6
        rows = [DHRow(a=float(rng.uniform(-1, 1)), alpha=float(rng.uniform(-1, 1)),
                      d=float(rng.uniform(-1, 1)), theta=float(rng.uniform(-np.pi, np.pi)),
                      type="prismatic" if rng.random() < 0.3 else "revolute")
                for _ in range(n)]
        tool = np.eye(4)
        tool[:3, 3] = rng.uniform(-0.2, 0.2, 3)
        robot = robot_from_spec(from_dh(rows, convention, tool=tool), "r")
        for _ in range(CONFIGS // 5):
            q = rng.uniform(-np.pi, np.pi, n)
            pose, screws = robot.kinematics(q)
            assert np.abs(pose - dh_forward(rows, q, convention) @ tool).max() < TOL
            frame = np.eye(4)
            for i, row in enumerate(rows):
                after = frame @ dh_transform(row, float(q[i]), convention)
                axis_frame = frame if convention == "standard" else after
                z, o = axis_frame[:3, 2], axis_frame[:3, 3]
                ref = (np.concatenate([np.zeros(3), z]) if row.type == "prismatic"
                       else np.concatenate([z, np.cross(o, z)]))
                assert np.abs(screws[:, i] - ref).max() < TOL
                frame = after


def test_ur5_standard_dh_against_urdf() -> None:
    """Universal Robots' published UR5 DH table against ur5_robot.urdf (example-robot-data).

    The DH base frame is the URDF's ``base`` frame (base_link turned by π about z) and
    the DH frame 6 is ``tool0``. The URDF writes π/2 as 1.57079632679 (5e-12 rad off),
    hence the 1e-9 tolerance.
    """
    pi = math.pi
    rows = [(0.0, pi / 2, 0.089159), (-0.425, 0.0, 0.0), (-0.39225, 0.0, 0.0),
            (0.0, pi / 2, 0.10915), (0.0, -pi / 2, 0.09465), (0.0, 0.0, 0.0823)]
    dh = robot_from_spec(from_dh(rows, "standard"), "dh")
    text = (ROBOTS / "ur_description/urdf/ur5_robot.urdf").read_text()
    urdf = robot_from_spec(from_urdf(text, "base_link", "tool0"), "urdf")
    base_in_link = np.diag([-1.0, -1.0, 1.0, 1.0])
    rng = np.random.default_rng(3)
    for _ in range(CONFIGS):
        q = rng.uniform(-np.pi, np.pi, 6)
        ours = base_in_link @ dh.tool_in_world(q)
        assert np.abs(ours - urdf.tool_in_world(q)).max() < 1e-9


def test_bad_tables() -> None:
    with pytest.raises(RequestError) as info:
        from_dh([])
    assert info.value.field == "dh"
    with pytest.raises(RequestError) as info:
        from_dh([(0.0, 0.0, math.inf)])
    assert info.value.field == "dh[0]"
    with pytest.raises(RequestError) as info:
        from_dh([(0.0, 0.0, 0.1), {"a": 0.0, "alpha": 0.0, "d": 0.0, "type": "helical"}])
    assert info.value.field == "dh[1].type"
    with pytest.raises(RequestError) as info:
        from_dh([{"a": 0.0, "alpha": 0.0, "dd": 0.0}])
    assert info.value.field == "dh[0]"
    with pytest.raises(RequestError) as info:
        from_dh([(0.0, 0.0, 0.1)], "craig")  # type: ignore[arg-type]
    assert info.value.field == "convention"


def test_row_forms_agree() -> None:
    as_tuple = from_dh([(0.1, 0.2, 0.3, 0.4, "revolute", -1.0, 1.0, 2.0, "j")])
    as_dict = from_dh([{"a": 0.1, "alpha": 0.2, "d": 0.3, "theta": 0.4, "lower": -1.0,
                        "upper": 1.0, "max_velocity": 2.0, "name": "j"}])
    assert as_tuple == as_dict
    j = as_tuple.joints[0]
    assert (j.lower, j.upper, j.max_velocity, j.name) == (-1.0, 1.0, 2.0, "j")
    # Standard DH: joint 1 turns about the base z axis through the origin.
    assert np.allclose(j.axis, [0, 0, 1]) and np.allclose(j.point, [0, 0, 0])
    tool = as_tuple.tool.matrix()
    assert np.allclose(tool, textbook_standard(0.1, 0.2, 0.3, 0.4))
