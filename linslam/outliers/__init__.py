"""Outlier rejection before constraints enter the linear system (§5).

The linear system `L p = 0` cannot wear a robust cost (§5: a robust kernel would make it
non-linear), so constraints are screened before they enter it. A constraint `T_ik` is
compared with the same relative pose obtained along other paths of the constraint graph
`G_T`: parallel constraints, 2-hop and 3-hop paths (§5's `T_12^1 … T_12^9`), paths through
constraints of low prior outlier probability first (§5: 0.1 / 0.2 / 0.3 by variance band).
It is flagged when its `(x, y, θ)` falls outside the IQR fences of the alternatives.

    options.py     OutlierOptions, Verdict, OutlierReport, VerdictChange (data only)
    priors.py      prior outlier probability by variance band; the noise calibration
    paths.py       SupportGraph: alternative paths (runs of odometry as hops), composed
    decision.py    the rule: IQR fences with enough alternatives, else a χ² majority
    batch.py       detect_outliers: a whole graph, in passes, then the extended search
    online.py      OnlineOutlierFilter: verdicts as constraints arrive, revised by a rule
    evaluation.py  evaluate_rejection: a report against the injected truth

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
  one noisy measurement can match). With fewer alternatives the quartiles of so few values
  are pulled apart by one or two paths through other false closures: each alternative is
  compared with the constraint by a χ² gate on their difference, with the two covariances
  summed, and the constraint is admitted when at least half of them agree.
- **Noise calibration.** The covariances of real data sets are often far off (intel's, by
  two orders of magnitude: docs/decisions.md). Gates and fence widening use the file's
  covariances times `noise_scale`, the median χ² of all constraint/alternative pairs over
  the χ²(3) median (robust while most pairs are inliers; `calibrate_noise=False` keeps the
  file's).
- **Unverifiable.** A constraint with no alternative path within the hop budget cannot be
  checked by §5's paths. Batch mode then runs an *extended search*: up to `extended_paths`
  shortest paths of up to `extended_max_hops` hops through the odometry chain and the
  ADMITTED constraints only (support must come from verified constraints), sharing no
  constraint, judged by the χ² majority. What is still without any path is UNVERIFIABLE;
  `unverifiable="exclude"` (the default) keeps it out of the system — §5 admits only what
  other paths confirm, and a false closure let in can wreck the map — and `"admit"` lets it
  in. Online, such a constraint is PENDING and is re-examined as support arrives;
  `OnlineOutlierFilter.resolve_pending` runs the extended search on demand.
- **Passes.** Pass 1 lets every constraint serve in the paths of the others; pass 2 (and on,
  up to `passes`) repeats the test with the constraints rejected by the previous pass taken
  out of the paths, so a false closure once rejected no longer spoils the alternatives of
  the true ones.
- **Online revision rule.** A verdict reached by the IQR test on at least
  `min_alternatives_for_iqr` alternatives is final. A PENDING verdict, or one reached by the
  χ² fallback on fewer alternatives, is provisional: it is re-examined each time a new
  constraint arrives whose ends lie within two hops of both of its ends. A final rejection
  takes a constraint out of every path. A provisional rejection still serves in the χ²
  majority, so that a true closure rejected early can still outvote aliased false ones, but
  a path through it has no vote in the IQR fences (nor counts toward their minimum): two or
  three such wild paths among eight pull the quartiles so far apart that a false closure
  fits inside. PENDING and provisionally admitted constraints serve in both, so that
  closures of a new revisit can support one another before any is verified. Every change of
  verdict is queued for the solver (`take_changes`): →ADMITTED means add it, ADMITTED→
  means remove it.
"""

from linslam.outliers.batch import admitted_graph, detect_outliers
from linslam.outliers.evaluation import evaluate_rejection
from linslam.outliers.online import OnlineOutlierFilter, replay_online
from linslam.outliers.options import OutlierOptions, OutlierReport, Verdict, VerdictChange
from linslam.outliers.priors import (
    calibrate_noise_scale,
    prior_outlier_probability,
    variance_thresholds,
)

__all__ = [
    "OnlineOutlierFilter",
    "OutlierOptions",
    "OutlierReport",
    "Verdict",
    "VerdictChange",
    "admitted_graph",
    "calibrate_noise_scale",
    "detect_outliers",
    "evaluate_rejection",
    "prior_outlier_probability",
    "replay_online",
    "variance_thresholds",
]
