"""The §5 decision rule: a constraint against its alternative paths.

With at least `min_alternatives_for_iqr` alternatives through no constraint rejected for
now (online's provisional rejections), the IQR fences of those alternatives' `x`, `y` (in
`i`'s frame) and `θ` (relative to their median), widened by the noise of the constraint and
of the median alternative; with fewer, a χ² majority of all alternatives. A verdict by the
fences is final online, one by the χ² fallback provisional (`linslam.outliers.online`).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from linslam.outliers.options import Verdict
from linslam.outliers.paths import Alternatives, SupportGraph
from linslam.se2 import wrap_angle


@dataclass
class Decision:
    """One constraint's verdict, why, against how many paths, and whether by the fences."""

    verdict: Verdict
    reason: str
    num_alternatives: int
    by_iqr: bool


def decide(sg: SupportGraph, alt: Alternatives, noise_scale: float = 1.0) -> list[Decision]:
    """The §5 test of each constraint against its alternatives; every covariance is
    multiplied by `noise_scale` (see `calibrate_noise_scale`)."""
    opt = sg.options
    edges, owner, counts = alt.edges, alt.owner, alt.counts
    E = len(edges)
    A, CA = alt.T, alt.cov * noise_scale
    z, Cz = sg.T.view[edges], sg.cov.view[edges] * noise_scale
    decisions: list[Decision | None] = [None] * E
    none_reason = f"no alternative path within {opt.max_hops} hops (runs of up to {sg.R} keyframes)"
    for w in np.flatnonzero(counts == 0):
        decisions[w] = Decision(Verdict.UNVERIFIABLE, none_reason, 0, False)

    # paths through a constraint rejected for now (online) vote only in the χ² majority
    clean = np.ones(len(owner), bool) if alt.tainted is None else ~alt.tainted
    clean_counts = np.bincount(owner[clean], minlength=E)
    agree_all = np.bincount(owner[clean], alt.chi2[clean] / noise_scale <= opt.chi2_gate, E)
    # the IQR test, vectorised over constraints with enough alternatives (padded by NaN)
    by_iqr = clean_counts >= opt.min_alternatives_for_iqr
    sel = by_iqr[owner] & clean
    if np.any(sel):
        o, a_, ca = owner[sel], A[sel], CA[sel]
        rank = np.arange(len(o)) - np.searchsorted(o, o, side="left")
        rows = np.flatnonzero(by_iqr)
        slot = np.searchsorted(rows, o)
        pad = np.full((len(rows), opt.max_alternatives, 6), np.nan)
        ref = np.arctan2(
            np.bincount(slot, np.sin(a_[:, 2]), len(rows)),
            np.bincount(slot, np.cos(a_[:, 2]), len(rows)),
        )
        pad[slot, rank, 0:2] = a_[:, :2]
        pad[slot, rank, 2] = wrap_angle(a_[:, 2] - ref[slot])
        pad[slot, rank, 3:6] = _frame_i_variances(a_[:, 2], ca)
        n_rows = clean_counts[rows]
        ref = ref + _padded_quantile(np.sort(pad[:, :, 2:3], axis=1), n_rows, 0.5)[:, 0]
        pad[slot, rank, 2] = wrap_angle(a_[:, 2] - ref[slot])
        pad = np.sort(pad, axis=1)  # per column; NaN padding sorts last
        zz, czz = z[rows], Cz[rows]
        tested = np.column_stack([zz[:, 0], zz[:, 1], wrap_angle(zz[:, 2] - ref)])
        var_z = _frame_i_variances(zz[:, 2], czz)
        var_alt = _padded_quantile(pad[:, :, 3:6], n_rows, opt.fence_noise_quantile)
        noise = opt.fence_noise_sigma * np.sqrt(var_z + var_alt)
        q1 = _padded_quantile(pad[:, :, 0:3], n_rows, 0.25)
        q3 = _padded_quantile(pad[:, :, 0:3], n_rows, 0.75)
        spread = opt.iqr_k * (q3 - q1) + noise
        low, high = q1 - spread, q3 + spread
        excess = np.maximum(low - tested, tested - high) / np.maximum(spread, 1e-12)
        worst = np.argmax(excess, axis=1)
        for r, w in enumerate(rows):
            n, c = int(clean_counts[w]), int(worst[r])
            if excess[r, c] > 0:
                name, unit = ("x", "y", "θ")[c], ("m", "m", "rad")[c]
                what = "relative to their median" if c == 2 else "in i's frame"
                reason = (
                    f"{name} = {tested[r, c]:.4g} {unit} ({what}) outside the IQR fences "
                    f"[{low[r, c]:.4g}, {high[r, c]:.4g}] of {n} alternative paths"
                )
                decisions[w] = Decision(Verdict.REJECTED, reason, n, True)
            elif opt.iqr_with_chi2_majority and 2 * agree_all[w] < n:
                reason = (
                    f"inside the IQR fences of {n} alternative paths, but disagrees with "
                    f"{n - int(agree_all[w])} of them (χ² gate {opt.chi2_gate:.4g})"
                )
                decisions[w] = Decision(Verdict.REJECTED, reason, n, True)
            else:
                reason = f"x, y, θ inside the IQR fences of {n} alternative paths"
                decisions[w] = Decision(Verdict.ADMITTED, reason, n, True)

    # the χ² fallback for constraints with few alternatives
    sel = ~by_iqr[owner]
    if np.any(sel):
        o, d2 = owner[sel], alt.chi2[sel] / noise_scale
        agree = np.bincount(o, d2 <= opt.chi2_gate, E)
        for w in np.flatnonzero((counts > 0) & ~by_iqr):
            n, ok = int(counts[w]), int(agree[w])
            shown = ", ".join(f"{x:.3g}" for x in d2[o == w][:4])
            detail = f"χ² {shown} against the gate {opt.chi2_gate:.4g}"
            if 2 * ok >= n:
                reason = f"agrees with {ok} of {n} alternative paths ({detail})"
                decisions[w] = Decision(Verdict.ADMITTED, reason, n, False)
            else:
                reason = f"disagrees with {n - ok} of {n} alternative paths ({detail})"
                decisions[w] = Decision(Verdict.REJECTED, reason, n, False)
    return decisions  # type: ignore[return-value]


def _padded_quantile(sorted_rows: NDArray, counts: NDArray, q: float) -> NDArray:
    """Quantile `q` (linear interpolation, numpy's default) of each row of `(E, K, c)`
    values sorted along axis 1, of which the first `counts[e]` are valid."""
    position = q * (counts - 1.0)
    below = np.floor(position).astype(np.int64)
    above = np.minimum(below + 1, counts - 1)
    frac = (position - below)[:, None]
    rows = np.arange(len(counts))
    return sorted_rows[rows, below] * (1.0 - frac) + sorted_rows[rows, above] * frac


def _frame_i_variances(theta: NDArray, C: NDArray) -> NDArray:
    """`(n, 3)` variances of `(x, y, θ)` in the start frame, from right-perturbation
    covariances `(n, 3, 3)` of poses with headings `theta`."""
    c, s = np.cos(theta), np.sin(theta)
    cxx, cxy, cyy = C[:, 0, 0], C[:, 0, 1], C[:, 1, 1]
    var_x = c * c * cxx - 2 * c * s * cxy + s * s * cyy
    var_y = s * s * cxx + 2 * c * s * cxy + c * c * cyy
    return np.column_stack([var_x, var_y, C[:, 2, 2]])
