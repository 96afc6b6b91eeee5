"""System construction: the paper's network structure (eq. 19–25) and the coupling graph."""

from __future__ import annotations

import math

import numpy as np
import pytest

from kdqp.api import planner_of
from kdqp.compile import compile_request
from kdqp.errors import RequestError
from kdqp.network import pinv_speeds
from kdqp.paper import paper_request
from kdqp.se3 import exp6
from kdqp.start import start_configuration
from kdqp.system import network_snapshot
from tests.conftest import planar_bar_request, three_robot_request


@pytest.fixture(scope="module")
def paper_system():
    problem = compile_request(paper_request())
    system = problem.system
    q0 = start_configuration(system, problem.q0)
    return problem.request, system, [q0[:7], q0[7:]]


def test_circuit_matrix_is_eq_19(paper_system) -> None:
    _, system, _ = paper_system
    b = system.graph.circuit_matrix()
    expected = np.array([[1] * 7 + [-1] * 6 + [0] * 7 + [0] * 6,
                         [0] * 7 + [1] * 6 + [-1] * 7 + [-1] * 6], dtype=float)
    assert np.array_equal(b, expected)
    assert [e.name for e in system.graph.edges] == ["R:left", "CV:object", "R:right", "CV:right"]


def _exact(a: np.ndarray, b: np.ndarray) -> bool:
    """Equal to rounding: ≤ 1e-12 relative to the larger entry."""
    return bool(np.abs(np.asarray(a) - np.asarray(b)).max() <= 1e-12 * max(1.0, np.abs(b).max()))


def test_network_matrix_is_eq_22_to_24(paper_system) -> None:
    _, system, q = paper_system
    snap = network_snapshot(system, q, 1.0)
    r1 = system.robots[0].screws_in_world(q[0])
    r2 = system.robots[1].screws_in_world(q[1])
    n = snap.network
    s_cv1 = -n[:6, 7:13]  # the first row holds −$_CV1
    s_cv2 = -n[6:, 20:26]
    z = np.zeros
    # eq. 22 block structure
    assert _exact(n[:6, :7], r1) and _exact(n[:6, 13:], z((6, 13)))
    assert _exact(n[6:, :7], z((6, 7))) and _exact(n[6:, 7:13], s_cv1)
    assert _exact(n[6:, 13:20], -r2)
    # the object chain is the 3P3R of Table 2: prismatic x, y, z first
    assert _exact(s_cv1[:, :3], np.vstack([z((3, 3)), np.eye(3)]))
    assert np.linalg.matrix_rank(s_cv2) == 6
    # eq. 23–24
    assert _exact(snap.secondary_matrix, np.block([[r1, z((6, 7))], [z((6, 7)), -r2]]))
    assert _exact(snap.primary_matrix, np.block([[-s_cv1, z((6, 6))], [s_cv1, -s_cv2]]))
    # eq. 21: N = [D diag(B_1); D diag(B_2)] from the graph's circuit matrix
    d = np.hstack([r1, s_cv1, r2, s_cv2])
    assert _exact(n, np.vstack([d * snap.circuit_matrix[0], d * snap.circuit_matrix[1]]))


def test_primary_speeds_are_eq_28(paper_system) -> None:
    """q̇_p = [ṡ(t); 0; 0; 0; 0 … 0]: the part's sine rate, the second chain still."""
    _, system, q = paper_system
    for t in (0.0, 1.0, 2.5):
        snap = network_snapshot(system, q, t)
        expected = np.zeros(12)
        expected[0] = -0.1 * math.cos(t)
        expected[1] = 0.01
        assert np.allclose(snap.primary_speeds, expected, atol=2e-6)


@pytest.mark.parametrize("t", [0.0, 1.3, 4.0])
def test_planner_equality_is_the_network(paper_system, t: float) -> None:
    """The planner's step equality is the Kirchhoff–Davies ``N_s q̇_s = −N_p q̇_p``:
    its ``A`` is ``N_s`` (eq. 24) and, for a step whose target moves each tool by the
    twist the primary speeds prescribe, its ``b`` is ``−N_p q̇_p``, both to rounding; its
    pseudo-inverse solution is then eq. 26 exactly."""
    _, system, q = paper_system
    problem = compile_request(paper_request())
    planner = planner_of(problem)
    snap = network_snapshot(system, q, t)
    rhs = -snap.primary_matrix @ snap.primary_speeds
    tools, screws, _ = planner.group.kinematics(np.concatenate(q))
    h = 0.01
    targets = np.stack([exp6(h * circ.sign * rhs[6 * r: 6 * r + 6]) @ tools[circ.robot]
                        for r, circ in enumerate(system.circuits)])
    a, b = planner.equality(screws, tools, targets, h, np.zeros(0), {}, [], None)
    assert _exact(a, snap.secondary_matrix)
    assert _exact(b, rhs)
    x, _ = pinv_speeds(a, b)
    eq26 = snap.secondary_matrix.T @ np.linalg.solve(
        snap.secondary_matrix @ snap.secondary_matrix.T, rhs)
    assert _exact(x, eq26)


def test_tree_is_virtual_and_each_circuit_holds_one_robot(paper_system) -> None:
    _, system, _ = paper_system
    assert all(system.graph.edges[i].virtual for i in system.graph.tree)
    assert [c.robot for c in system.circuits] == [0, 1]


def test_three_robots_give_three_circuits() -> None:
    system = compile_request(three_robot_request()).system
    assert system.graph.n_circuits == 3
    b = system.graph.incidence
    assert b.shape == (3, 6)
    # each further robot's circuit runs through the object chain and its own grasp chain
    assert np.array_equal(np.abs(b[2]), [0, 1, 0, 0, 1, 1])


def test_planar_system_uses_three_rows() -> None:
    system = compile_request(planar_bar_request(True)).system
    assert system.lam == 3 and system.planar and system.n_free == 1


@pytest.mark.parametrize(("mutate", "field"), [
    (lambda r: r["task"]["grasps"][0].update(robot="nobody"), "task.grasps[0].robot"),
    (lambda r: r["task"]["grasps"].pop(), "robots[1].name"),
    (lambda r: r["task"]["grasps"][1].update(robot="left"), "task.grasps[1].robot"),
    (lambda r: r["task"]["virtual_chain"].update(type="PPR"), "task.virtual_chain.type"),
    (lambda r: r["task"]["virtual_chain"].update(free=["Sx"]), "task.virtual_chain.free"),
])
def test_inconsistent_tasks_name_the_field(mutate, field: str) -> None:
    req = paper_request()
    mutate(req)
    with pytest.raises(RequestError) as info:
        compile_request(req)
    assert info.value.field == field


def test_spatial_chain_on_planar_system_is_refused() -> None:
    req = planar_bar_request(False)
    req["task"]["virtual_chain"]["type"] = "3P3R"
    with pytest.raises(RequestError) as info:
        compile_request(req)
    assert info.value.field == "task.virtual_chain.type"


def test_non_planar_joint_on_planar_system_is_refused() -> None:
    req = planar_bar_request(False)
    req["robots"][0]["joints"][1]["axis"] = [1, 0, 0]
    with pytest.raises(RequestError) as info:
        compile_request(req)
    assert info.value.field == "robots[0].joints[1].axis"
