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


def correlative_search(
    scan_xy: NDArray[np.float64],
    grid: LikelihoodGrid,
    prior: SE2,
    window_m: float,
    window_rad: float,
    peaks: int = 3,
    separation_m: float = 0.5,
) -> list[Placement]:
    """The best `peaks` placements of `(P, 2)` scan points within `±window_m` and
    `±window_rad` of `prior`, at least `separation_m` apart, best first.

    Rotations are stepped so that the scan's farthest points (90th percentile of range)
    move one cell per step: finer would find nothing new on this grid, coarser would skip
    placements.
    """
    res = grid.resolution_m
    reach = (
        float(np.percentile(np.hypot(scan_xy[:, 0], scan_xy[:, 1]), 90)) if len(scan_xy) else 1.0
    )
    step = min(res / max(reach, res), math.radians(5.0))
    count = math.ceil(window_rad / step)
    angles = prior.theta + step * np.arange(-count, count + 1)
    w = math.ceil(window_m / res)
    G = grid.values
    rows, cols = G.shape
    # correlation by FFT: pad so that shifts of ±w do not wrap
    size = (rows + 2 * w, cols + 2 * w)
    # the FFT's period exceeds the padded grid by a window, so no shift wraps onto the map
    shape = tuple(int(2 ** math.ceil(math.log2(n + w))) for n in size)
    F_G = np.fft.rfft2(np.pad(G, w), s=shape)
    best: list[tuple[float, float, float, float]] = []  # score, x, y, theta
    n = max(len(scan_xy), 1)
    for theta in angles:
        c, s = math.cos(theta), math.sin(theta)
        moved = scan_xy @ np.array([[c, s], [-s, c]]) + [prior.x, prior.y]
        cells = np.floor((moved - grid.origin) / res + 0.5).astype(int) + w
        inside = (
            (cells[:, 0] >= 0)
            & (cells[:, 0] < size[1])
            & (cells[:, 1] >= 0)
            & (cells[:, 1] < size[0])
        )
        hits = np.zeros(shape)
        np.add.at(hits, (cells[inside, 1], cells[inside, 0]), 1.0)
        # score(d) = Σ_c hits(c) G(c + d): the correlation, read at shifts |d| ≤ w
        corr = np.fft.irfft2(np.conj(np.fft.rfft2(hits)) * F_G, s=shape)
        window = np.concatenate([np.arange(w + 1), np.arange(shape[0] - w, shape[0])])
        window_c = np.concatenate([np.arange(w + 1), np.arange(shape[1] - w, shape[1])])
        # reorder the shifts to run -w..w, then the local maxima (one per `separation_m`):
        # a corridor's aliases are other maxima of the same rotation, not only other rotations
        order_r = np.concatenate([window[w + 1 :], window[: w + 1]])
        order_c = np.concatenate([window_c[w + 1 :], window_c[: w + 1]])
        sub = corr[np.ix_(order_r, order_c)]
        size_nms = max(1, round(separation_m / res))
        is_peak = sub == ndimage.maximum_filter(sub, size=2 * size_nms + 1, mode="constant")
        r_idx, q_idx = np.nonzero(is_peak & (sub > 0))
        top = np.argsort(sub[r_idx, q_idx])[::-1][:peaks]
        for r, q in zip(r_idx[top], q_idx[top], strict=True):
            dy, dx = (r - w) * res, (q - w) * res
            best.append((float(sub[r, q]) / n, prior.x + dx, prior.y + dy, float(theta)))
    best.sort(reverse=True)
    out: list[Placement] = []
    for score, x, y, theta in best:
        if all(math.hypot(x - p.T.x, y - p.T.y) >= separation_m for p in out):
            out.append(Placement(SE2(x, y, theta), score))
        if len(out) == peaks:
            break
    return out
