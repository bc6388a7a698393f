"""Synthetic pose graphs with known ground truth, for tests, demos and benchmarks.

Trajectories wander with random steps and turns, stop now and then to spin in place (so
the graph has coincident sets of several keyframes, §2.3), and revisit earlier places
(loop closures). Measurements are exact unless noise is asked for. Everything is seeded.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from linslam.graph import EdgeKind, PoseGraph
from linslam.se2 import between_batch, compose_batch, wrap_angle


@dataclass(frozen=True)
class SyntheticGraph:
    graph: PoseGraph
    true_poses: NDArray[np.float64]  # (N, 3), keyframe order


def random_trajectory(
    num_keyframes: int,
    rng: np.random.Generator,
    spin_probability: float = 0.08,
    spin_members: tuple[int, int] = (3, 5),
    step_m: tuple[float, float] = (0.6, 1.4),
    turn_rad: float = 0.5,
) -> NDArray[np.float64]:
    """`(N, 3)` poses of a wandering robot that sometimes turns in place for several keyframes."""
    poses = np.zeros((num_keyframes, 3))
    poses[0, 2] = rng.uniform(-np.pi, np.pi)
    spin_left = 0
    for n in range(1, num_keyframes):
        if spin_left == 0 and rng.random() < spin_probability:
            spin_left = int(rng.integers(spin_members[0], spin_members[1] + 1)) - 1
        if spin_left > 0:
            step = np.array([0.0, 0.0, rng.choice([-1.0, 1.0]) * rng.uniform(0.5, 1.6)])
            spin_left -= 1
        else:
            # Drift back towards the start so the path revisits places (loop closures).
            bearing_home = np.arctan2(-poses[n - 1, 1], -poses[n - 1, 0]) - poses[n - 1, 2]
            pull = 0.15 * wrap_angle(bearing_home) if np.hypot(*poses[n - 1, :2]) > 15 else 0.0
            step = np.array([rng.uniform(*step_m), 0.0, rng.normal(pull, turn_rad)])
            step[1] = rng.normal(0.0, 0.05)
        poses[n] = compose_batch(poses[n - 1], step)
    return poses


def graph_from_trajectory(
    true_poses: NDArray[np.float64],
    rng: np.random.Generator,
    sigma_xy_m: float = 0.05,
    sigma_theta_rad: float = 0.01,
    noise: bool = False,
    loop_radius_m: float = 3.0,
    loop_gap: int = 10,
    max_loops: int | None = None,
    parallel_edges: int = 0,
    node_ids: NDArray[np.int64] | None = None,
) -> PoseGraph:
    """Odometry between consecutive keyframes, loop closures between revisits, optional noise.

    Args:
        sigma_xy_m, sigma_theta_rad: the constraints' standard deviations (their information
            is `diag(1/σ²)`); noise of that size is added only if `noise`.
        loop_radius_m, loop_gap: a loop closure joins keyframes closer than the radius and at
            least `loop_gap` apart in keyframe order.
        parallel_edges: how many odometry constraints get a second, independent measurement.
        node_ids: ids to give the keyframes (default 0..N-1); ids out of order make a graph
            whose keyframe order is not the chain.
    """
    n = len(true_poses)
    i = list(range(n - 1))
    k = list(range(1, n))
    kind = [EdgeKind.ODOMETRY] * (n - 1)
    xy = true_poses[:, :2]
    d = np.linalg.norm(xy[:, None] - xy[None], axis=-1)
    a, b = np.nonzero(
        (d < loop_radius_m) & (np.arange(n)[None] - np.arange(n)[:, None] >= loop_gap)
    )
    if max_loops is not None and len(a) > max_loops:
        pick = np.sort(rng.choice(len(a), max_loops, replace=False))
        a, b = a[pick], b[pick]
    i += a.tolist()
    k += b.tolist()
    kind += [EdgeKind.LOOP] * len(a)
    if parallel_edges:
        dup = rng.choice(n - 1, size=min(parallel_edges, n - 1), replace=False)
        i += dup.tolist()
        k += (dup + 1).tolist()
        kind += [EdgeKind.ODOMETRY] * len(dup)
    i_arr, k_arr = np.asarray(i), np.asarray(k)
    T = between_batch(true_poses[i_arr], true_poses[k_arr])
    if noise:
        T = T + rng.normal(size=T.shape) * np.array([sigma_xy_m, sigma_xy_m, sigma_theta_rad])
        T[:, 2] = wrap_angle(T[:, 2])
    info = np.diag([sigma_xy_m**-2, sigma_xy_m**-2, sigma_theta_rad**-2])
    ids = np.arange(n) if node_ids is None else np.asarray(node_ids)
    return PoseGraph.from_edges(
        ids,
        ids[i_arr],
        ids[k_arr],
        T,
        information=np.broadcast_to(info, (len(T), 3, 3)).copy(),
        kind=kind,
    )


def synthetic_graph(
    num_keyframes: int = 200, seed: int = 0, noise: bool = False, **options
) -> SyntheticGraph:
    """A random trajectory and its graph; `options` go to `graph_from_trajectory`.

    The returned `true_poses` follow the graph's keyframe order (ascending id).
    """
    rng = np.random.default_rng(seed)
    truth = random_trajectory(num_keyframes, rng)
    graph = graph_from_trajectory(truth, rng, noise=noise, **options)
    ids = options.get("node_ids")
    order = np.argsort(ids, kind="stable") if ids is not None else np.arange(num_keyframes)
    return SyntheticGraph(graph, truth[order])
