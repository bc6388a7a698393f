"""A stress corpus: synthetic graphs that break the assumptions the dev graphs satisfy.

Each family takes a base world of `linslam.synthetic` (known ground truth), changes its
noise model or structure, and draws every measurement afresh from the truth under the new
information, so the graph stays consistent: its optimum's χ² is near its degrees of
freedom and the truth scores near `3M`. Everything is seeded.

The transformations are public and compose:

- `correlated_information`: translation covariances with principal axes at 45° (or at a
  random angle) to the measurement frame, off-diagonal terms nearly as large as the
  diagonal (a public graph with steps of 8 cm and σ = 0.15 m along the weak axis);
- `anisotropic_information`: translation information up to `ratio : 1` between its axes,
  at a random angle per constraint;
- `with_heading_sigma`: heading noise of σ rad (the M3500a/b/c family on a street grid);
- `break_chain`: odometry constraints removed where loop closures keep the graph connected;
- `relabel_keyframes`: ids that are not the chain (scattered, out of trajectory order);
- `resample_measurements`: draw every measurement from the truth under an information.

`stress_graph(family, N, seed)` builds one member of each family (`STRESS_FAMILIES`).
"""

from __future__ import annotations

import math
from dataclasses import replace
from typing import Literal, get_args

import numpy as np
from numpy.typing import NDArray
from scipy.sparse import coo_matrix
from scipy.sparse.csgraph import connected_components

from linslam.errors import InputError
from linslam.graph import EdgeKind, PoseGraph
from linslam.se2 import between_batch, compose_batch, inverse_batch
from linslam.synthetic import SyntheticGraph, World, world_graph

Family = Literal[
    "correlated", "rotated", "anisotropic", "heading-noise", "broken-chain", "relabelled", "spread"
]
STRESS_FAMILIES: tuple[str, ...] = get_args(Family)


def _covariance_2d(sigma_a_m, sigma_b_m, angle_rad) -> NDArray[np.float64]:
    """`(M, 2, 2)` covariances with standard deviations `σ_a, σ_b` along axes at `angle`."""
    c, s = np.cos(angle_rad), np.sin(angle_rad)
    R = np.stack([np.stack([c, -s], -1), np.stack([s, c], -1)], -2)
    D = np.zeros((len(c), 2, 2))
    D[:, 0, 0], D[:, 1, 1] = np.broadcast_to(sigma_a_m, len(c)) ** 2, sigma_b_m**2
    return R @ D @ R.transpose(0, 2, 1)


def _information(cov_xy: NDArray[np.float64], sigma_theta_rad: float) -> NDArray[np.float64]:
    info = np.zeros((len(cov_xy), 3, 3))
    info[:, :2, :2] = np.linalg.inv(cov_xy)
    info[:, 2, 2] = sigma_theta_rad**-2
    return info


def correlated_information(
    num_edges: int,
    rng: np.random.Generator,
    sigma_weak_m: float = 0.15,
    correlation: float = 0.95,
    sigma_theta_rad: float = 0.01,
    random_angle: bool = False,
) -> NDArray[np.float64]:
    """`(M, 3, 3)` information whose translation block is strongly correlated.

    The covariance has axes at 45° to the measurement frame (or at a uniformly random angle
    with `random_angle`); at 45° its correlation coefficient is `correlation`, which sets
    the strong axis: `σ_strong² = σ_weak² (1 - ρ) / (1 + ρ)`.
    """
    if not 0.0 <= correlation < 1.0:
        raise InputError(f"correlation must be in [0, 1), not {correlation}")
    sigma_strong = sigma_weak_m * math.sqrt((1.0 - correlation) / (1.0 + correlation))
    angle = rng.uniform(-np.pi, np.pi, num_edges) if random_angle else np.full(num_edges, np.pi / 4)
    return _information(_covariance_2d(sigma_weak_m, sigma_strong, angle), sigma_theta_rad)


def anisotropic_information(
    num_edges: int,
    rng: np.random.Generator,
    ratio: float = 1e4,
    sigma_m: float = 0.05,
    sigma_theta_rad: float = 0.01,
) -> NDArray[np.float64]:
    """`(M, 3, 3)` information with translation eigenvalues in the ratio `ratio : 1`.

    Per constraint the ratio is log-uniform in `[1, ratio]` (the largest ones present) and
    the axes at a uniformly random angle; the geometric mean of the two σ is `sigma_m`.
    """
    if ratio < 1.0:
        raise InputError(f"the anisotropy ratio must be at least 1, not {ratio}")
    r = np.exp(rng.uniform(0.0, math.log(ratio), num_edges))
    r[: min(num_edges, 1)] = ratio  # the extreme is always present
    rng.shuffle(r)
    spread = r**0.25  # σ_weak / σ_strong = sqrt(ratio)
    angle = rng.uniform(-np.pi, np.pi, num_edges)
    cov = _covariance_2d(sigma_m * spread, sigma_m / spread, angle)
    return _information(cov, sigma_theta_rad)


def with_heading_sigma(information: NDArray[np.float64], sigma_rad: float) -> NDArray[np.float64]:
    """The same information with the heading's σ set to `sigma_rad` (no cross terms)."""
    if not sigma_rad > 0.0:
        raise InputError(f"the heading σ must be positive, not {sigma_rad}")
    info = np.array(information, dtype=np.float64)
    info[:, 2, :] = info[:, :, 2] = 0.0
    info[:, 2, 2] = sigma_rad**-2
    return info


def resample_measurements(
    graph: PoseGraph,
    true_poses: NDArray[np.float64],
    rng: np.random.Generator,
    information: NDArray[np.float64] | None = None,
) -> PoseGraph:
    """The graph with every measurement drawn from the truth under `information`.

    g2o's error of a measurement `T_m` at the truth is `e = log(T_m⁻¹ T_true)` in `(x, y, θ)`
    coordinates; drawing `e ~ N(0, Ω⁻¹)` and setting `T_m = T_true · E(e)⁻¹` makes the
    truth's χ² a χ²(3M) draw, so the optimum is the one the noise model predicts.
    """
    info = graph.information if information is None else np.asarray(information, np.float64)
    cov = np.linalg.inv(info)
    L = np.linalg.cholesky(0.5 * (cov + cov.transpose(0, 2, 1)))
    e = np.einsum("mij,mj->mi", L, rng.normal(size=(graph.num_edges, 3)))
    T_true = between_batch(true_poses[graph.edge_i], true_poses[graph.edge_k])
    T = compose_batch(T_true, inverse_batch(e))
    ids = graph.node_ids
    return PoseGraph.from_edges(
        ids, ids[graph.edge_i], ids[graph.edge_k], T, information=info, kind=graph.kind
    )


def break_chain(graph: PoseGraph, breaks: int, rng: np.random.Generator) -> PoseGraph:
    """The graph without `breaks` odometry constraints, each bridged by loop closures.

    Constraints are drawn uniformly among the odometry ones and removed only if the graph
    stays connected; when no more can be removed, fewer breaks are made.
    """
    n = graph.num_nodes
    keep = np.ones(graph.num_edges, dtype=bool)
    odometry = np.flatnonzero(graph.kind == EdgeKind.ODOMETRY)
    made = 0
    for e in rng.permutation(odometry):
        if made == breaks:
            break
        keep[e] = False
        i, k = graph.edge_i[keep], graph.edge_k[keep]
        adjacency = coo_matrix((np.ones(len(i)), (i, k)), shape=(n, n))
        if connected_components(adjacency, directed=False)[0] == 1:
            made += 1
        else:
            keep[e] = True
    return graph.with_edges(keep)


def relabel_keyframes(sample: SyntheticGraph, rng: np.random.Generator) -> SyntheticGraph:
    """The same graph with scattered ids in random order, so keyframe order is not the chain.

    The truth is returned in the new keyframe order (ascending id).
    """
    g = sample.graph
    n = g.num_nodes
    ids = np.sort(rng.choice(50 * n, n, replace=False)) + 7
    new_id = rng.permutation(ids)  # old keyframe j becomes id new_id[j]
    order = np.argsort(new_id, kind="stable")
    graph = PoseGraph.from_edges(
        new_id, new_id[g.edge_i], new_id[g.edge_k], g.T_ik, information=g.information, kind=g.kind
    )
    return SyntheticGraph(graph, sample.true_poses[order])


def stress_graph(
    family: Family,
    num_keyframes: int,
    seed: int = 0,
    *,
    heading_sigma_rad: float = 0.3,
    breaks: int = 1,
    ratio: float = 1e4,
    correlation: float = 0.95,
    world: World | None = None,
    noise: bool = True,
) -> SyntheticGraph:
    """One graph of a stress family (`STRESS_FAMILIES`) and its ground truth.

    - "correlated" / "rotated": a wandering robot stepping 6-10 cm, revisiting within 2 m,
      translation information correlated at 45° / at random angles (`correlation`);
    - "anisotropic": a street grid, translation information up to `ratio : 1`;
    - "heading-noise": a street grid, heading σ `heading_sigma_rad` on every constraint;
    - "broken-chain": a street grid with `breaks` odometry constraints removed;
    - "relabelled": the default world (spins in place) with ids that are not a chain;
    - "spread": the constant-density world (long loops), its own noise model.

    With `noise=False` the measurements stay exact (only the information changes), so the
    truth is the optimum. `world` replaces the base world of "anisotropic", "heading-noise"
    and "broken-chain" (a street grid by default) by another of `WORLD_CHOICES`.
    """
    if family not in STRESS_FAMILIES:
        raise InputError(f"family must be one of {', '.join(STRESS_FAMILIES)}, not {family!r}")
    rng = np.random.default_rng([seed, STRESS_FAMILIES.index(family)])
    if family in ("correlated", "rotated"):
        base = world_graph(
            "default", num_keyframes, seed, noise=False, step_m=(0.06, 0.10), home_radius_m=2.0
        )
        info = correlated_information(
            base.graph.num_edges, rng, correlation=correlation, random_angle=family == "rotated"
        )
    elif family == "spread":  # `linslam synth --world spread`: its own noise model
        base = world_graph("spread", num_keyframes, seed, noise=False)
        info = base.graph.information
    elif family == "relabelled":
        base = relabel_keyframes(world_graph("default", num_keyframes, seed, noise=False), rng)
        info = base.graph.information
    else:
        base = world_graph(world or "grid", num_keyframes, seed, noise=False)
        info = base.graph.information
        if family == "anisotropic":
            info = anisotropic_information(base.graph.num_edges, rng, ratio=ratio)
        elif family == "heading-noise":
            info = with_heading_sigma(info, heading_sigma_rad)
    if noise:
        graph = resample_measurements(base.graph, base.true_poses, rng, info)
    else:
        g = base.graph
        graph = PoseGraph.from_edges(
            g.node_ids, g.node_ids[g.edge_i], g.node_ids[g.edge_k], g.T_ik, information=info,
            kind=g.kind,
        )  # fmt: skip
    if family == "broken-chain":
        graph = break_chain(graph, breaks, rng)
    graph = replace(graph, source=f"stress:{family}:{num_keyframes}:{seed}")
    return SyntheticGraph(graph, base.true_poses)
