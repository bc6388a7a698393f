"""Outlier rejection before constraints enter the linear system (§5).

The linear system `L p = 0` cannot wear a robust cost (§5: a robust kernel would make it
non-linear), so constraints are screened before they enter it. A constraint `T_ik` is
compared with the same relative pose obtained along other paths of the constraint graph
`G_T`: parallel constraints, 2-hop and 3-hop paths (§5's `T_12^1 … T_12^9`), paths through
constraints of low prior outlier probability first (§5: 0.1 / 0.2 / 0.3 by variance band).
It is flagged when its `(x, y, θ)` falls outside the IQR fences of the alternatives.

Readings (DESIGN.md "Outliers (§5)" and issue 3), each a deliberate choice:

- **A hop is one constraint or one run of odometry.** Taken literally (a hop = one
  constraint), a loop closure between two parts of a trajectory visited twice has no
  alternative path at all. A run of up to `max_run_keyframes` consecutive odometry
  constraints therefore counts as one hop; runs of up to `2·max_run` count as two hops.
  Runs are composed in O(1) from prefix products of the odometry chain
  (`T_a_b = T_0_a⁻¹ T_0_b`), and so are their covariances (prefix sums of the step
  covariances carried to the chain's frame).
- **Odometry is trusted.** The odometry chain (one odometry constraint between each pair of
  consecutive keyframes) is the backbone the runs are made of; it is not tested and its
  verdict is ADMITTED with the reason "odometry chain (trusted)". Every other constraint —
  loop closures, and odometry constraints parallel to the chain — is tested.
- **Priors.** The variance of a constraint is `PoseGraph.translation_variance` (the seed's one
  σ² per transform). Band thresholds default to the terciles of the graph's own variances
  (`variance_thresholds_m2` fixes them). A run hop counts as one hop of the lowest band (the
  chain is trusted); among equal-prior paths, fewer hops and shorter runs come first.
- **The test.** With at least `min_alternatives_for_iqr` (8) alternatives: for each of `x`,
  `y` (the translation in `i`'s frame) and `θ` (relative to the alternatives' median,
  wrapped), the fences are `Q1 - k·IQR` and `Q3 + k·IQR` of the alternatives, each widened by
  `fence_noise_sigma` standard deviations of the tested constraint's own noise plus the
  median alternative's (alternatives that share their constraints can agree more tightly than
  one noisy measurement can match; without the widening, good constraints fall outside).
  With fewer alternatives the quartiles of so few values are pulled apart by one or two paths
  through other false closures: each alternative is compared with the constraint by a χ²
  gate on their difference, with the two covariances summed, and the constraint is admitted
  when at least half of them agree.
- **Noise calibration.** The covariances of real data sets are often far off (intel's are
  ~300 times too large for its data: constraints agree with their alternatives at a median χ²
  of 0.008 against 2.37 for χ²(3)). Gates and fence widening use the file's covariances
  times `noise_scale`, the median χ² of all constraint/alternative pairs over the χ²(3)
  median (robust while most pairs are inliers; `calibrate_noise=False` keeps the file's).
- **Unverifiable.** A constraint with no alternative path within the hop budget cannot be
  checked by §5's paths. Batch mode then runs an *extended search*: up to `extended_paths`
  shortest paths of up to `extended_max_hops` hops through the odometry chain and the
  ADMITTED constraints only (support must come from verified constraints), sharing no
  constraint, judged by the χ² majority. (On manhattan two true closures need 4 and 5 hops;
  left out, they alone raise the χ² over the file's edges by 1.57x.) What is still without
  any path is UNVERIFIABLE; `unverifiable="exclude"` (the default) keeps it out of the
  system — §5 admits only what other paths confirm, and a false closure let in can wreck the
  map — and `"admit"` lets it in. Online, such a constraint is PENDING and is re-examined as
  support arrives; `OnlineOutlierFilter.resolve_pending` runs the extended search on demand.
- **Passes.** Pass 1 lets every constraint serve in the paths of the others; pass 2 (and on,
  up to `passes`) repeats the test with the constraints rejected by the previous pass taken
  out of the paths, so a false closure once rejected no longer spoils the alternatives of
  the true ones.
- **Online revision rule.** A verdict reached by the IQR test on at least
  `min_alternatives_for_iqr` alternatives is final. A PENDING verdict, or one reached by the
  χ² fallback on fewer alternatives, is provisional: it is re-examined each time a new
  constraint arrives whose ends lie within two hops of both of its ends. A final rejection
  takes a constraint out of every path; provisional verdicts (even rejections) still serve,
  so that one early false closure cannot veto every true one after it. Every change of
  verdict is queued for the solver (`take_changes`): →ADMITTED means add it, ADMITTED→
  means remove it.
"""

from __future__ import annotations

import logging
import math
from dataclasses import dataclass
from enum import IntEnum
from typing import Literal

import numpy as np
from numpy.typing import ArrayLike, NDArray
from pydantic import BaseModel, ConfigDict, Field, model_validator

from linslam.errors import InputError
from linslam.graph import EdgeKind, PoseGraph
from linslam.outliers.paths import Alternatives, Buffer, SupportGraph, adjoint, carry
from linslam.se2 import between_batch, inverse_batch, rotate_batch, wrap_angle

logger = logging.getLogger(__name__)


class Verdict(IntEnum):
    """What the outlier test decided about one constraint."""

    ADMITTED = 0
    REJECTED = 1
    PENDING = 2  # online: no alternative path yet, re-examined as constraints arrive
    UNVERIFIABLE = 3  # batch: no alternative path in the whole graph


class OutlierOptions(BaseModel):
    """Settings of the §5 outlier test. Defaults were measured on intel and manhattan."""

    model_config = ConfigDict(frozen=True, extra="forbid")

    max_run_keyframes: int = Field(40, ge=1, description="longest odometry run that is one hop")
    max_hops: int = Field(3, ge=1, le=3, description="longest alternative path, in hops")
    max_alternatives: int = Field(32, ge=1, description="alternative paths kept per constraint")
    iqr_k: float = Field(1.5, gt=0, description="fences at Q1 - k·IQR and Q3 + k·IQR")
    min_alternatives_for_iqr: int = Field(8, ge=2, description="fewer: the χ² fallback")
    fence_noise_sigma: float = Field(5.0, ge=0, description="fence widening, in noise σ")
    fence_noise_quantile: float = Field(
        0.5, ge=0, le=1, description="which alternative's variance widens the fences"
    )
    chi2_gate: float = Field(25.0, gt=0, description="fallback gate (3 dof, p = 1.5e-5)")
    prior_probabilities: tuple[float, float, float] = (0.1, 0.2, 0.3)
    variance_thresholds_m2: tuple[float, float] | None = Field(
        None, description="σ² band limits (m²); None: terciles of the graph's variances"
    )
    unverifiable: Literal["exclude", "admit"] = "exclude"
    passes: int = Field(2, ge=1, description="repeat without the rejected constraints")
    calibrate_noise: bool = Field(True, description="rescale covariances to the data")
    extended_max_hops: float = Field(
        6.0, ge=0, description="longer search for the unverifiable; 0: none"
    )
    extended_paths: int = Field(3, ge=1, description="constraint-disjoint longer paths")
    iqr_with_chi2_majority: bool = Field(
        False, description="inside the fences, still reject if most alternatives disagree"
    )

    @model_validator(mode="after")
    def _check(self) -> OutlierOptions:
        p = self.prior_probabilities
        if not all(0.0 <= q < 1.0 for q in p):
            raise ValueError(f"prior_probabilities must lie in [0, 1), got {p}")
        t = self.variance_thresholds_m2
        if t is not None and not (0.0 <= t[0] <= t[1]):
            raise ValueError(f"variance_thresholds_m2 must be ordered and >= 0, got {t}")
        return self


@dataclass(frozen=True, eq=False)
class OutlierReport:
    """The verdict on every constraint of a graph (§5). Nothing is dropped: the solver
    builds on `admitted_mask`, and the rest stays here with its reason.

    Attributes:
        verdicts: `(M,)` `Verdict` values, aligned with the graph's constraints.
        reasons: `(M,)` why: the component, the fences and the value for a rejection.
        num_alternatives: `(M,)` alternative paths each constraint was compared with.
        tested_mask: `(M,)` false on the trusted odometry chain.
        prior_probability: `(M,)` the prior outlier probability by variance band.
        noise_scale: the factor the file's covariances were multiplied by in the test.
        unverifiable: the policy that decided what UNVERIFIABLE means for `admitted_mask`.
    """

    verdicts: NDArray[np.int8]
    reasons: tuple[str, ...]
    num_alternatives: NDArray[np.int64]
    tested_mask: NDArray[np.bool_]
    prior_probability: NDArray[np.float64]
    noise_scale: float = 1.0
    unverifiable: Literal["exclude", "admit"] = "exclude"

    @property
    def admitted_mask(self) -> NDArray[np.bool_]:
        """`(M,)` the constraints that enter the linear system."""
        admitted = self.verdicts == Verdict.ADMITTED
        if self.unverifiable == "admit":
            admitted |= self.verdicts == Verdict.UNVERIFIABLE
        return admitted

    @property
    def flagged_mask(self) -> NDArray[np.bool_]:
        """`(M,)` the constraints kept out of the system (rejected, or unverifiable when
        the policy excludes them)."""
        return ~self.admitted_mask

    def counts(self) -> dict[str, int]:
        v = self.verdicts
        return {
            "tested": int(self.tested_mask.sum()),
            "admitted": int(np.sum(self.tested_mask & (v == Verdict.ADMITTED))),
            "rejected": int(np.sum(v == Verdict.REJECTED)),
            "unverifiable": int(np.sum(v == Verdict.UNVERIFIABLE)),
            "pending": int(np.sum(v == Verdict.PENDING)),
            "flagged": int(self.flagged_mask.sum()),
        }


@dataclass(frozen=True)
class VerdictChange:
    """One revision of an online verdict: `edge` is the constraint's arrival number."""

    edge: int
    i_id: int
    k_id: int
    old: Verdict
    new: Verdict
    reason: str


# --- priors ---------------------------------------------------------------------------------


def variance_thresholds(variance_m2: ArrayLike) -> tuple[float, float]:
    """The default band limits: the terciles of the given variances (m²)."""
    v = np.asarray(variance_m2, dtype=np.float64)
    if len(v) == 0:
        return (math.inf, math.inf)
    t1, t2 = np.percentile(v, [100.0 / 3.0, 200.0 / 3.0])
    return (float(t1), float(t2))


def prior_outlier_probability(
    variance_m2: ArrayLike,
    thresholds_m2: tuple[float, float],
    probabilities: tuple[float, float, float] = (0.1, 0.2, 0.3),
) -> NDArray[np.float64]:
    """§5's prior outlier probability by variance band.

    `p[0]` when `σ² <= t1`, `p[1]` when `t1 < σ² <= t2`, else `p[2]` (the seed writes strict
    `<`; `<=` keeps a graph of equal variances, e.g. city10000, in the lowest band).
    """
    v = np.asarray(variance_m2, dtype=np.float64)
    band = (v > thresholds_m2[0]).astype(np.intp) + (v > thresholds_m2[1])
    return np.asarray(probabilities, dtype=np.float64)[band]


@dataclass
class _Decision:
    verdict: Verdict
    reason: str
    num_alternatives: int
    by_iqr: bool


_CHI2_3DOF_MEDIAN = 2.365974  # scipy.stats.chi2(3).median()


def calibrate_noise_scale(chi2_values: ArrayLike, min_pairs: int = 50) -> float:
    """The factor that makes the file's covariances match the data: the median χ² of
    constraints against their alternative paths over the χ²(3) median.

    Real data sets are often far off (intel: the optimum's χ² is 45 over 2352 degrees of
    freedom; constraints agree with their alternatives at a median χ² of 0.008). The median
    is robust to outliers as long as most pairs are inliers. Clipped to [1e-6, 1e6]; 1 when
    there are fewer than `min_pairs` values to calibrate on.
    """
    values = np.asarray(chi2_values, dtype=np.float64)
    if len(values) < min_pairs:
        return 1.0
    return float(np.clip(np.median(values) / _CHI2_3DOF_MEDIAN, 1e-6, 1e6))


# --- the §5 test -----------------------------------------------------------------------------


def _decide(sg: SupportGraph, alt: Alternatives, noise_scale: float = 1.0) -> list[_Decision]:
    """The §5 test of each constraint against its alternatives; every covariance is
    multiplied by `noise_scale` (see `calibrate_noise_scale`)."""
    opt = sg.options
    edges, owner, counts = alt.edges, alt.owner, alt.counts
    E = len(edges)
    A, CA = alt.T, alt.cov * noise_scale
    z, Cz = sg.T.data[edges], sg.cov.data[edges] * noise_scale
    decisions: list[_Decision | None] = [None] * E
    none_reason = f"no alternative path within {opt.max_hops} hops (runs of up to {sg.R} keyframes)"
    for w in np.flatnonzero(counts == 0):
        decisions[w] = _Decision(Verdict.UNVERIFIABLE, none_reason, 0, False)

    agree_all = np.bincount(owner, alt.chi2 / noise_scale <= opt.chi2_gate, E)
    # the IQR test, vectorised over constraints with enough alternatives (padded by NaN)
    by_iqr = counts >= opt.min_alternatives_for_iqr
    sel = by_iqr[owner]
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
        n_rows = counts[rows]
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
            n, c = int(counts[w]), int(worst[r])
            if excess[r, c] > 0:
                name, unit = ("x", "y", "θ")[c], ("m", "m", "rad")[c]
                what = "relative to their median" if c == 2 else "in i's frame"
                reason = (
                    f"{name} = {tested[r, c]:.4g} {unit} ({what}) outside the IQR fences "
                    f"[{low[r, c]:.4g}, {high[r, c]:.4g}] of {n} alternative paths"
                )
                decisions[w] = _Decision(Verdict.REJECTED, reason, n, True)
            elif opt.iqr_with_chi2_majority and 2 * agree_all[w] < n:
                reason = (
                    f"inside the IQR fences of {n} alternative paths, but disagrees with "
                    f"{n - int(agree_all[w])} of them (χ² gate {opt.chi2_gate:.4g})"
                )
                decisions[w] = _Decision(Verdict.REJECTED, reason, n, True)
            else:
                reason = f"x, y, θ inside the IQR fences of {n} alternative paths"
                decisions[w] = _Decision(Verdict.ADMITTED, reason, n, True)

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
                decisions[w] = _Decision(Verdict.ADMITTED, reason, n, False)
            else:
                reason = f"disagrees with {n - ok} of {n} alternative paths ({detail})"
                decisions[w] = _Decision(Verdict.REJECTED, reason, n, False)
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


# --- batch -----------------------------------------------------------------------------------


def _chain_edges(graph: PoseGraph) -> NDArray[np.int64]:
    """`(N,)` per node `n > 0` the odometry constraint joining `n - 1` and `n` (the first one
    if there are several), -1 where the chain breaks (and at node 0)."""
    chain = np.full(graph.num_nodes, -1, np.int64)
    odo = np.flatnonzero(
        (graph.kind == EdgeKind.ODOMETRY) & (np.abs(graph.edge_k - graph.edge_i) == 1)
    )
    later = np.maximum(graph.edge_i[odo], graph.edge_k[odo])
    nodes, first = np.unique(later, return_index=True)
    chain[nodes] = odo[first]
    return chain


def _support_graph_of(
    graph: PoseGraph, options: OutlierOptions
) -> tuple[SupportGraph, NDArray[np.float64], NDArray[np.bool_]]:
    sg = SupportGraph(options)
    n, m = graph.num_nodes, graph.num_edges
    chain = _chain_edges(graph)
    cov = graph.covariance()
    # steps T_{n-1,n} and their covariances, inverted where the edge points backwards
    step_T = np.zeros((n, 3))
    step_C = np.zeros((n, 3, 3))
    has = chain >= 0
    ce = chain[has]
    backwards = graph.edge_i[ce] > graph.edge_k[ce]
    T_step, C_step = graph.T_ik[ce].copy(), cov[ce].copy()
    if np.any(backwards):
        C_step[backwards] = carry(adjoint(T_step[backwards]), C_step[backwards])
        T_step[backwards] = inverse_batch(T_step[backwards])
    step_T[has], step_C[has] = T_step, C_step
    seg = np.cumsum(~has) - 1
    # global prefix products (breaks as identity steps), re-anchored at each segment start
    theta = np.cumsum(step_T[:, 2])
    heading_before = np.concatenate([[0.0], theta[:-1]])
    xy = np.cumsum(rotate_batch(heading_before, step_T[:, :2]), axis=0)
    G = np.column_stack([xy, wrap_angle(theta)])
    starts = np.flatnonzero(~has)
    P = between_batch(G[starts[seg]], G)
    Q = carry(adjoint(P), step_C)
    Q[~has] = 0.0
    sg.seg.set_all(seg)
    sg.P.set_all(P)
    sg.S.set_all(np.cumsum(Q, axis=0))
    sg.adj = [[] for _ in range(n)]

    variance = graph.translation_variance()
    thresholds = options.variance_thresholds_m2 or variance_thresholds(variance)
    prior = prior_outlier_probability(variance, thresholds, options.prior_probabilities)
    is_chain = np.zeros(m, bool)
    is_chain[ce] = True
    sg.ei.set_all(graph.edge_i)
    sg.ek.set_all(graph.edge_k)
    sg.T.set_all(graph.T_ik)
    sg.cov.set_all(cov)
    sg.cost.set_all(-np.log1p(-prior))
    sg.usable.set_all(~is_chain)
    sg.is_constraint.set_all(~is_chain)
    for e in np.flatnonzero(~is_chain):
        i, k = int(graph.edge_i[e]), int(graph.edge_k[e])
        sg.adj[i].append((k, int(e), 0))
        sg.adj[k].append((i, int(e), 1))
    sg.build_csr()
    return sg, prior, is_chain


def detect_outliers(graph: PoseGraph, options: OutlierOptions | None = None) -> OutlierReport:
    """Test every constraint of `graph` against its alternative paths (§5), in batch.

    Args:
        graph: the pose graph; the odometry chain is trusted, every other constraint tested.
        options: the test's settings (defaults: `OutlierOptions()`).

    Returns:
        The verdict, reason and number of alternatives of every constraint.
    """
    options = options or OutlierOptions()
    sg, prior, is_chain = _support_graph_of(graph, options)
    m = graph.num_edges
    verdicts = np.full(m, Verdict.ADMITTED, np.int8)
    reasons = ["odometry chain (trusted)"] * m
    counts = np.zeros(m, np.int64)
    tested = np.flatnonzero(~is_chain)
    noise_scale = 1.0
    for p in range(options.passes):
        before = verdicts.copy()
        if p > 0:
            usable = sg.usable.data
            usable[tested] = verdicts[tested] != Verdict.REJECTED
        alt = sg.alternatives(tested)
        if p == 0 and options.calibrate_noise:
            noise_scale = calibrate_noise_scale(alt.chi2)
        for e, d in zip(tested, _decide(sg, alt, noise_scale), strict=True):
            verdicts[e], reasons[e], counts[e] = d.verdict, d.reason, d.num_alternatives
        changed = int(np.sum(before != verdicts))
        logger.debug("outlier pass %d: %d verdicts changed", p + 1, changed)
        if p > 0 and changed == 0:
            break
    unverified = tested[verdicts[tested] == Verdict.UNVERIFIABLE]
    if options.extended_max_hops > 0 and len(unverified):
        allowed = np.zeros(m, bool)
        allowed[tested] = verdicts[tested] == Verdict.ADMITTED
        alt = sg.extended_alternatives(unverified, allowed, noise_scale)
        for e, d in zip(unverified, _decide(sg, alt, noise_scale), strict=True):
            if d.verdict == Verdict.UNVERIFIABLE:
                reasons[e] = (
                    f"{d.reason}, nor within {options.extended_max_hops:g} through admitted "
                    "constraints"
                )
            else:
                verdicts[e], counts[e] = d.verdict, d.num_alternatives
                reasons[e] = (
                    f"extended search (up to {options.extended_max_hops:g} hops): {d.reason}"
                )
    return OutlierReport(
        verdicts=verdicts,
        reasons=tuple(reasons),
        num_alternatives=counts,
        tested_mask=~is_chain,
        prior_probability=prior,
        noise_scale=noise_scale,
        unverifiable=options.unverifiable,
    )


def admitted_graph(graph: PoseGraph, report: OutlierReport) -> PoseGraph:
    """The graph with only the admitted constraints: what the solver builds on."""
    return graph.with_edges(report.admitted_mask)


def evaluate_rejection(report: OutlierReport, injected_mask: ArrayLike) -> dict[str, float | int]:
    """Score a report against the truth of which constraints were injected as outliers.

    Returns `injected`, `flagged`, `true_positives`, `false_positives`, `recall`,
    `precision` (1.0 when nothing was flagged), and the verdict counts.
    """
    injected = np.asarray(injected_mask, dtype=bool)
    if injected.shape != report.verdicts.shape:
        raise InputError(
            f"injected_mask has {injected.size} entries for {report.verdicts.size} constraints"
        )
    flagged = report.flagged_mask
    tp = int(np.sum(flagged & injected))
    fp = int(np.sum(flagged & ~injected))
    n_injected, n_flagged = int(injected.sum()), int(flagged.sum())
    counts = report.counts()
    return {
        "injected": n_injected,
        "flagged": n_flagged,
        "true_positives": tp,
        "false_positives": fp,
        "recall": tp / n_injected if n_injected else 1.0,
        "precision": tp / n_flagged if n_flagged else 1.0,
        "rejected": counts["rejected"],
        "unverifiable": counts["unverifiable"],
    }


# --- online ----------------------------------------------------------------------------------


def _covariance_of(information: ArrayLike, where: str) -> NDArray[np.float64]:
    info = np.asarray(information, dtype=np.float64)
    if info.shape != (3, 3) or not np.all(np.isfinite(info)):
        raise InputError(f"{where}: the information matrix must be a finite 3x3 matrix")
    if np.abs(info - info.T).max() > 1e-9 * max(np.abs(info).max(), 1.0):
        raise InputError(f"{where}: the information matrix is not symmetric")
    try:
        np.linalg.cholesky(info)
    except np.linalg.LinAlgError:
        raise InputError(f"{where}: the information matrix is not positive definite") from None
    return np.linalg.inv(info)


def _pose_of(T_ik: ArrayLike, where: str) -> NDArray[np.float64]:
    T = np.asarray(T_ik, dtype=np.float64).reshape(-1)
    if T.shape != (3,) or not np.all(np.isfinite(T)):
        raise InputError(f"{where}: the relative pose must be 3 finite numbers [x, y, θ]")
    return T


class OnlineOutlierFilter:
    """The §5 test as keyframes and constraints arrive (DESIGN.md "Online").

    Feed keyframes in order with `add_odometry` (or `add_keyframe` to start a new chain
    segment) and every other constraint with `add_constraint`. Each constraint is examined
    on arrival with what has arrived so far: without an alternative path it is PENDING.
    Verdicts are revised by the rule in the module docstring: PENDING and χ²-fallback
    verdicts are provisional and are re-examined when a constraint arrives within two hops
    of both their ends; IQR verdicts are final. Provisional verdicts (even rejections) still
    serve in paths, so that one early false closure cannot veto every true one that follows;
    a final rejection does not.

    Edges are numbered in arrival order, odometry included (the numbering a `PoseGraph`
    replayed in that order would have). `take_changes` returns the revisions since its last
    call; a new constraint counts as PENDING before its first verdict, so the solver's rule
    is: a constraint is in the system exactly when its latest verdict is ADMITTED.
    """

    def __init__(self, options: OutlierOptions | None = None) -> None:
        self.options = options or OutlierOptions()
        self._sg = SupportGraph(self.options)
        self._sg.online = True
        self._index: dict[int, int] = {}
        self._node_ids: list[int] = []
        self._edge_ids: list[tuple[int, int]] = []
        self._verdict: list[Verdict] = []
        self._reason: list[str] = []
        self._num_alternatives: list[int] = []
        self._final: list[bool] = []
        self._extended: list[bool] = []  # verdict reached by the extended search
        self._is_constraint: list[bool] = []  # false on the odometry chain
        self._provisional: set[int] = set()  # edges whose verdict may still change
        self._changes: list[VerdictChange] = []
        self._variances = Buffer((), np.float64)
        self._thresholds = self.options.variance_thresholds_m2
        self._thresholds_at = 0
        self._chi2 = Buffer((), np.float64)
        self._noise_scale = 1.0
        self._calibrated_at = 0
        self.arrival_order: NDArray[np.int64] | None = None  # set by `replay_online`

    # -- input --

    def add_keyframe(self, node_id: int) -> None:
        """A keyframe with no odometry from the previous one: a new chain segment."""
        node_id = int(node_id)
        if node_id in self._index:
            raise InputError(f"keyframe {node_id} was already added")
        self._index[node_id] = self._sg.append_node(None, None)
        self._node_ids.append(node_id)

    def add_odometry(self, i_id: int, k_id: int, T_ik: ArrayLike, information: ArrayLike) -> int:
        """Odometry from the last keyframe `i_id` to the new keyframe `k_id` (or from the new
        one to the last). Trusted: always ADMITTED. Returns the edge number."""
        i_id, k_id = int(i_id), int(k_id)
        where = f"odometry {i_id} -> {k_id}"
        T = _pose_of(T_ik, where)
        cov = _covariance_of(information, where)
        if not self._node_ids:
            self.add_keyframe(i_id)
        last = self._node_ids[-1]
        if i_id == last and k_id not in self._index:
            T_step, C_step, new = T, cov, k_id
        elif k_id == last and i_id not in self._index:
            C_step = carry(adjoint(T[None]), cov[None])[0]
            T_step, new = inverse_batch(T), i_id
        else:
            raise InputError(
                f"{where}: odometry must join the last keyframe ({last}) to a new one; "
                "give constraints between known keyframes to add_constraint"
            )
        self._index[new] = self._sg.append_node(T_step, C_step)
        self._node_ids.append(new)
        e = self._sg.append_edge(self._index[i_id], self._index[k_id], T, cov, 0.0, False)
        self._record_new(i_id, k_id, Verdict.ADMITTED, "odometry chain (trusted)", True)
        return e

    def add_constraint(
        self,
        i_id: int,
        k_id: int,
        T_ik: ArrayLike,
        information: ArrayLike,
        kind: EdgeKind = EdgeKind.LOOP,
    ) -> int:
        """A constraint between two known keyframes: tested now, and revised later as the
        rule says. Returns the edge number (its verdict: `verdict(edge)`)."""
        i_id, k_id = int(i_id), int(k_id)
        where = f"constraint {i_id} -> {k_id}"
        for node in (i_id, k_id):
            if node not in self._index:
                raise InputError(f"{where}: keyframe {node} has not been added yet")
        if i_id == k_id:
            raise InputError(f"{where} joins a keyframe to itself")
        T = _pose_of(T_ik, where)
        cov = _covariance_of(information, where)
        variance = 0.5 * (cov[0, 0] + cov[1, 1])
        self._variances.append(variance)
        prior = prior_outlier_probability([variance], self._current_thresholds())[0]
        i, k = self._index[i_id], self._index[k_id]
        e = self._sg.append_edge(i, k, T, cov, -math.log1p(-prior), True)
        self._record_new(i_id, k_id, Verdict.PENDING, "not examined yet", False)

        # the new constraint, and the provisional ones it may support (both ends within two
        # hops of it), examined together
        affected = sorted(self._within_two_hops(i, k) - {e})
        alt = self._sg.alternatives([e, *affected])
        self._chi2.append_many(alt.chi2[alt.owner == 0])
        self._apply(alt)
        return e

    # -- output --

    def verdict(self, edge: int) -> Verdict:
        return self._verdict[edge]

    def reason(self, edge: int) -> str:
        return self._reason[edge]

    @property
    def num_edges(self) -> int:
        return len(self._verdict)

    @property
    def verdicts(self) -> NDArray[np.int8]:
        """`(M,)` current verdicts in arrival order."""
        return np.asarray(self._verdict, dtype=np.int8)

    @property
    def admitted_mask(self) -> NDArray[np.bool_]:
        return self.verdicts == Verdict.ADMITTED

    def take_changes(self) -> list[VerdictChange]:
        """The verdict changes since the last call, oldest first."""
        changes, self._changes = self._changes, []
        return changes

    # -- internals --

    def _current_thresholds(self) -> tuple[float, float]:
        if self.options.variance_thresholds_m2 is not None:
            return self.options.variance_thresholds_m2
        n = self._variances.n
        # terciles of the variances seen so far, refreshed as their number grows by 10%
        if self._thresholds is None or n >= 1.1 * self._thresholds_at + 1:
            self._thresholds = variance_thresholds(self._variances.data)
            self._thresholds_at = n
        return self._thresholds

    def _scale(self) -> float:
        if not self.options.calibrate_noise:
            return 1.0
        n = self._chi2.n
        if n >= 1.1 * self._calibrated_at + 1:
            self._noise_scale = calibrate_noise_scale(self._chi2.data)
            self._calibrated_at = n
        return self._noise_scale

    def _record_new(self, i_id: int, k_id: int, verdict: Verdict, reason: str, final: bool):
        self._is_constraint.append(not final)
        self._extended.append(False)
        self._edge_ids.append((i_id, k_id))
        self._verdict.append(verdict)
        self._reason.append(reason)
        self._num_alternatives.append(0)
        self._final.append(final)

    def _apply(self, alt: Alternatives, extended: bool = False) -> None:
        sg = self._sg
        for e, d in zip(alt.edges.tolist(), _decide(sg, alt, self._scale()), strict=True):
            if d.verdict == Verdict.UNVERIFIABLE and (extended or self._extended[e]):
                continue  # nothing new: keep the verdict (or pending state) it has
            verdict = Verdict.PENDING if d.verdict == Verdict.UNVERIFIABLE else d.verdict
            reason = d.reason if d.verdict != Verdict.UNVERIFIABLE else "pending: " + d.reason
            if extended:
                reason = (
                    f"extended search (up to {self.options.extended_max_hops:g} hops): {reason}"
                )
            old = self._verdict[e]
            self._verdict[e], self._reason[e] = verdict, reason
            self._num_alternatives[e] = d.num_alternatives
            self._final[e] = d.by_iqr
            self._extended[e] = extended
            if d.by_iqr:
                self._provisional.discard(e)
            else:
                self._provisional.add(e)
            # a final rejection takes it out of every path; provisional ones still serve
            sg.usable.data[e] = not (d.by_iqr and verdict == Verdict.REJECTED)
            if verdict != old:
                i_id, k_id = self._edge_ids[e]
                self._changes.append(VerdictChange(e, i_id, k_id, old, verdict, reason))

    def resolve_pending(self) -> None:
        """Give every PENDING constraint the batch mode's extended search: longer paths
        through ADMITTED constraints only (e.g. at the end of a run, for closures no later
        constraint will support). Its changes are queued like any other; a constraint it
        cannot resolve stays PENDING. The verdicts it reaches stay provisional."""
        pending = [e for e, v in enumerate(self._verdict) if v == Verdict.PENDING]
        if not pending or self.options.extended_max_hops <= 0:
            return
        allowed = (self.verdicts == Verdict.ADMITTED) & np.asarray(self._is_constraint)
        alt = self._sg.extended_alternatives(pending, allowed, self._scale())
        self._apply(alt, extended=True)

    def _within_two_hops(self, i: int, k: int) -> set[int]:
        """Provisional edges whose two ends both lie within two hops of node i or node k."""
        if not self._provisional:
            return set()
        sg, R = self._sg, self._sg.R
        adj, seg, n = sg.adj, sg.seg.data, sg.seg.n

        def window(x: int, lo_x: int, hi_x: int) -> tuple[int, int]:
            lo, hi = max(0, lo_x - R), min(n - 1, hi_x + R)
            while seg[lo] != seg[x]:
                lo += 1
            while seg[hi] != seg[x]:
                hi -= 1
            return lo, hi

        level1 = [window(i, i, i), window(k, k, k)]
        points1 = {o for s in (i, k) for (o, _, _) in adj[s]}
        intervals = [window(lo, lo, hi) for lo, hi in level1]
        points: set[int] = set(points1)
        for lo, hi in level1:
            for x in range(lo, hi + 1):
                points.update(o for (o, _, _) in adj[x])
        for q in points1:
            intervals.append(window(q, q, q))
            points.update(o for (o, _, _) in adj[q])
        intervals.extend((q, q) for q in points)
        bounds = np.asarray(intervals, dtype=np.int64)
        # reachable nodes as a mask: +1 at each interval start, -1 after its end
        mark = np.zeros(n + 1, np.int64)
        np.add.at(mark, bounds[:, 0], 1)
        np.add.at(mark, bounds[:, 1] + 1, -1)
        inside = np.cumsum(mark[:n]) > 0
        edges = np.fromiter(self._provisional, dtype=np.int64, count=len(self._provisional))
        near = inside[sg.ei.data[edges]] & inside[sg.ek.data[edges]]
        return set(edges[near].tolist())


def replay_online(graph: PoseGraph, options: OutlierOptions | None = None) -> OnlineOutlierFilter:
    """Feed `graph` to an `OnlineOutlierFilter` in keyframe order: keyframe `n` with its
    odometry, then every other constraint whose later end is `n`. Edge numbers in the filter
    follow that arrival order; `arrival_order` of the result maps them to graph edges."""
    flt = OnlineOutlierFilter(options)
    chain = _chain_edges(graph)
    is_chain = np.zeros(graph.num_edges, bool)
    is_chain[chain[chain >= 0]] = True
    later = np.maximum(graph.edge_i, graph.edge_k)
    others = np.flatnonzero(~is_chain)
    others = others[np.argsort(later[others], kind="stable")]
    arrival: list[int] = []
    ids = graph.node_ids
    cursor = 0
    for n in range(graph.num_nodes):
        e = int(chain[n])
        if e < 0:
            flt.add_keyframe(int(ids[n]))
        else:
            flt.add_odometry(
                int(ids[graph.edge_i[e]]),
                int(ids[graph.edge_k[e]]),
                graph.T_ik[e],
                graph.information[e],
            )
            arrival.append(e)
        while cursor < len(others) and later[others[cursor]] == n:
            e = int(others[cursor])
            flt.add_constraint(
                int(ids[graph.edge_i[e]]),
                int(ids[graph.edge_k[e]]),
                graph.T_ik[e],
                graph.information[e],
                EdgeKind(int(graph.kind[e])),
            )
            arrival.append(e)
            cursor += 1
    flt.arrival_order = np.asarray(arrival, dtype=np.int64)
    return flt
