"""The keyframes and constraints as they arrived: the buffers every online stage reads.

Keyframes are numbered `0..N-1` in arrival order; constraints in arrival order, each
stored as given (`T_ik`, the pose of `k` in `i`'s frame, with its information).
"""

from __future__ import annotations

import numpy as np

from linslam.errors import InputError
from linslam.graph import PoseGraph
from linslam.rows import Rows


class Arrivals:
    """Constraint ends, measurements, information and kinds, and each keyframe's odometry."""

    def __init__(self) -> None:
        self.ei = Rows(dtype=np.intp)
        self.ek = Rows(dtype=np.intp)
        self.T = Rows((3,))
        self.info = Rows((3, 3))
        self.kind = Rows(dtype=np.int8)
        self.chain_edge = Rows(dtype=np.intp)  # per keyframe: edge to its predecessor (-1 at 0)
        self._graph: PoseGraph | None = None

    @property
    def num_keyframes(self) -> int:
        return self.chain_edge.n

    @property
    def num_constraints(self) -> int:
        return self.ei.n

    def add_keyframe(self, chain_edge: int) -> None:
        """A keyframe, attached to its predecessor by constraint `chain_edge` (-1: the first)."""
        self.chain_edge.append(chain_edge)

    def add_constraint(self, i, k, T, info, kind) -> int:
        """A constraint `(i, k, T_ik)`; returns its arrival number."""
        self._graph = None
        e = self.ei.append(i)
        self.ek.append(k)
        self.T.append(T)
        self.info.append(info)
        self.kind.append(int(kind))
        return e

    def graph(self) -> PoseGraph:
        """The pose graph so far (keyframe ids 0..N-1, constraints in arrival order).

        Built without `PoseGraph.from_edges`'s validation: every constraint was checked when
        it arrived (ends, pose, covariance), and at 10^5 constraints the information
        matrices' check cost ~70 ms per graph, asked for at every joint heading correction.
        """
        if self._graph is None:
            n = self.num_keyframes
            if n == 0:
                raise InputError("the online back-end has no keyframes yet")
            self._graph = PoseGraph(
                node_ids=np.arange(n, dtype=np.int64),
                edge_i=self.ei.view.copy(),
                edge_k=self.ek.view.copy(),
                T_ik=self.T.view.copy(),
                information=self.info.view.copy(),
                kind=self.kind.view.copy(),
                _index=dict(zip(range(n), range(n), strict=True)),
            )
        return self._graph
