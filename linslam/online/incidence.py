"""Which constraints touch a set of keyframes, in time proportional to the answer.

`Incidence` keeps, per keyframe, the constraints with an end there (compressed rows over the
constraints up to its last rebuild) and scans the few that arrived since; it is rebuilt once
those exceed a fixed share of the graph, so its upkeep is amortised O(log M) per constraint
and a query costs the constraints it finds plus that share at most. Used by the online
linear stage's local solves (`linslam.online.linear`), whose regions are small parts of a
large graph: a mask over every keyframe and constraint per try would cost O(N + M).
"""

from __future__ import annotations

import numpy as np
from numpy.typing import NDArray

#: The constraints since the last rebuild are scanned per query; past this share of the
#: graph (and `TAIL_MIN`) the index is rebuilt: a query then scans at most ~2 % of M, a
#: rebuild sorts M ends once per 2 % of growth.
TAIL_SHARE = 0.02
TAIL_MIN = 512


class Incidence:
    """Constraints by keyframe (module docstring), over ends `ei`, `ek` that only append."""

    def __init__(self) -> None:
        self._start = np.zeros(1, dtype=np.intp)  # CSR row starts, one row per keyframe
        self._edges = np.zeros(0, dtype=np.intp)  # constraint numbers, by keyframe
        self._indexed = 0  # constraints in the CSR rows
        self._nodes = 0  # keyframes with a CSR row
        self._mark = np.zeros(0, dtype=bool)  # scratch, all False between queries

    def touching(self, ei: NDArray, ek: NDArray, n: int, nodes: NDArray) -> NDArray[np.intp]:
        """Ascending numbers of the constraints (ends `ei`, `ek`, keyframes `0..n-1`) with
        an end in `nodes` (distinct keyframes)."""
        m = len(ei)
        if m - self._indexed > max(TAIL_MIN, TAIL_SHARE * m):
            self._rebuild(ei, ek, n)
        indexed = nodes[nodes < self._nodes]
        first, last = self._start[indexed], self._start[indexed + 1]
        counts = last - first
        # Concatenated ranges first[j]..last[j] without a Python loop.
        offsets = np.repeat(first - (np.cumsum(counts) - counts), counts)
        found = self._edges[offsets + np.arange(int(counts.sum()))]
        if len(self._mark) < n:
            self._mark = np.zeros(2 * n, dtype=bool)
        mark = self._mark
        mark[nodes] = True
        tail_i, tail_k = ei[self._indexed :], ek[self._indexed :]
        tail = np.flatnonzero(mark[tail_i] | mark[tail_k]) + self._indexed
        mark[nodes] = False
        return np.unique(np.concatenate([found, tail]))  # both ends inside: found twice

    def _rebuild(self, ei: NDArray, ek: NDArray, n: int) -> None:
        m = len(ei)
        ends = np.concatenate([ei, ek])
        order = np.argsort(ends, kind="stable")
        self._edges = np.concatenate([np.arange(m), np.arange(m)])[order]
        self._start = np.zeros(n + 1, dtype=np.intp)
        np.cumsum(np.bincount(ends, minlength=n), out=self._start[1:])
        self._indexed, self._nodes = m, n


def union_of_ranges(first: NDArray, stop: NDArray) -> NDArray[np.intp]:
    """Ascending distinct integers of the ranges `first[j] <= x < stop[j]` (empty ranges
    allowed), in time proportional to the ranges and the answer."""
    keep = stop > first
    first, stop = first[keep], stop[keep]
    if len(first) == 0:
        return np.zeros(0, dtype=np.intp)
    order = np.argsort(first, kind="stable")
    first, stop = first[order], np.maximum.accumulate(stop[order])
    # A range opens a new run where it starts past the furthest stop before it.
    opens = np.concatenate([[True], first[1:] > stop[:-1]])
    run_first = first[opens]
    run_stop = stop[np.concatenate([np.flatnonzero(opens)[1:] - 1, [len(first) - 1]])]
    counts = run_stop - run_first
    offsets = np.repeat(run_first - (np.cumsum(counts) - counts), counts)
    return (offsets + np.arange(int(counts.sum()))).astype(np.intp)
