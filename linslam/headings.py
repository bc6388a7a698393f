"""Headings from 2D point-set registration (§6).

Once positions are known, a keyframe's heading is the rotation that best maps its
neighbours' global offsets `p_j - p_i` onto their local offsets `t_ij` (§6.1): 2D Kabsch
with the reflection fix. In complex numbers the answer is closed-form,
`θ_i = arg Σ_j w_j (p_j - p_i) conj(t_ij)`, which is what the vectorised code uses;
`kabsch_rotation_2d` is the seed's SVD form, kept as the reference (the tests check both agree).

Members of a coincident set (§6.2, Process 5) share one position, so registration only
works on neighbours outside the set: the first and last members get their headings that
way, the middle ones by linear least squares on the relative rotations inside the set.
"""

from __future__ import annotations

import math

import numpy as np
from numpy.typing import NDArray

from linslam.graph import PoseGraph
from linslam.se2 import wrap_angle
from linslam.sparse import SparseCholesky
from linslam.structure import ReducedGraph, SpanningTree


def kabsch_rotation_2d(
    P: NDArray[np.float64], Q: NDArray[np.float64], weights: NDArray[np.float64] | None = None
) -> float:
    """Heading θ of a frame whose local offsets `Q` (`(n, 2)`) are the global offsets `P`.

    The seed's form (§6.1): `H = P Qᵀ = U Σ Vᵀ`, `R = V diag(1, det(V Uᵀ)) Uᵀ` maps global
    to local, and the frame's heading is that of `R⁻¹`.
    """
    w = np.ones(len(P)) if weights is None else np.asarray(weights, dtype=np.float64)
    H = (P * w[:, None]).T @ Q
    U, _, Vt = np.linalg.svd(H)
    V = Vt.T
    R = V @ np.diag([1.0, np.linalg.det(V @ U.T)]) @ U.T
    R_inv = R.T
    return math.atan2(R_inv[1, 0], R_inv[0, 0])


def _sum_by(index: NDArray[np.intp], values: NDArray[np.complex128], size: int) -> NDArray:
    return np.bincount(index, values.real, size) + 1j * np.bincount(index, values.imag, size)


def registration_sums(
    ends: NDArray[np.intp],
    offsets_global: NDArray[np.complex128],
    offsets_local: NDArray[np.complex128],
    weight: NDArray[np.float64],
    size: int,
) -> NDArray[np.complex128]:
    """Per frame `Σ w (p_j - p_i) conj(t_ij)`; its argument is the Kabsch heading (§6.1)."""
    return _sum_by(ends, weight * offsets_global * np.conj(offsets_local), size)


def _registration_at_both_ends(i, k, T_ik, p, weight, size) -> NDArray[np.complex128]:
    """`registration_sums` over constraints `i -> k` (poses `T_ik`), each seen from both ends,
    with complex positions `p` of the frames indexed by `i` and `k`."""
    t_ik = T_ik[:, 0] + 1j * T_ik[:, 1]
    t_ki = -t_ik * np.exp(-1j * T_ik[:, 2])
    ends = np.concatenate([i, k])
    offsets_global = np.concatenate([p[k] - p[i], p[i] - p[k]])
    offsets_local = np.concatenate([t_ik, t_ki])
    return registration_sums(ends, offsets_global, offsets_local, np.tile(weight, 2), size)


def seed_headings(
    graph: PoseGraph,
    tree: SpanningTree,
    reduced: ReducedGraph,
    set_positions: NDArray[np.complex128],
    lambda_ratio: float = 0.0,
) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
    """Headings of every keyframe by §6 and Process 5.

    Args:
        set_positions: `(G,)` complex positions of the coincident sets.
        lambda_ratio: weight λ of the optional ratio rows of §6.2 (0 leaves them out).

    Returns:
        `(N,)` headings, and `(G,)` headings of every set's reference frame (its first member).
    """
    n, G = graph.num_nodes, reduced.num_groups
    group = reduced.group
    weight = 1.0 / graph.translation_variance()

    # Keyframe-level registration over constraints that leave the keyframe's set (§6.1, §6.2).
    outside = group[graph.edge_i] != group[graph.edge_k]
    node_sum = _registration_at_both_ends(
        graph.edge_i[outside], graph.edge_k[outside], graph.T_ik[outside],
        set_positions[group], weight[outside], n,
    )  # fmt: skip
    theta = np.angle(node_sum)

    # Set-level registration in the reference frames, for sets whose ends see nothing outside.
    inter = reduced.inter
    set_sum = _registration_at_both_ends(
        reduced.edge_a[inter], reduced.edge_b[inter], reduced.T_ab[inter],
        set_positions, 1.0 / reduced.variance[inter], G,
    )  # fmt: skip
    set_theta = np.angle(set_sum)

    sizes = np.bincount(group, minlength=G)
    if not np.any(sizes > 1):
        return theta, theta[reduced.first_member]

    # Process 5. Work in deviations δ_m = θ_m - (θ_ref + φ_m), where φ_m is the heading of m in
    # the set's reference frame: noise-free data gives δ = 0, and δ needs no unwrapping.
    phi = reduced.T_first_node[:, 2]
    first = reduced.first_member
    last = np.zeros(G, dtype=np.intp)
    last[group[tree.order]] = tree.order  # the member reached last in tree order
    sees_out = np.abs(node_sum) > 0.0
    multi = sizes > 1
    theta_ref = set_theta.copy()
    use_last = multi & ~sees_out[first] & sees_out[last]
    use_first = multi & sees_out[first]
    theta_ref[use_last] = theta[last[use_last]] - phi[last[use_last]]
    theta_ref[use_first] = theta[first[use_first]]

    known = np.zeros(n, dtype=bool)
    delta = np.zeros(n)
    known[first[multi & (use_first | ~use_last)]] = True  # δ = 0 there
    tail = multi & sees_out[last] & (last != first)
    known[last[tail]] = True
    delta[last[tail]] = wrap_angle(theta[last[tail]] - theta_ref[tail] - phi[last[tail]])

    member = multi[group]
    unknown = member & ~known
    if unknown.any():
        delta[unknown] = _middle_deviations(
            graph, tree, reduced, known, unknown, delta, lambda_ratio
        )
    theta[member] = wrap_angle(theta_ref[group[member]] + phi[member] + delta[member])
    theta_first = wrap_angle(theta_ref + delta[first])
    theta_first[~multi] = theta[first[~multi]]
    return theta, theta_first


def _middle_deviations(graph, tree, reduced, known, unknown, delta, lambda_ratio):
    """Least squares on `θ_k - θ_i = θ_ik` over constraints inside sets (Process 5, part 3).

    The seed writes `N^part2` in these equations; the neighbours inside the set (`N^part1`)
    are meant (DESIGN.md). Optional λ rows keep the middle members' steps in the ratio of
    the measured ones (§6.2).
    """
    group, phi = reduced.group, reduced.T_first_node[:, 2]
    col = np.full(graph.num_nodes, -1)
    col[unknown] = np.arange(int(unknown.sum()))
    inside = (group[graph.edge_i] == group[graph.edge_k]) & (
        unknown[graph.edge_i] | unknown[graph.edge_k]
    )
    i, k = graph.edge_i[inside], graph.edge_k[inside]
    # δ_k - δ_i = wrap(θ_ik - (φ_k - φ_i)): the residual rotation after the reference chain.
    rhs = wrap_angle(graph.T_ik[inside, 2] - (phi[k] - phi[i]))
    rhs = rhs - np.where(known[k], delta[k], 0.0) + np.where(known[i], delta[i], 0.0)
    rows, cols, vals = [], [], []
    r = np.arange(len(i))
    for ends, sign in ((k, 1.0), (i, -1.0)):
        free = unknown[ends]
        rows.append(r[free])
        cols.append(col[ends[free]])
        vals.append(np.full(int(free.sum()), sign))
    num_rows = len(i)
    b = [rhs]
    if lambda_ratio > 0.0:
        # Triples m_prev -> m -> m_next along the tree inside one set, steps s_m, s_next:
        # λ [s_next (δ_m - δ_prev) - s_m (δ_next - δ_m)] = 0 (the seed's ratio rows, linearised).
        nxt = np.flatnonzero((tree.parent >= 0) & (group == group[np.maximum(tree.parent, 0)]))
        mid = tree.parent[nxt]
        ok = (tree.parent[mid] >= 0) & (group[tree.parent[mid]] == group[mid])
        nxt, mid = nxt[ok], mid[ok]
        prev = tree.parent[mid]
        s_mid, s_next = tree.T_parent_node[mid, 2], tree.T_parent_node[nxt, 2]
        rr = num_rows + np.arange(len(mid))
        for node, coef in ((mid, s_next + s_mid), (prev, -s_next), (nxt, -s_mid)):
            free = unknown[node]
            rows.append(rr[free])
            cols.append(col[node[free]])
            vals.append(lambda_ratio * coef[free])
        known_part = np.zeros(len(mid))
        for node, coef in ((mid, s_next + s_mid), (prev, -s_next), (nxt, -s_mid)):
            known_part += np.where(known[node], coef * delta[node], 0.0)
        b.append(-lambda_ratio * known_part)
        num_rows += len(mid)
    rhs_all = np.concatenate(b)
    normal_rows, normal_cols, normal_values, g = normal_equations_from_rows(
        np.concatenate(rows), np.concatenate(cols), np.concatenate(vals), rhs_all,
        int(unknown.sum()),
    )  # fmt: skip
    factor = SparseCholesky(
        normal_rows, normal_cols, normal_values, int(unknown.sum()),
        "coincident-set headings (§6.2)",
    )  # fmt: skip
    return factor.solve(g)


def normal_equations_from_rows(
    row: NDArray[np.intp],
    col: NDArray[np.intp],
    val: NDArray[np.float64],
    rhs: NDArray[np.float64],
    size: int,
) -> tuple[NDArray[np.intp], NDArray[np.intp], NDArray[np.float64], NDArray[np.float64]]:
    """Lower triplets of `AᵀA` and the vector `Aᵀb` for a sparse `A` given as triplets whose
    rows hold at most three entries (Process 5's rows hold two, the λ rows three).

    Every pair of a row's entries adds one product, so no sparse product is formed; the
    triplets may repeat (a factorisation sums them). The same matrix as `AᵀA` to round-off.
    """
    by_row = np.argsort(row, kind="stable")
    row, col, val = row[by_row], col[by_row], val[by_row]
    end = np.searchsorted(row, row, side="right")  # one past each entry's row
    g = np.bincount(col, val * rhs[row], size)
    hi, lo, product = [col], [col], [val * val]
    entry = np.arange(len(row))
    for offset in (1, 2):  # entry pairs (e, e + offset) within one row
        e = entry[entry + offset < end]
        a, c = col[e], col[e + offset]
        # An off-diagonal product stands for both (a, c) and (c, a): once in the lower
        # triangle, or twice on the diagonal when a row holds one unknown twice.
        hi.append(np.maximum(a, c))
        lo.append(np.minimum(a, c))
        product.append(np.where(a == c, 2.0, 1.0) * val[e] * val[e + offset])
    return np.concatenate(hi), np.concatenate(lo), np.concatenate(product), g
