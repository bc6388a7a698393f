"""Correlative scan matching: the best rigid placement of a scan in a map over a whole window.

ICP (KISS-ICP's or point-to-line) converges to the nearest minimum, so a loop closure whose
prior is metres or tens of degrees off (odometry drift before the loop closes) is lost. Here
every placement of a window is scored: the map becomes a likelihood grid (a Gaussian of the
distance to the nearest map point), and for each rotation of the scan the scores of all
translations come at once as a cross-correlation by FFT. The best peaks, with the runner-up
at another place, are returned; the caller polishes them point-to-line and tests them.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray
from scipy import ndimage

from linslam.se2 import SE2


@dataclass(frozen=True)
class Placement:
    """A placement `T_map_scan` and its score: the mean likelihood of the scan's points."""

    T: SE2
    score: float


@dataclass(frozen=True)
class LikelihoodGrid:
    """The map as a likelihood grid: cell (r, c) holds exp(-d²/2σ²) at `origin + (c, r)·res`."""

    values: NDArray[np.float64]
    origin: NDArray[np.float64]  # (2,) x, y of cell (0, 0)
    resolution_m: float


def likelihood_grid(
    map_xy: NDArray[np.float64], resolution_m: float, margin_m: float
) -> LikelihoodGrid:
    """The likelihood grid of `(M, 2)` map points, extended by `margin_m` on each side; σ is
    one cell (a point's likelihood halves a cell and a bit away from the nearest map point)."""
    lo = map_xy.min(axis=0) - margin_m
    hi = map_xy.max(axis=0) + margin_m
    shape = np.ceil((hi - lo) / resolution_m).astype(int) + 1
    occupied = np.ones((shape[1], shape[0]), dtype=bool)
    cells = np.floor((map_xy - lo) / resolution_m).astype(int)
    occupied[cells[:, 1], cells[:, 0]] = False
    distance = ndimage.distance_transform_edt(occupied)  # in cells
    return LikelihoodGrid(np.exp(-0.5 * distance**2), lo, resolution_m)


def _coarse(grid: LikelihoodGrid, factor: int) -> LikelihoodGrid:
    """The grid max-pooled over `factor`² blocks: an upper bound of every fine placement's
    score inside a coarse cell, so the coarse pass cannot lose the best fine one (the bound
    of branch-and-bound scan matching)."""
    G = grid.values
    rows = -(-G.shape[0] // factor) * factor
    cols = -(-G.shape[1] // factor) * factor
    padded = np.zeros((rows, cols))
    padded[: G.shape[0], : G.shape[1]] = G
    pooled = padded.reshape(rows // factor, factor, cols // factor, factor).max(axis=(1, 3))
    return LikelihoodGrid(pooled, grid.origin, grid.resolution_m * factor)


def _rotation_step(scan_xy: NDArray[np.float64], resolution_m: float) -> float:
    """The rotation that moves the scan's far points (90th percentile of range) by one cell."""
    reach = float(np.percentile(np.hypot(scan_xy[:, 0], scan_xy[:, 1]), 90))
    return min(resolution_m / max(reach, resolution_m), math.radians(5.0))


def _scores(
    scan_xy: NDArray[np.float64],
    grid: LikelihoodGrid,
    center: SE2,
    angles: NDArray[np.float64],
    w: int,
    peaks: int,
    separation_m: float,
) -> list[tuple[float, float, float, float]]:
    """For each rotation, the best `peaks` translations (local maxima `separation_m` apart)
    within ±w cells of `center`: `(mean likelihood, x, y, θ)`. Cross-correlation by FFT."""
    res = grid.resolution_m
    G = grid.values
    rows, cols = G.shape
    size = (rows + 2 * w, cols + 2 * w)
    # the FFT's period exceeds the padded grid by a window, so no shift wraps onto the map
    shape = tuple(int(2 ** math.ceil(math.log2(n + w))) for n in size)
    F_G = np.fft.rfft2(np.pad(G, w), s=shape)
    shifts_r = np.r_[shape[0] - w : shape[0], 0 : w + 1]  # -w..w
    shifts_c = np.r_[shape[1] - w : shape[1], 0 : w + 1]
    size_nms = max(1, round(separation_m / res))
    n = max(len(scan_xy), 1)
    out = []
    for theta in angles:
        c, s = math.cos(theta), math.sin(theta)
        moved = scan_xy @ np.array([[c, s], [-s, c]]) + [center.x, center.y]
        cells = np.floor((moved - grid.origin) / res + 0.5).astype(int) + w
        inside = (
            (cells[:, 0] >= 0)
            & (cells[:, 0] < size[1])
            & (cells[:, 1] >= 0)
            & (cells[:, 1] < size[0])
        )
        hits = np.zeros(shape)
        np.add.at(hits, (cells[inside, 1], cells[inside, 0]), 1.0)
        # score(d) = Σ_c hits(c) G(c + d): the correlation, read at shifts |d| ≤ w; a
        # corridor's aliases are other local maxima of the same rotation
        corr = np.fft.irfft2(np.conj(np.fft.rfft2(hits)) * F_G, s=shape)
        sub = corr[np.ix_(shifts_r, shifts_c)]
        is_peak = sub == ndimage.maximum_filter(sub, size=2 * size_nms + 1, mode="constant")
        r_idx, q_idx = np.nonzero(is_peak & (sub > 0))
        top = np.argsort(sub[r_idx, q_idx])[::-1][:peaks]
        for r, q in zip(r_idx[top], q_idx[top], strict=True):
            out.append(
                (float(sub[r, q]) / n, center.x + (q - w) * res, center.y + (r - w) * res, theta)
            )
    return out


def _scores_direct(
    scan_xy: NDArray[np.float64],
    grid: LikelihoodGrid,
    center: SE2,
    angles: NDArray[np.float64],
    w: int,
) -> list[tuple[float, float, float, float]]:
    """The best translation within ±w cells of `center` for each rotation, scored by reading
    the grid at every shifted point (cheaper than an FFT for a window of a few cells)."""
    res = grid.resolution_m
    G = grid.values
    rows, cols = G.shape
    shifts = np.arange(-w, w + 1)
    dr, dc = np.meshgrid(shifts, shifts, indexing="ij")
    dr, dc = dr.ravel(), dc.ravel()
    n = max(len(scan_xy), 1)
    out = []
    for theta in angles:
        c, s = math.cos(theta), math.sin(theta)
        moved = scan_xy @ np.array([[c, s], [-s, c]]) + [center.x, center.y]
        cells = np.floor((moved - grid.origin) / res + 0.5).astype(int)
        r = cells[None, :, 1] + dr[:, None]
        q = cells[None, :, 0] + dc[:, None]
        inside = (r >= 0) & (r < rows) & (q >= 0) & (q < cols)
        values = np.where(inside, G[np.clip(r, 0, rows - 1), np.clip(q, 0, cols - 1)], 0.0)
        total = values.sum(axis=1)
        best = int(np.argmax(total))
        out.append(
            (float(total[best]) / n, center.x + dc[best] * res, center.y + dr[best] * res, theta)
        )
    return out


def _distinct(
    scored: list[tuple[float, float, float, float]], peaks: int, separation_m: float
) -> list[Placement]:
    scored = sorted(scored, reverse=True)
    out: list[Placement] = []
    for score, x, y, theta in scored:
        if all(math.hypot(x - p.T.x, y - p.T.y) >= separation_m for p in out):
            out.append(Placement(SE2(x, y, float(theta)), score))
        if len(out) == peaks:
            break
    return out


def correlative_search(
    scan_xy: NDArray[np.float64],
    grid: LikelihoodGrid,
    prior: SE2,
    window_m: float,
    window_rad: float,
    peaks: int = 3,
    separation_m: float = 0.5,
    coarse_factor: int = 4,
) -> list[Placement]:
    """The best `peaks` placements of `(P, 2)` scan points within `±window_m` and
    `±window_rad` of `prior`, at least `separation_m` apart, best first.

    Coarse to fine: the whole window on the grid max-pooled by `coarse_factor` (rotations
    stepped so the far points move one coarse cell), then each of the best coarse peaks
    searched again at full resolution within one coarse cell and one coarse rotation step.
    Finer steps would find nothing new on these grids, coarser ones would skip placements.
    """
    if len(scan_xy) == 0:
        return []
    coarse = _coarse(grid, coarse_factor)
    step_c = _rotation_step(scan_xy, coarse.resolution_m)
    count = math.ceil(window_rad / step_c)
    angles = prior.theta + step_c * np.arange(-count, count + 1)
    w_c = max(1, math.ceil(window_m / coarse.resolution_m))
    seeds = _distinct(
        _scores(scan_xy, coarse, prior, angles, w_c, peaks, separation_m),
        2 * peaks,
        separation_m,
    )
    step = _rotation_step(scan_xy, grid.resolution_m)
    fine: list[tuple[float, float, float, float]] = []
    for seed in seeds:
        around = seed.T.theta + step * np.arange(
            -math.ceil(step_c / step), math.ceil(step_c / step) + 1
        )
        fine.extend(_scores_direct(scan_xy, grid, seed.T, around, coarse_factor))
    return _distinct(fine, peaks, separation_m)
