"""Kirchhoff–Davies networks: coupling graph, circuits, circuit matrix ``B`` and network ``N``.

The coupling graph has the bodies as nodes and the couplings as edges: robot chains,
virtual chains and rigid attachments. Each edge runs from a *tail* body to a *head* body
and carries ``dof`` joints, whose current screws (world frame, ``[ω; v_O]``) form its
block of ``D``. The **circuit law** (Davies' version of Kirchhoff's mesh rule) says that
around every closed circuit the relative twists add to zero; for ``c`` independent
circuits and screw-system order ``λ`` this is ``N q̇ = 0`` with (the paper's eq. 21)::

    N = [ D diag(B_1) ; D diag(B_2) ; … ; D diag(B_c) ]          (λc × Σ dof)

where ``B_b`` is row ``b`` of the circuit matrix expanded to one entry per joint (the
paper's eq. 19, ``[1]_{1×7}`` etc.). Independent circuits are the fundamental cycles
of a spanning tree: each edge left out of the tree (a *chord*) closes one circuit.
The tree is grown over the edges in a priority order (by default virtual chains first,
so that every real chain becomes a chord and closes a circuit of its own, as in the
paper's Figure 4). Each row is oriented so that its first non-zero entry is +1.

Splitting the columns into primary (prescribed) and secondary (unknown) joints gives
the paper's eq. 14, ``N_s q̇_s = −N_p q̇_p``.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from kdqp.se3 import Array


@dataclass(frozen=True)
class Edge:
    """A coupling between two bodies.

    Attributes:
        name: Unique label.
        tail: Name of the body it starts from.
        head: Name of the body it moves.
        dof: Number of joints (0 for a rigid attachment).
        virtual: Whether it is a virtual chain (grows the spanning tree first).
    """

    name: str
    tail: str
    head: str
    dof: int
    virtual: bool = False


class CouplingGraph:
    """Bodies and couplings of a system, with its independent circuits.

    Args:
        edges: The couplings; their order is the column order of ``B`` and ``N``.
        ground: Name of the fixed body (the tree's root).
        tree_priority: Edge names in the order they should join the spanning tree;
            default: virtual edges first, then the others, each in edge order.

    Raises:
        ValueError: duplicate edge names, a ``tree_priority`` name that is unknown or
            repeated, or a body not connected to the ground.
    """

    def __init__(self, edges: Sequence[Edge], ground: str = "ground",
                 tree_priority: Sequence[str] | None = None) -> None:
        self.edges = list(edges)
        names = [e.name for e in self.edges]
        if len(set(names)) != len(names):
            raise ValueError("edge names must be unique")
        self.ground = ground
        nodes: list[str] = [ground]
        for e in self.edges:
            for n in (e.tail, e.head):
                if n not in nodes:
                    nodes.append(n)
        self.nodes = nodes
        index = {n: i for i, n in enumerate(names)}
        if tree_priority is None:
            order = [i for i, e in enumerate(self.edges) if e.virtual]
            order += [i for i, e in enumerate(self.edges) if not e.virtual]
        else:
            unknown = [n for n in tree_priority if n not in index]
            if unknown or len(set(tree_priority)) != len(tree_priority):
                raise ValueError(f"tree_priority must name distinct edges; unknown: {unknown}")
            order = [index[n] for n in tree_priority]
            order += [i for i in range(len(self.edges)) if i not in order]
        parent = {n: n for n in nodes}

        def find(n: str) -> str:
            while parent[n] != n:
                parent[n] = parent[parent[n]]
                n = parent[n]
            return n

        self.tree: list[int] = []
        self.chords: list[int] = []
        for i in order:
            e = self.edges[i]
            a, b = find(e.tail), find(e.head)
            if a == b:
                self.chords.append(i)
            else:
                parent[a] = b
                self.tree.append(i)
        roots = {find(n) for n in nodes}
        if len(roots) != 1:
            raise ValueError("every body must be connected to the ground")
        self.chords.sort()
        self.incidence = self._circuits()

    @property
    def n_circuits(self) -> int:
        """Number of independent circuits ``c = E − V + 1``."""
        return len(self.chords)

    def _tree_path(self, start: str, goal: str) -> list[tuple[int, int]]:
        """Tree edges (index, ±1 direction of travel) from ``start`` to ``goal``."""
        adjacency: dict[str, list[tuple[str, int, int]]] = {n: [] for n in self.nodes}
        for i in self.tree:
            e = self.edges[i]
            adjacency[e.tail].append((e.head, i, +1))
            adjacency[e.head].append((e.tail, i, -1))
        previous: dict[str, tuple[str, int, int] | None] = {start: None}
        queue = [start]
        while queue:
            n = queue.pop(0)
            for m, i, d in adjacency[n]:
                if m not in previous:
                    previous[m] = (n, i, d)
                    queue.append(m)
        path: list[tuple[int, int]] = []
        node = goal
        while previous[node] is not None:
            prev = previous[node]
            assert prev is not None
            path.append((prev[1], prev[2]))
            node = prev[0]
        return path[::-1]

    def _circuits(self) -> Array:
        rows = []
        for c in self.chords:
            e = self.edges[c]
            row = np.zeros(len(self.edges))
            row[c] = 1.0
            # chord tail → head, then back from head to tail through the tree
            for i, d in self._tree_path(e.head, e.tail):
                row[i] += d
            nz = np.flatnonzero(row)
            if row[nz[0]] < 0:
                row = 0.0 - row
            rows.append(row)
        return np.array(rows).reshape(len(rows), len(self.edges))

    def circuit_edges(self, circuit: int) -> list[tuple[int, float]]:
        """Edges of a circuit with their signs (``B`` row entries), in edge order."""
        row = self.incidence[circuit]
        return [(int(i), float(row[i])) for i in np.flatnonzero(row)]

    def circuit_matrix(self) -> Array:
        """``B`` expanded to one column per joint (the paper's eq. 19): c × Σ dof."""
        return np.repeat(self.incidence, [e.dof for e in self.edges], axis=1)

    def network_matrix(self, screws: Sequence[Array]) -> Array:
        """Network matrix ``N = [D diag(B_b)]_b`` (the paper's eq. 21–22).

        Args:
            screws: Per edge, its current joint screws (λ×dof), in edge order;
                together they form ``D``.

        Returns:
            ``N``, (λ c) × Σ dof.
        """
        d = np.hstack([np.asarray(s, dtype=float) for s in screws])
        b = self.circuit_matrix()
        if not self.n_circuits:  # a tree: no circuit, no constraint row
            return np.zeros((0, d.shape[1]))
        return np.vstack([d * b[r] for r in range(self.n_circuits)])

    def joint_slices(self) -> list[slice]:
        """Column slice of every edge in ``N``."""
        out, start = [], 0
        for e in self.edges:
            out.append(slice(start, start + e.dof))
            start += e.dof
        return out


def split(network: Array, primary: Array) -> tuple[Array, Array]:
    """Columns of ``N`` split into secondary and primary (the paper's eq. 12).

    Args:
        network: ``N`` (rows × n).
        primary: Boolean mask (n,) of the primary (prescribed) joints.

    Returns:
        ``(N_s, N_p)``.
    """
    mask = np.asarray(primary, dtype=bool)
    return network[:, ~mask], network[:, mask]


def pinv_speeds(n_s: Array, rhs: Array, damping: float = 0.0) -> tuple[Array, float]:
    """Minimum-norm secondary speeds (the paper's eq. 26).

    Computes ``q̇_s = N_sᵀ (N_s N_sᵀ + λ² I)⁻¹ rhs`` with ``rhs = −N_p q̇_p``; with
    ``λ = 0`` it is exactly eq. 26.

    Args:
        n_s: ``N_s`` (m × n), full row rank.
        rhs: Right-hand side (m,).
        damping: Damping λ for near-singular ``N_s``.

    Returns:
        ``(q̇_s, cond)``: the speeds and the condition number of ``N_s N_sᵀ``.
    """
    gram = n_s @ n_s.T
    # One symmetric eigendecomposition gives both the solve and the condition number.
    values, vectors = np.linalg.eigh(gram)
    smallest = float(values[0])
    cond = float(values[-1] / max(smallest, 1e-300))  # finite: it goes into JSON
    if damping == 0.0 and not smallest > 1e-14 * max(float(values[-1]), 1e-300):
        raise np.linalg.LinAlgError("N_s N_sᵀ is singular")
    inv = 1.0 / (values + damping**2)
    return n_s.T @ (vectors @ (inv * (vectors.T @ rhs))), cond
