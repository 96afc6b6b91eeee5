"""System construction: the paper's network structure (eq. 19–25) and the coupling graph."""

from __future__ import annotations

import math

import numpy as np
import pytest

import kdqp
from kdqp.compile import compile_request
from kdqp.errors import RequestError
from kdqp.network import pinv_speeds
from kdqp.paper import paper_request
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


def test_network_matrix_is_eq_22_to_24(paper_system) -> None:
    _, system, q = paper_system
    snap = network_snapshot(system, q, 1.0)
    r1 = system.robots[0].screws_in_world(q[0])
    r2 = system.robots[1].screws_in_world(q[1])
    n = snap.network
    s_cv1 = -n[:6, 7:13]  # the first row holds −$_CV1
    s_cv2 = -n[6:, 20:26]
    # eq. 22 block structure
    assert np.allclose(n[:6, :7], r1) and np.allclose(n[:6, 13:], 0.0)
    assert np.allclose(n[6:, :7], 0.0) and np.allclose(n[6:, 7:13], s_cv1)
    assert np.allclose(n[6:, 13:20], -r2)
    # the object chain is the 3P3R of Table 2: prismatic x, y, z first
    assert np.allclose(s_cv1[:, :3], np.vstack([np.zeros((3, 3)), np.eye(3)]))
    assert np.linalg.matrix_rank(s_cv2) == 6
    # eq. 23–24
    assert np.allclose(snap.secondary_matrix, np.block([[r1, np.zeros((6, 7))],
                                                        [np.zeros((6, 7)), -r2]]))
    assert np.allclose(snap.primary_matrix, np.block([[-s_cv1, np.zeros((6, 6))],
                                                      [s_cv1, -s_cv2]]))


def test_primary_speeds_are_eq_28(paper_system) -> None:
    """q̇_p = [ṡ(t); 0; 0; 0; 0 … 0]: the part's sine rate, the second chain still."""
    _, system, q = paper_system
    for t in (0.0, 1.0, 2.5):
        snap = network_snapshot(system, q, t)
        expected = np.zeros(12)
        expected[0] = -0.1 * math.cos(t)
        expected[1] = 0.01
        assert np.allclose(snap.primary_speeds, expected, atol=2e-6)


def test_pinv_step_matches_eq_26(paper_system) -> None:
    """The planner's first pinv step is eq. 26 on the paper's matrices (to O(dt))."""
    _, system, q = paper_system
    snap = network_snapshot(system, q, 0.0)
    qs, _ = pinv_speeds(snap.secondary_matrix, -snap.primary_matrix @ snap.primary_speeds)
    res = kdqp.plan(paper_request(method="pinv", dt=0.001))
    first = np.concatenate([np.asarray(r.qd)[0] for r in res.robots])
    assert np.abs(qs - first).max() < 2e-3 * np.abs(qs).max()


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
