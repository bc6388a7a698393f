"""Scoring an outlier report against the truth of which constraints were injected."""

from __future__ import annotations

import numpy as np
from numpy.typing import ArrayLike

from linslam.errors import InputError
from linslam.outliers.options import OutlierReport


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
