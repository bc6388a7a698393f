"""Synthetic pose graphs with known ground truth, for tests, demos and benchmarks.

Three families ("worlds"), each seeded and built in O(N log N) time and O(N) memory
(loop closures come from a KD-tree, never from a distance matrix):

- `"default"`: a robot wandering near its start (home radius 15 m), stopping now and then
  to spin in place (coincident sets of several keyframes, §2.3). The longer the run, the
  more often every place is revisited: the fill of any factorisation grows with N.
- `"spread"`: the same trajectory with the home radius grown as `sqrt(N / 1000)`, so the
  area grows with N and revisits per keyframe stay fixed (a fleet, a city).
- `"grid"`: a Manhattan-like street grid driven by a random route, loop closures where a
  street is driven again, bounded degree (the structure of M3500 and city10000).

`world_graph(world, N, seed)` returns one of them with its ground truth; `random_trajectory`,
`grid_trajectory` and `graph_from_trajectory` are the parts. Measurements are exact unless
noise is asked for.
"""

from __future__ import annotations

import itertools
import math
from dataclasses import dataclass
from typing import Literal, get_args

import numpy as np
from numpy.typing import NDArray
from scipy.spatial import cKDTree

from linslam.errors import InputError
from linslam.graph import EdgeKind, PoseGraph
from linslam.se2 import between_batch, wrap_angle

World = Literal["default", "spread", "grid"]
WORLD_CHOICES: tuple[str, ...] = get_args(World)

#: The default world's home radius (m); "spread" scales it by sqrt(N / SPREAD_REFERENCE_N),
#: so the area per keyframe, hence revisits per keyframe, is that of a 1000-keyframe run.
HOME_RADIUS_M = 15.0
SPREAD_REFERENCE_N = 1000
#: Raw candidate pairs (before the gap filter) enumerated at once: bounds the memory of the
#: closure search (about 40 bytes a pair) whatever the density of revisits.
_PAIRS_PER_CHUNK = 4_000_000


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
    home_radius_m: float = HOME_RADIUS_M,
) -> NDArray[np.float64]:
    """`(N, 3)` poses of a wandering robot that sometimes turns in place for several keyframes.

    Beyond `home_radius_m` from the start it drifts back, so the path revisits places.
    The loop is sequential (each step depends on the pose), so it runs on Python floats.
    """
    x = y = 0.0
    theta = float(rng.uniform(-np.pi, np.pi))
    out = [0.0, 0.0, theta]
    spin_left = 0
    sign = (-1.0, 1.0)
    # Bound methods and inlined wrapping: this loop is the generator's whole cost at 10^6.
    random, integers, uniform, normal = rng.random, rng.integers, rng.uniform, rng.normal
    cos, sin, atan2, floor, pi, two_pi = (
        math.cos,
        math.sin,
        math.atan2,
        math.floor,
        math.pi,
        2 * math.pi,
    )
    home2 = home_radius_m * home_radius_m
    for _ in range(1, num_keyframes):
        if spin_left == 0 and random() < spin_probability:
            spin_left = int(integers(spin_members[0], spin_members[1] + 1)) - 1
        if spin_left > 0:
            dx = dy = 0.0
            dtheta = sign[int(integers(0, 2))] * uniform(0.5, 1.6)
            spin_left -= 1
        else:
            # Drift back towards the start so the path revisits places (loop closures).
            pull = 0.0
            if x * x + y * y > home2:
                bearing = atan2(-y, -x) - theta
                pull = 0.15 * (bearing - two_pi * floor((bearing + pi) / two_pi))
            dx = uniform(*step_m)
            dtheta = normal(pull, turn_rad)
            dy = normal(0.0, 0.05)
        c, s = cos(theta), sin(theta)
        x, y = x + c * dx - s * dy, y + s * dx + c * dy
        theta += dtheta
        theta -= two_pi * floor((theta + pi) / two_pi)
        out += (x, y, theta)
    poses = np.array(out).reshape(num_keyframes, 3)
    poses[:, 2] = wrap_angle(poses[:, 2])  # the fold at exactly ±π that the floor may miss
    return poses


def grid_trajectory(
    num_keyframes: int,
    rng: np.random.Generator,
    block_m: float = 10.0,
    step_m: float = 1.0,
    visits: float = 3.0,
    straight_probability: float = 0.5,
    jitter_m: float = 0.02,
    jitter_rad: float = 0.01,
) -> NDArray[np.float64]:
    """`(N, 3)` poses of a random route through a square street grid, a keyframe every step.

    At each intersection the route goes straight with `straight_probability`, else turns
    left or right (never back, unless the city's edge leaves no other way). The city has
    `K x K` intersections with `K` chosen so that every street point is driven about
    `visits` times: `N = visits · 2K² · block_m / step_m`. Keyframes sit `jitter` off the
    street's centre line, so revisits are near, not identical.
    """
    per_block = max(1, round(block_m / step_m))
    K = max(2, math.ceil(math.sqrt(num_keyframes / (2.0 * per_block * visits))))
    num_blocks = -(-num_keyframes // per_block)
    directions = np.array([(1, 0), (0, 1), (-1, 0), (0, -1)])  # east, north, west, south
    uniform = rng.random((num_blocks, 2))
    ix, iy = int(rng.integers(0, K)), int(rng.integers(0, K))
    heading = int(rng.integers(0, 4))
    start = np.empty((num_blocks, 2), dtype=np.int64)
    heading_of = np.empty(num_blocks, dtype=np.int64)
    turns = ((1, 3), (3, 1))  # left then right, or right then left (0 straight, 2 back)
    for b in range(num_blocks):  # one step per block: cheap, and it must be sequential
        first, second = turns[int(uniform[b, 1] < 0.5)]
        if uniform[b, 0] < straight_probability:
            preference = (0, first, second, 2)
        else:
            preference = (first, second, 0, 2)
        for turn in preference:
            h = (heading + turn) % 4
            nx, ny = ix + directions[h, 0], iy + directions[h, 1]
            if 0 <= nx < K and 0 <= ny < K:
                break
        start[b] = (ix, iy)
        heading_of[b] = h
        heading, ix, iy = h, nx, ny
    along = np.arange(per_block) * step_m
    d = directions[heading_of]
    xy = block_m * start[:, None, :] + along[None, :, None] * d[:, None, :]
    xy = xy.reshape(-1, 2)[:num_keyframes]
    theta = np.repeat(heading_of * (np.pi / 2.0), per_block)[:num_keyframes]
    xy = xy + rng.normal(0.0, jitter_m, xy.shape)
    theta = wrap_angle(theta + rng.normal(0.0, jitter_rad, theta.shape))
    return np.column_stack([xy, theta])


def _candidate_chunks(xy: NDArray[np.float64], radius_m: float, loop_gap: int):
    """Pairs `(a, b)`, `b - a ≥ loop_gap`, closer than `radius_m`, chunk by chunk of `a`.

    Each chunk's pairs come sorted by `(a, b)`, and chunks in order of `a`, so the whole is
    the lexicographic order of all pairs; a chunk holds at most about `_PAIRS_PER_CHUNK`.
    """
    n = len(xy)
    tree = cKDTree(xy)
    counts = tree.query_ball_point(xy, radius_m, return_length=True)
    cumulative = np.cumsum(counts)
    budget = _PAIRS_PER_CHUNK * np.arange(1, cumulative[-1] // _PAIRS_PER_CHUNK + 1)
    bounds = np.unique(np.concatenate([[0], np.searchsorted(cumulative, budget), [n]]))
    for lo, hi in itertools.pairwise(bounds):
        near = cKDTree(xy[lo:hi]).sparse_distance_matrix(tree, radius_m, output_type="ndarray")
        a = near["i"].astype(np.int64) + lo
        b = near["j"].astype(np.int64)
        keep = (b - a >= loop_gap) & (near["v"] < radius_m)
        a, b = a[keep], b[keep]
        order = np.lexsort((b, a))
        yield a[order], b[order]


def revisit_pairs(
    xy: NDArray[np.float64],
    rng: np.random.Generator,
    radius_m: float,
    loop_gap: int,
    max_loops: int | None = None,
) -> tuple[NDArray[np.int64], NDArray[np.int64]]:
    """Every pair of keyframes closer than `radius_m` and `loop_gap` apart, or `max_loops`
    of them drawn uniformly; sorted by `(a, b)`, `a < b`.

    Memory is bounded by the chunks, not by the number of pairs: when a draw is asked for,
    the pairs are counted in a first pass and only the drawn ones kept in a second.
    """
    empty = np.zeros(0, dtype=np.int64)
    if radius_m <= 0.0 or len(xy) <= loop_gap:
        return empty, empty
    if max_loops is None:
        chunks = list(_candidate_chunks(xy, radius_m, loop_gap))
        return np.concatenate([c[0] for c in chunks]), np.concatenate([c[1] for c in chunks])
    sizes = [len(a) for a, _ in _candidate_chunks(xy, radius_m, loop_gap)]
    total = int(sum(sizes))
    if total <= max_loops:
        return revisit_pairs(xy, rng, radius_m, loop_gap, None)
    pick = np.sort(rng.choice(total, max_loops, replace=False))
    offsets = np.concatenate([[0], np.cumsum(sizes)])
    picked_a, picked_b = [], []
    for t, (a, b) in enumerate(_candidate_chunks(xy, radius_m, loop_gap)):
        local = pick[(pick >= offsets[t]) & (pick < offsets[t + 1])] - offsets[t]
        picked_a.append(a[local])
        picked_b.append(b[local])
    return np.concatenate(picked_a), np.concatenate(picked_b)


def nearest_earlier_pairs(
    xy: NDArray[np.float64], radius_m: float, loop_gap: int, per_keyframe: int
) -> tuple[NDArray[np.int64], NDArray[np.int64]]:
    """For every keyframe `b`, its `per_keyframe` nearest keyframes `a ≤ b - loop_gap` closer
    than `radius_m` (a closure detector that checks a few candidates: bounded degree);
    sorted by `(a, b)`."""
    n = len(xy)
    empty = np.zeros(0, dtype=np.int64)
    if radius_m <= 0.0 or n <= loop_gap or per_keyframe <= 0:
        return empty, empty
    tree = cKDTree(xy)
    # The nearest neighbours include the chain's own (fewer than 2·gap of them within the
    # radius) and later visits; this many leaves room for `per_keyframe` earlier ones.
    k = min(n, 2 * loop_gap + 4 * per_keyframe)
    chunk = max(1, 2_000_000 // k)
    pairs_a, pairs_b = [], []
    for lo in range(0, n, chunk):
        b = np.arange(lo, min(n, lo + chunk))
        dist, a = tree.query(xy[b], k=k, distance_upper_bound=radius_m)
        ok = (a < n) & (dist < radius_m) & (a <= b[:, None] - loop_gap)
        ok &= np.cumsum(ok, axis=1) <= per_keyframe
        rows, cols = np.nonzero(ok)
        pairs_a.append(a[rows, cols].astype(np.int64))
        pairs_b.append(b[rows])
    a, b = np.concatenate(pairs_a), np.concatenate(pairs_b)
    order = np.lexsort((b, a))
    return a[order], b[order]


def graph_from_trajectory(
    true_poses: NDArray[np.float64],
    rng: np.random.Generator,
    sigma_xy_m: float = 0.05,
    sigma_theta_rad: float = 0.01,
    noise: bool = False,
    loop_radius_m: float = 3.0,
    loop_gap: int = 10,
    max_loops: int | None = None,
    closures_per_keyframe: int | None = None,
    parallel_edges: int = 0,
    node_ids: NDArray[np.int64] | None = None,
) -> PoseGraph:
    """Odometry between consecutive keyframes, loop closures between revisits, optional noise.

    Args:
        sigma_xy_m, sigma_theta_rad: the constraints' standard deviations (their information
            is `diag(1/σ²)`); noise of that size is added only if `noise`.
        loop_radius_m, loop_gap: a loop closure joins keyframes closer than the radius and at
            least `loop_gap` apart in keyframe order.
        max_loops: keep only this many of those closures, drawn uniformly.
        closures_per_keyframe: instead, close each keyframe to at most this many of its
            nearest earlier keyframes (bounded degree).
        parallel_edges: how many odometry constraints get a second, independent measurement.
        node_ids: ids to give the keyframes (default 0..N-1); ids out of order make a graph
            whose keyframe order is not the chain.
    """
    n = len(true_poses)
    xy = true_poses[:, :2]
    if closures_per_keyframe is not None:
        a, b = nearest_earlier_pairs(xy, loop_radius_m, loop_gap, closures_per_keyframe)
    else:
        a, b = revisit_pairs(xy, rng, loop_radius_m, loop_gap, max_loops)
    chain = np.arange(n - 1, dtype=np.int64)
    parts_i, parts_k = [chain, a], [chain + 1, b]
    kind = [np.full(n - 1, EdgeKind.ODOMETRY, np.int8), np.full(len(a), EdgeKind.LOOP, np.int8)]
    if parallel_edges:
        dup = rng.choice(n - 1, size=min(parallel_edges, n - 1), replace=False)
        parts_i.append(dup)
        parts_k.append(dup + 1)
        kind.append(np.full(len(dup), EdgeKind.ODOMETRY, np.int8))
    i_arr, k_arr = np.concatenate(parts_i), np.concatenate(parts_k)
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
        kind=np.concatenate(kind),
    )


def synthetic_graph(
    num_keyframes: int = 200, seed: int = 0, noise: bool = False, **options
) -> SyntheticGraph:
    """A random trajectory (the default world's) and its graph; `options` go to
    `graph_from_trajectory`.

    The returned `true_poses` follow the graph's keyframe order (ascending id).
    """
    rng = np.random.default_rng(seed)
    truth = random_trajectory(num_keyframes, rng)
    graph = graph_from_trajectory(truth, rng, noise=noise, **options)
    ids = options.get("node_ids")
    order = np.argsort(ids, kind="stable") if ids is not None else np.arange(num_keyframes)
    return SyntheticGraph(graph, truth[order])


def world_graph(
    world: World,
    num_keyframes: int,
    seed: int = 0,
    noise: bool = True,
    sigma_xy_m: float = 0.05,
    sigma_theta_rad: float = 0.01,
    **trajectory_options,
) -> SyntheticGraph:
    """A graph of one of the families (`WORLD_CHOICES`, module docstring) and its truth.

    "default" and "spread" close loops between keyframes closer than 2 m, keeping N/3 of
    them drawn uniformly (as `linslam synth` always did); "grid" closes each keyframe to its
    two nearest earlier ones within half a step (a revisit of the same street point).

    Args:
        trajectory_options: go to the world's trajectory (`random_trajectory` or
            `grid_trajectory`), e.g. `block_m`, `visits`.
    """
    if world not in WORLD_CHOICES:
        raise InputError(f"world must be one of {', '.join(WORLD_CHOICES)}, not {world!r}")
    if num_keyframes < 3:
        raise InputError(f"a synthetic graph needs 3 or more keyframes, not {num_keyframes}")
    rng = np.random.default_rng(seed)
    closures: dict = {"loop_radius_m": 2.0, "max_loops": num_keyframes // 3}
    if world == "grid":
        truth = grid_trajectory(num_keyframes, rng, **trajectory_options)
        step = trajectory_options.get("step_m", 1.0)
        closures = {"loop_radius_m": 0.5 * step, "closures_per_keyframe": 2}
    else:
        if world == "spread":
            scale = math.sqrt(max(num_keyframes, SPREAD_REFERENCE_N) / SPREAD_REFERENCE_N)
            trajectory_options.setdefault("home_radius_m", HOME_RADIUS_M * scale)
        truth = random_trajectory(num_keyframes, rng, **trajectory_options)
    graph = graph_from_trajectory(truth, rng, sigma_xy_m, sigma_theta_rad, noise=noise, **closures)
    return SyntheticGraph(graph, truth)
