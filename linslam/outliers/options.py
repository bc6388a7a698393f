"""The §5 test's settings and its results: options, verdicts, the report, verdict changes.

Data only: the path search, the decision rule, the batch test and the online filter all
read `OutlierOptions`, and none of them imports another to get it.
"""

from __future__ import annotations

from dataclasses import dataclass
from enum import IntEnum
from typing import Literal

import numpy as np
from numpy.typing import NDArray
from pydantic import BaseModel, ConfigDict, Field, model_validator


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
