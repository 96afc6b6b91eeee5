"""Unit tests of :mod:`kdqp.network`: circuits, the circuit matrix B, the network N, eq. 26."""

from __future__ import annotations

import numpy as np
import pytest

from kdqp.network import CouplingGraph, Edge, pinv_speeds, split

PAPER_EDGES = [
    Edge("R1", "ground", "t1", 7),
    Edge("CV1", "ground", "t1", 6, virtual=True),
    Edge("R2", "ground", "t2", 7),
    Edge("CV2", "t2", "t1", 6, virtual=True),
]


def incidence_matrix(graph: CouplingGraph) -> np.ndarray:
    """Node × edge incidence: −1 at the tail, +1 at the head."""
    a = np.zeros((len(graph.nodes), len(graph.edges)))
    for k, e in enumerate(graph.edges):
        a[graph.nodes.index(e.tail), k] -= 1.0
        a[graph.nodes.index(e.head), k] += 1.0
    return a


def consistent_speeds(graph: CouplingGraph, blocks: list[np.ndarray],
                      rng: np.random.Generator) -> np.ndarray:
    """Joint speeds of every edge reproducing head-minus-tail twists of random body twists."""
    twist = {n: (np.zeros(6) if n == graph.ground else rng.normal(size=6)) for n in graph.nodes}
    out = []
    for e, d in zip(graph.edges, blocks, strict=True):
        rel = twist[e.head] - twist[e.tail]
        qd, *_ = np.linalg.lstsq(d, rel, rcond=None)
        np.testing.assert_allclose(d @ qd, rel, atol=1e-10)  # dof ≥ 6, full rank
        out.append(qd)
    return np.concatenate(out) if out else np.zeros(0)


# -- the paper's two-robot graph (Figure 4) --------------------------------------------------
def test_paper_graph_circuit_matrix_is_eq_19():
    g = CouplingGraph(PAPER_EDGES)
    assert g.n_circuits == 2
    np.testing.assert_array_equal(g.incidence, [[1, -1, 0, 0], [0, 1, -1, -1]])
    expected = np.block([
        [np.ones((1, 7)), -np.ones((1, 6)), np.zeros((1, 7)), np.zeros((1, 6))],
        [np.zeros((1, 7)), np.ones((1, 6)), -np.ones((1, 7)), -np.ones((1, 6))],
    ])
    np.testing.assert_array_equal(g.circuit_matrix(), expected)
    assert g.circuit_edges(0) == [(0, 1.0), (1, -1.0)]
    assert g.circuit_edges(1) == [(1, 1.0), (2, -1.0), (3, -1.0)]
    assert [s.start for s in g.joint_slices()] == [0, 7, 13, 20]
    assert [s.stop for s in g.joint_slices()] == [7, 13, 20, 26]


def test_paper_network_matrix_is_eq_22_and_split_is_eq_23_24():
    rng = np.random.default_rng(0)
    r1, cv1, r2, cv2 = (rng.normal(size=(6, k)) for k in (7, 6, 7, 6))
    g = CouplingGraph(PAPER_EDGES)
    n = g.network_matrix([r1, cv1, r2, cv2])
    z = np.zeros
    eq22 = np.block([[r1, -cv1, z((6, 7)), z((6, 6))],
                     [z((6, 7)), cv1, -r2, -cv2]])
    np.testing.assert_array_equal(n, eq22)
    primary = np.zeros(26, dtype=bool)
    primary[7:13] = primary[20:26] = True  # the virtual chains carry the prescribed speeds
    n_s, n_p = split(n, primary)
    np.testing.assert_array_equal(n_p, np.block([[-cv1, z((6, 6))], [cv1, -cv2]]))  # eq. 23
    np.testing.assert_array_equal(n_s, np.block([[r1, z((6, 7))], [z((6, 7)), -r2]]))  # eq. 24
    assert n_s.shape == (12, 14)


def test_paper_graph_tree_and_chords():
    g = CouplingGraph(PAPER_EDGES)
    # Virtual chains grow the tree, both robots close circuits (the paper's Figure 4).
    assert sorted(g.tree) == [1, 3]
    assert g.chords == [0, 2]


def test_tree_priority_changes_the_circuit_basis_not_the_cycle_space():
    g = CouplingGraph(PAPER_EDGES, tree_priority=["R1", "R2"])
    assert g.chords == [1, 3]
    a = incidence_matrix(g)
    np.testing.assert_array_equal(a @ g.incidence.T, 0.0)
    # Same cycle space as the default basis.
    default = CouplingGraph(PAPER_EDGES).incidence
    assert np.linalg.matrix_rank(np.vstack([default, g.incidence])) == 2


def test_three_robot_carry_graph():
    edges = [Edge("R1", "ground", "t1", 7), Edge("CV1", "ground", "t1", 6, True),
             Edge("R2", "ground", "t2", 7), Edge("CV2", "t2", "t1", 6, True),
             Edge("R3", "ground", "t3", 6), Edge("CV3", "t3", "t1", 6, True)]
    g = CouplingGraph(edges)
    assert g.n_circuits == len(edges) - len(g.nodes) + 1 == 3
    # Each robot closes its circuit through the object chain and its own tie (by hand:
    # ground →CV1→ t1 →(CV3 reversed)→ t3 →(R3 reversed)→ ground).
    np.testing.assert_array_equal(g.incidence, [[1, -1, 0, 0, 0, 0],
                                                [0, 1, -1, -1, 0, 0],
                                                [0, 1, 0, 0, -1, -1]])
    rng = np.random.default_rng(1)
    blocks = [rng.normal(size=(6, e.dof)) for e in edges]
    qd = consistent_speeds(g, blocks, rng)
    np.testing.assert_allclose(g.network_matrix(blocks) @ qd, 0.0, atol=1e-10)


def random_connected_graph(rng: np.random.Generator, n_nodes: int, n_extra: int,
                           rigid: bool = False) -> list[Edge]:
    nodes = ["ground"] + [f"b{i}" for i in range(1, n_nodes)]
    edges = []
    for i in range(1, n_nodes):  # a random tree first, in random directions
        j = int(rng.integers(0, i))
        a, b = (nodes[j], nodes[i]) if rng.random() < 0.5 else (nodes[i], nodes[j])
        edges.append((a, b))
    for _ in range(n_extra):
        i, j = rng.choice(n_nodes, 2, replace=False)
        edges.append((nodes[i], nodes[j]))
    order = rng.permutation(len(edges))
    out = []
    for k, idx in enumerate(order):
        a, b = edges[idx]
        out.append(Edge(f"e{k}", a, b, int(rng.integers(6, 9)), virtual=bool(rng.random() < 0.3)))
    return out


@pytest.mark.parametrize("seed", range(8))
def test_generic_graph_circuits(seed):
    rng = np.random.default_rng(seed)
    edges = random_connected_graph(rng, int(rng.integers(2, 7)), int(rng.integers(1, 5)))
    g = CouplingGraph(edges)
    c = len(edges) - len(g.nodes) + 1
    assert g.n_circuits == c
    b = g.incidence
    assert b.shape == (c, len(edges))
    assert set(np.unique(b)) <= {-1.0, 0.0, 1.0}
    # Every row is a closed circuit (in the cycle space), the rows are independent, and
    # each chord appears in exactly one row (fundamental cycles).
    np.testing.assert_array_equal(incidence_matrix(g) @ b.T, 0.0)
    assert np.linalg.matrix_rank(b) == c
    np.testing.assert_array_equal(np.abs(b[:, g.chords]), np.eye(c))
    for row in b:
        assert row[np.flatnonzero(row)[0]] == 1.0
    assert sorted(g.tree + g.chords) == list(range(len(edges)))
    # Kirchhoff–Davies: consistent relative twists sum to zero around every circuit.
    blocks = [rng.normal(size=(6, e.dof)) for e in edges]
    qd = consistent_speeds(g, blocks, rng)
    n = g.network_matrix(blocks)
    assert n.shape == (6 * c, sum(e.dof for e in edges))
    np.testing.assert_allclose(n @ qd, 0.0, atol=1e-9)
    # ... and a generic speed vector does not.
    assert np.abs(n @ rng.normal(size=qd.size)).max() > 1e-3


def test_rigid_attachment_edge_has_no_columns():
    edges = [Edge("R1", "ground", "t1", 6), Edge("weld", "t1", "part", 0),
             Edge("CV", "ground", "part", 6, virtual=True)]
    g = CouplingGraph(edges)
    assert g.n_circuits == 1
    assert g.circuit_matrix().shape == (1, 12)
    rng = np.random.default_rng(3)
    d1, dcv = rng.normal(size=(6, 6)), rng.normal(size=(6, 6))
    n = g.network_matrix([d1, np.zeros((6, 0)), dcv])
    # The part and t1 move together: R1 and CV reproduce the same twist.
    twist = rng.normal(size=6)
    qd = np.concatenate([np.linalg.solve(d1, twist), np.linalg.solve(dcv, twist)])
    np.testing.assert_allclose(n @ qd, 0.0, atol=1e-10)


def test_tree_graph_has_no_circuits():
    g = CouplingGraph([Edge("R1", "ground", "t1", 6), Edge("R2", "t1", "t2", 6)])
    assert g.n_circuits == 0
    assert g.circuit_matrix().shape == (0, 12)
    assert g.network_matrix([np.ones((6, 6)), np.ones((6, 6))]).shape == (0, 12)


def test_disconnected_graph_raises():
    with pytest.raises(ValueError, match="connected"):
        CouplingGraph([Edge("R1", "ground", "t1", 6), Edge("R2", "a", "b", 6),
                       Edge("R3", "b", "a", 6)])


@pytest.mark.parametrize("priority", [["nope"], ["CV1", "CV1"]])
def test_bad_tree_priority_raises(priority):
    # A repeated name would put one edge both in the tree and among the chords.
    with pytest.raises(ValueError, match="tree_priority"):
        CouplingGraph(PAPER_EDGES, tree_priority=priority)


def test_duplicate_edge_names_raise():
    with pytest.raises(ValueError, match="unique"):
        CouplingGraph([Edge("R", "ground", "t1", 6), Edge("R", "ground", "t1", 6)])


# -- eq. 26 ------------------------------------------------------------------------------
def test_pinv_speeds_is_eq_26_and_min_norm_lstsq():
    rng = np.random.default_rng(4)
    n_s, n_p = rng.normal(size=(12, 14)), rng.normal(size=(12, 12))
    qd_p = rng.normal(size=12)
    qd_s, cond = pinv_speeds(n_s, -n_p @ qd_p)
    eq26 = -n_s.T @ np.linalg.inv(n_s @ n_s.T) @ n_p @ qd_p
    np.testing.assert_allclose(qd_s, eq26, atol=1e-12)
    lstsq, *_ = np.linalg.lstsq(n_s, -n_p @ qd_p, rcond=None)
    np.testing.assert_allclose(qd_s, lstsq, atol=1e-12)
    np.testing.assert_allclose(n_s @ qd_s + n_p @ qd_p, 0.0, atol=1e-12)
    # Minimum norm: adding any null-space motion only increases the norm.
    null = np.linalg.svd(n_s)[2][12:]
    for v in null:
        assert np.linalg.norm(qd_s + 0.1 * v) > np.linalg.norm(qd_s)
    assert cond == pytest.approx(np.linalg.cond(n_s @ n_s.T))
    assert cond == pytest.approx(np.linalg.cond(n_s) ** 2, rel=1e-8)


def test_pinv_damping_is_tikhonov():
    rng = np.random.default_rng(5)
    n_s, rhs = rng.normal(size=(6, 8)), rng.normal(size=6)
    exact, _ = pinv_speeds(n_s, rhs)
    norms, residuals = [], []
    for lam in (1e-3, 0.1, 1.0, 10.0):
        x, cond = pinv_speeds(n_s, rhs, damping=lam)
        # argmin ‖N x − rhs‖² + λ²‖x‖², as the stacked least-squares problem.
        ref, *_ = np.linalg.lstsq(np.vstack([n_s, lam * np.eye(8)]),
                                  np.concatenate([rhs, np.zeros(8)]), rcond=None)
        np.testing.assert_allclose(x, ref, atol=1e-12)
        assert cond == pytest.approx(np.linalg.cond(n_s @ n_s.T))  # undamped figure
        norms.append(np.linalg.norm(x))
        residuals.append(np.linalg.norm(n_s @ x - rhs))
    assert norms == sorted(norms, reverse=True)
    assert residuals == sorted(residuals)
    np.testing.assert_allclose(pinv_speeds(n_s, rhs, damping=1e-9)[0], exact, atol=1e-9)


def test_pinv_damping_handles_a_singular_network():
    rng = np.random.default_rng(6)
    n_s = rng.normal(size=(6, 8))
    n_s[5] = n_s[4]  # rank 5
    rhs = rng.normal(size=6)
    x, cond = pinv_speeds(n_s, rhs, damping=1e-2)
    assert np.all(np.isfinite(x))
    assert cond > 1e12
    assert np.linalg.norm(x) < 1e3
