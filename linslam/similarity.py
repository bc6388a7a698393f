"""The seed's linear system: similar-triangle constraints as complex equations (§2.1-§2.4, §4.3).

Unknowns are, for every coincident set `g` of the reduced graph, its position `p_g` and its
virtual node `v_g` (complex numbers `x + iy`), stacked `[p_0, v_0, p_1, v_1, ...]`. A set's
virtual node lies at unit distance from it towards its predecessor (set 0: towards set 1);
in the set's own frame it is the unit vector `u_g = t_g,prev / |t_g,prev|` (§2.2).

Every constraint `T_ab` between two sets gives one equation at each end (DESIGN.md, the
Process 1 reading):

    p_b - p_a = ω_a (v_a - p_a),   ω_a = t_ab / u_a

weighted by `1 / (σ²_ab + σ²_av)` (§4.3). GPS adds triangle rows `p_k - p_i = ω (p_j - p_i)`
among positions only (§4.2). Anchoring `p_0 = 0` and `p_1 = x` (§2.4, §3), the weighted
least-squares solution is linear in `x`: `p = x φ`.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import scipy.sparse as sp
from numpy.typing import NDArray

from linslam.errors import GraphError, format_node_list
from linslam.sparse import Ordering, SparseCholesky
from linslam.structure import ReducedGraph


def _complex(xy: NDArray[np.float64]) -> NDArray[np.complex128]:
    return xy[..., 0] + 1j * xy[..., 1]


@dataclass(frozen=True)
class Triangles:
    """Extra similar-triangle rows among set positions: `p_k - p_i = ω (p_j - p_i)`.

    All arrays are `(T,)`: set indices `i, j, k`, complex `omega`, and `weight` (1/σ²).
    """

    i: NDArray[np.intp]
    j: NDArray[np.intp]
    k: NDArray[np.intp]
    omega: NDArray[np.complex128]
    weight: NDArray[np.float64]

    @staticmethod
    def empty() -> Triangles:
        z = np.zeros(0, dtype=np.intp)
        return Triangles(z, z, z, np.zeros(0, complex), np.zeros(0))

    def __len__(self) -> int:
        return len(self.i)


@dataclass(frozen=True)
class SimilaritySystem:
    """`L p = 0` with one weight per row. `L` is `(R, 2G)` complex, columns `[p_g, v_g]`."""

    L: sp.csr_matrix
    weight: NDArray[np.float64]
    num_groups: int
    #: `L` as `build_similarity_system` lays it out: three entries a row, a constraint's
    #: row as `[p_other, p_self, v_self]`, a triangle's as `[p_k, p_i, p_j]` (fast paths).
    canonical: bool = False


def virtual_directions(
    reduced: ReducedGraph, node_ids: NDArray[np.int64]
) -> tuple[NDArray, NDArray]:
    """Unit direction `u_g` of every set's virtual node in its own frame, and its variance.

    Raises:
        GraphError: a set's predecessor coincides with it (zero-length defining constraint):
            the virtual node, hence the graph, is not localizable (§2.4).
    """
    G = reduced.num_groups
    u = np.ones(G, dtype=complex)
    var_v = np.zeros(G)
    if G == 1:
        return u, var_v
    e = reduced.parent_edge
    t_ab = _complex(reduced.T_ab[e, :2])
    # Read the defining constraint from set g's end: t_ba = -R_ab⁻¹ t_ab when g is its `b` end.
    at_b = reduced.edge_b[e] == np.arange(G)
    t = np.where(at_b, -t_ab * np.exp(-1j * reduced.T_ab[e, 2]), t_ab)
    length = np.abs(t)
    flat = np.flatnonzero(length == 0.0)
    if len(flat):
        nodes = node_ids[reduced.first_member[flat]]
        raise GraphError(
            f"keyframes {format_node_list(nodes)} coincide exactly with their predecessors, so "
            "their virtual nodes are not localizable (seed §2.4); merge coincident keyframes "
            "with a positive eps",
            nodes,
        )
    u = t / length
    var_v = reduced.variance[e]
    return u, var_v


def build_similarity_system(
    reduced: ReducedGraph, node_ids: NDArray[np.int64], triangles: Triangles | None = None
) -> SimilaritySystem:
    """Assemble `L` vectorised: two rows per constraint between sets, one per triangle."""
    G = reduced.num_groups
    u, var_v = virtual_directions(reduced, node_ids)
    inter = np.flatnonzero(reduced.inter)
    a, b = reduced.edge_a[inter], reduced.edge_b[inter]
    T = reduced.T_ab[inter]
    t_ab = _complex(T[:, :2])
    t_ba = -t_ab * np.exp(-1j * T[:, 2])
    var_e = reduced.variance[inter]

    # Row at end `s` (self) towards `o` (other): p_o - p_s - ω (v_s - p_s) = 0.
    self_ = np.concatenate([a, b])
    other = np.concatenate([b, a])
    omega = np.concatenate([t_ab, t_ba]) / u[self_]
    weight = 1.0 / (np.concatenate([var_e, var_e]) + var_v[self_])
    rows_p = [2 * other, 2 * self_, 2 * self_ + 1]
    vals_p = [np.ones_like(omega), omega - 1.0, -omega]

    if triangles is not None and len(triangles):
        # p_k - p_i - ω (p_j - p_i) = 0
        rows_p = [
            np.concatenate([c, d])
            for c, d in zip(
                rows_p, [2 * triangles.k, 2 * triangles.i, 2 * triangles.j], strict=True
            )
        ]
        om = triangles.omega
        vals_p = [
            np.concatenate([c, d])
            for c, d in zip(vals_p, [np.ones_like(om), om - 1.0, -om], strict=True)
        ]
        weight = np.concatenate([weight, triangles.weight])

    R = len(weight)
    # Three distinct columns a row: the compressed rows are laid out directly, no sort.
    indices = np.column_stack(rows_p).ravel()
    data = np.column_stack(vals_p).ravel()
    L = sp.csr_matrix((data, indices, np.arange(0, 3 * R + 1, 3)), shape=(R, 2 * G))
    return SimilaritySystem(L=L, weight=weight, num_groups=G, canonical=True)


def solve_shape(system: SimilaritySystem, ordering: Ordering = "amd") -> NDArray[np.complex128]:
    """Set positions `φ` for the anchors `p_0 = 0`, `p_1 = 1` (so `p = x φ`, §3).

    The free unknowns minimise `Σ w |L p|²` (§4.3's weighted solution). Each virtual node
    `v_g` appears only in the rows its own set writes, so its block of the normal matrix is
    diagonal: the virtual nodes are eliminated before factoring (`schur_normal_matrix`) and
    only the positions are factored, half the unknowns. Exact: the same minimiser.
    """
    G = system.num_groups
    if G <= 2:
        return np.arange(G, dtype=complex)  # only the anchors 0 and 1
    rows, cols, values = schur_normal_matrix(system)
    # Anchors p_0 = 0 and p_1 = 1 are the first two columns: the free part is S[2:, 2:] and
    # its right-hand side -S[2:, 1] (p_0 contributes nothing).
    free = (rows >= 2) & (cols >= 2)
    anchor = (cols == 1) & (rows >= 2)
    rhs = -np.bincount(rows[anchor] - 2, values[anchor].real, G - 2) - 1j * np.bincount(
        rows[anchor] - 2, values[anchor].imag, G - 2
    )
    factor = SparseCholesky(
        rows[free] - 2, cols[free] - 2, values[free], G - 2, "similarity (seed §2)",
        ordering=ordering,
    )  # fmt: skip
    phi = np.empty(G, dtype=complex)
    phi[0], phi[1] = 0.0, 1.0
    phi[2:] = factor.solve(rhs)
    return phi


def schur_normal_matrix(
    system: SimilaritySystem,
) -> tuple[NDArray[np.intp], NDArray[np.intp], NDArray[np.complex128]]:
    """Lower-triangle triplets `(row ≥ col)` of the positions' normal matrix once the virtual
    nodes are eliminated: `S = N_pp - N_pv D⁻¹ N_vp`, `D = diag(N_vv)`.

    `N = Lᴴ W L` over `[p, v]`. A row of `L` holds at most one virtual node (its owner's, or
    none for a GPS triangle), so `N_vv` is diagonal and positive (every set owns the row of
    its defining constraint, whose ω is not 0). Eliminating `v_g` joins `p_g` and all its
    neighbours: the pattern of `S` is the graph's two-hop neighbourhood, of about as many
    non-zeros in `L` as the full system, with half the unknowns and none of the work on `v`.
    """
    if system.canonical:
        return _schur_from_rows(system)
    G = system.num_groups
    L = system.L.tocoo()
    w = system.weight
    is_v = L.col % 2 == 1
    # Split every row into its virtual-node coefficient (a scalar per row) and its positions.
    coef_v = np.zeros(L.shape[0], dtype=complex)
    owner = np.full(L.shape[0], -1, dtype=np.intp)
    coef_v[L.row[is_v]] = L.data[is_v]
    owner[L.row[is_v]] = L.col[is_v] // 2
    pr, pc, pv = L.row[~is_v], L.col[~is_v] // 2, L.data[~is_v]
    Lp = sp.csr_matrix((pv, (pr, pc)), shape=(L.shape[0], G))  # duplicates summed
    WLp = sp.csr_matrix(Lp.multiply(w[:, None]))
    N_pp = (Lp.conj().T @ WLp).tocoo()
    has_v = owner >= 0
    D = np.bincount(owner[has_v], (w * np.abs(coef_v) ** 2)[has_v], G)
    # N_vp[g, :] = Σ over g's rows of w conj(c_v) Lp[row, :]
    B = (
        sp.csr_matrix(
            (w[has_v] * np.conj(coef_v[has_v]), (owner[has_v], np.flatnonzero(has_v))),
            shape=(G, L.shape[0]),
        )
        @ Lp
    )
    correction = (B.conj().T @ sp.diags(1.0 / D) @ B).tocoo()
    rows = np.concatenate([N_pp.row, correction.row])
    cols = np.concatenate([N_pp.col, correction.col])
    values = np.concatenate([N_pp.data, -correction.data])
    lower = rows >= cols
    return rows[lower], cols[lower], values[lower]


def _lower(j1, j2, value):
    """Triplets of `value` at `(j1, j2)` of a Hermitian matrix, moved to its lower triangle."""
    swap = j1 < j2
    return np.where(swap, j2, j1), np.where(swap, j1, j2), np.where(swap, np.conj(value), value)


def _schur_from_rows(
    system: SimilaritySystem,
) -> tuple[NDArray[np.intp], NDArray[np.intp], NDArray[np.complex128]]:
    """`schur_normal_matrix` for a canonical `L`, from its rows' three entries directly.

    `N_pp` gets each row's 2x2 (constraint) or 3x3 (triangle) outer product. Each set `g`'s
    virtual-node column of `N` is `b_g = Σ_rows w conj(c_v) a_p`, supported on `p_g` and the
    sets its rows reach; `b_g b_gᴴ / D_g` is subtracted pair by pair within each set's
    support (bounded by the degree, so O(Σ degree²) triplets in all).
    """
    G = system.num_groups
    R = system.L.shape[0]
    cols = system.L.indices.reshape(R, 3)  # int32 for scipy: the // 2 below stays small
    vals = system.L.data.reshape(R, 3)
    w = system.weight
    rows_out, cols_out, vals_out = [], [], []

    def add(j1, j2, value):
        r, c, v = _lower(j1, j2, value)
        rows_out.append(r)
        cols_out.append(c)
        vals_out.append(v)

    constraint = cols[:, 2] % 2 == 1  # the virtual node sits in the last slot
    # N_pp: the p-entries of every row (a constraint's first two slots, a triangle's three);
    # an off-diagonal pair gives one lower triplet (its mirror is the conjugate).
    for x in range(3):
        for y in range(x, 3):
            r = np.flatnonzero(~constraint) if y == 2 else slice(None)
            value = w[r] * np.conj(vals[r, x]) * vals[r, y]
            add(cols[r, x] // 2, cols[r, y] // 2, value)
    # The virtual nodes: D_g and b_g over {p_g} ∪ {p_other of g's rows}.
    r = np.flatnonzero(constraint)
    owner = cols[r, 2] // 2
    coef = w[r] * np.conj(vals[r, 2])
    D = np.bincount(owner, w[r] * np.abs(vals[r, 2]) ** 2, G)
    at_self = coef * vals[r, 1]
    b_self = np.bincount(owner, at_self.real, G) + 1j * np.bincount(owner, at_self.imag, G)
    has = np.flatnonzero(D > 0)
    group = np.concatenate([has, owner])
    index = np.concatenate([has, cols[r, 0] // 2])
    value = np.concatenate([b_self[has], coef * vals[r, 0]])
    order = np.argsort(group, kind="stable")
    group, index, value = group[order], index[order], value[order]
    inv_D = np.zeros(G)
    inv_D[has] = 1.0 / D[has]
    end = np.searchsorted(group, group, side="right")  # one past each entry's group
    scale = inv_D[group]
    add(index, index, -(np.abs(value) ** 2) * scale)
    first = np.arange(len(group))
    k = 1
    while True:
        first = first[first + k < end[first]]
        if not len(first):
            break
        second = first + k
        # conj(b[j1]) b[j2] at (j1, j2), and its conjugate at (j2, j1): one lower triplet,
        # or twice the real part when both land on the diagonal (parallel constraints).
        v = -np.conj(value[first]) * value[second] * scale[first]
        same = index[first] == index[second]
        v = np.where(same, 2.0 * v.real, v)
        add(index[first], index[second], v)
        k += 1
    return np.concatenate(rows_out), np.concatenate(cols_out), np.concatenate(vals_out)
