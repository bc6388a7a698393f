"""The pose-graph model: keyframes in order and relative-pose constraints between them.

A constraint `T_ik` is the pose of keyframe `k` in keyframe `i`'s frame, with a 3x3
information matrix over `(x, y, θ)` (g2o's convention) and a kind. Keyframes are kept in
keyframe order (ascending id); constraints refer to keyframes by index into that order.
"""

from __future__ import annotations

from dataclasses import dataclass, field, replace
from enum import IntEnum
from functools import cached_property

import numpy as np
from numpy.typing import ArrayLike, NDArray

from linslam.errors import InputError, format_node_list
from linslam.se2 import SE2, align_batch, compose_batch, inverse_batch


def inverse_3x3(A: NDArray[np.float64]) -> NDArray[np.float64]:
    """Row-wise inverse of `(M, 3, 3)` matrices by the adjugate (no per-matrix LAPACK call)."""
    a, b, c = A[:, 0, 0], A[:, 0, 1], A[:, 0, 2]
    d, e, f = A[:, 1, 0], A[:, 1, 1], A[:, 1, 2]
    g, h, i = A[:, 2, 0], A[:, 2, 1], A[:, 2, 2]
    cof = np.stack(
        [
            np.stack([e * i - f * h, c * h - b * i, b * f - c * e], -1),
            np.stack([f * g - d * i, a * i - c * g, c * d - a * f], -1),
            np.stack([d * h - e * g, b * g - a * h, a * e - b * d], -1),
        ],
        -2,
    )
    det = a * cof[:, 0, 0] + b * cof[:, 1, 0] + c * cof[:, 2, 0]
    return cof / det[:, None, None]


def spd_problem(
    matrices: NDArray[np.float64], what: str = "information matrix"
) -> tuple[int, str] | None:
    """The first of `(M, 3, 3)` matrices that is not a finite, symmetric, positive-definite
    `what`, with what is wrong ("an asymmetric information matrix"); None when all are.

    Symmetry and definiteness are judged relative to each matrix's largest entry, so the
    test does not depend on units: asymmetry beyond 1e-9 of it (round-off of an inverse is
    ~1e-16), or a smallest eigenvalue below 1e-12 of it (no constraint is that certain in
    one direction and not another: the system would be singular in double precision).
    """
    matrices = np.asarray(matrices, dtype=np.float64).reshape(-1, 3, 3)
    if len(matrices) == 0:
        return None
    finite = np.all(np.isfinite(matrices.reshape(len(matrices), -1)), axis=1)
    bad = np.flatnonzero(~finite)
    if len(bad):
        return int(bad[0]), f"a non-finite {what}"
    scale = np.abs(matrices).max(axis=(1, 2))
    asymmetry = np.abs(matrices - matrices.transpose(0, 2, 1)).max(axis=(1, 2))
    bad = np.flatnonzero(asymmetry > 1e-9 * scale)
    if len(bad):
        return int(bad[0]), f"an asymmetric {what}"
    smallest = np.linalg.eigvalsh(matrices)[:, 0]
    bad = np.flatnonzero(smallest <= 1e-12 * np.maximum(scale, 1e-300))
    if len(bad):
        e = int(bad[0])
        article = "an" if what[0] in "aeiou" else "a"
        return e, (
            f"{article} {what} that is not positive definite (smallest eigenvalue "
            f"{smallest[e]:.3g}); every constraint needs full rank"
        )
    return None


def check_spd_3x3(matrix, what: str, where: str) -> NDArray[np.float64]:
    """`matrix` as a `(3, 3)` array, or `InputError` unless it is a finite, symmetric,
    positive-definite `what` ("covariance"); `where` names it in the message."""
    arr = np.asarray(matrix, dtype=np.float64)
    if arr.shape != (3, 3):
        raise InputError(f"{where}: the {what} must be a finite 3x3 matrix, got {arr!r}")
    problem = spd_problem(arr[None], what)
    if problem is not None:
        raise InputError(f"{where} has {problem[1]}")
    return arr


class EdgeKind(IntEnum):
    """What produced a constraint. Odometry joins consecutive keyframes."""

    ODOMETRY = 0
    LOOP = 1
    OTHER = 2


@dataclass(frozen=True, eq=False)
class PoseGraph:
    """Keyframes and constraints. Build with `PoseGraph.from_edges`, which validates.

    Attributes:
        node_ids: `(N,)` keyframe ids, ascending (keyframe order).
        edge_i, edge_k: `(M,)` indices into `node_ids` of each constraint's two ends.
        T_ik: `(M, 3)` relative poses `[x, y, θ]`, pose of `k` in `i`'s frame.
        information: `(M, 3, 3)` symmetric positive-definite information matrices.
        kind: `(M,)` `EdgeKind` values.
        initial_poses: `(N, 3)` poses stored with the graph (g2o vertices), if any.
        edge_lines: `(M,)` line numbers in the source file (for messages), or None.
        source: the file the graph was read from, if any.
        fixed_keyframe: index of the keyframe held at its initial pose (g2o's `FIX`): the
            answer's frame is chosen to put it there. None: the first keyframe's frame.
    """

    node_ids: NDArray[np.int64]
    edge_i: NDArray[np.intp]
    edge_k: NDArray[np.intp]
    T_ik: NDArray[np.float64]
    information: NDArray[np.float64]
    kind: NDArray[np.int8]
    initial_poses: NDArray[np.float64] | None = None
    edge_lines: NDArray[np.int64] | None = None
    source: str | None = None
    fixed_keyframe: int | None = None
    _index: dict[int, int] = field(default_factory=dict, repr=False)

    # --- construction --------------------------------------------------------------------

    @staticmethod
    def from_edges(
        node_ids: ArrayLike | None,
        i_ids: ArrayLike,
        k_ids: ArrayLike,
        T_ik: ArrayLike,
        *,
        information: ArrayLike | None = None,
        variance: ArrayLike | float | None = None,
        kind: ArrayLike | None = None,
        initial_poses: ArrayLike | None = None,
        edge_lines: ArrayLike | None = None,
        source: str | None = None,
        fixed_id: int | None = None,
    ) -> PoseGraph:
        """Build and validate a graph from constraints given by keyframe id.

        Args:
            node_ids: keyframe ids; None takes every id the constraints mention.
            i_ids, k_ids: `(M,)` ids of each constraint's ends.
            T_ik: `(M, 3)` relative poses, pose of `k` in `i`'s frame.
            information: `(M, 3, 3)` information matrices; or instead
            variance: scalar or `(M,)` variances σ² (m² and rad², one per constraint):
                information `I / σ²`, the seed's single-variance model (§4.3).
            kind: `(M,)` `EdgeKind`; default: odometry between consecutive keyframes, else loop.
            initial_poses: `(N, 3)` poses aligned with `node_ids` (sorted with them).
            edge_lines: `(M,)` source line numbers, used only in error messages.
            fixed_id: the keyframe to hold at its initial pose (needs `initial_poses`).
        """
        i_ids = np.asarray(i_ids, dtype=np.int64).reshape(-1)
        k_ids = np.asarray(k_ids, dtype=np.int64).reshape(-1)
        T_ik = np.asarray(T_ik, dtype=np.float64).reshape(-1, 3)
        m = len(i_ids)
        if len(k_ids) != m or len(T_ik) != m:
            raise InputError(
                f"constraint arrays disagree in length: {m}, {len(k_ids)}, {len(T_ik)}"
            )
        if information is None:
            if variance is None:
                raise InputError("give each constraint an information matrix or a variance")
            var = np.broadcast_to(np.asarray(variance, dtype=np.float64), (m,))
            information = np.eye(3)[None] / var[:, None, None]
        information = np.asarray(information, dtype=np.float64).reshape(-1, 3, 3)
        lines = None if edge_lines is None else np.asarray(edge_lines, dtype=np.int64)

        if node_ids is None:
            ids = np.unique(np.concatenate([i_ids, k_ids]))
            order = None
        else:
            raw = np.asarray(node_ids, dtype=np.int64).reshape(-1)
            order = np.argsort(raw, kind="stable")
            ids = raw[order]
            if len(ids) > 1 and np.any(ids[1:] == ids[:-1]):
                dup = ids[1:][ids[1:] == ids[:-1]]
                raise InputError(
                    f"keyframe ids appear twice: {format_node_list(np.unique(dup))}", source
                )
        poses = None
        if initial_poses is not None:
            poses = np.asarray(initial_poses, dtype=np.float64).reshape(-1, 3)
            poses = poses if order is None else poses[order]

        index = dict(zip(ids.tolist(), range(len(ids)), strict=True))
        fixed = None
        if fixed_id is not None:
            if poses is None or int(fixed_id) not in index:
                raise InputError(
                    f"keyframe {fixed_id} is to be held at its initial pose, but the graph "
                    "has no such keyframe or no initial poses",
                    source,
                )
            fixed = index[int(fixed_id)]
        i_idx = np.searchsorted(ids, i_ids)
        k_idx = np.searchsorted(ids, k_ids)
        if kind is None:
            kind = np.where(k_idx - i_idx == 1, EdgeKind.ODOMETRY, EdgeKind.LOOP)
        graph = PoseGraph(
            node_ids=ids,
            edge_i=i_idx.astype(np.intp),
            edge_k=k_idx.astype(np.intp),
            T_ik=T_ik,
            information=information,
            kind=np.asarray(kind, dtype=np.int8).reshape(-1),
            initial_poses=poses,
            edge_lines=lines,
            source=source,
            fixed_keyframe=fixed,
            _index=index,
        )
        graph._validate(i_ids, k_ids)
        return graph

    def _where(self, e: int) -> str:
        i, k = self.node_ids[self.edge_i[e]], self.node_ids[self.edge_k[e]]
        return f"constraint {i} -> {k}"

    def _line(self, e: int) -> int | None:
        return None if self.edge_lines is None else int(self.edge_lines[e])

    def _validate(self, i_ids: NDArray[np.int64], k_ids: NDArray[np.int64]) -> None:
        ids = self.node_ids
        if len(ids) == 0:
            raise InputError("the graph has no keyframes", self.source)
        for ends in (i_ids, k_ids):
            pos = np.minimum(np.searchsorted(ids, ends), len(ids) - 1)
            bad = np.flatnonzero(ids[pos] != ends)
            if len(bad):
                e = int(bad[0])
                raise InputError(
                    f"constraint {i_ids[e]} -> {k_ids[e]} refers to keyframe {ends[e]}, "
                    "which the graph does not have; add the vertex or drop the constraint",
                    self.source,
                    self._line(e),
                )
        same = np.flatnonzero(self.edge_i == self.edge_k)
        if len(same):
            e = int(same[0])
            raise InputError(
                f"{self._where(e)} joins a keyframe to itself; remove it",
                self.source,
                self._line(e),
            )
        bad = np.flatnonzero(~np.all(np.isfinite(self.T_ik), axis=1))
        if len(bad):
            e = int(bad[0])
            raise InputError(f"{self._where(e)} has a non-finite pose", self.source, self._line(e))
        problem = spd_problem(self.information)
        if problem is not None:
            e, what = problem
            raise InputError(f"{self._where(e)} has {what}", self.source, self._line(e))
        if self.initial_poses is not None:
            if self.initial_poses.shape != (len(ids), 3):
                raise InputError(
                    f"{len(self.initial_poses)} initial poses for {len(ids)} keyframes", self.source
                )
            bad = np.flatnonzero(~np.all(np.isfinite(self.initial_poses), axis=1))
            if len(bad):
                raise InputError(f"keyframe {ids[bad[0]]} has a non-finite pose", self.source)

    # --- queries -------------------------------------------------------------------------

    @property
    def num_nodes(self) -> int:
        return len(self.node_ids)

    @property
    def num_edges(self) -> int:
        return len(self.edge_i)

    def index_of(self, node_id: int) -> int:
        """Position of a keyframe id in keyframe order."""
        try:
            return self._index[int(node_id)]
        except KeyError:
            raise InputError(f"keyframe {node_id} is not in the graph") from None

    @cached_property
    def _covariance(self) -> NDArray[np.float64]:
        return inverse_3x3(self.information)

    def covariance(self) -> NDArray[np.float64]:
        """`(M, 3, 3)` covariances, the inverses of the information matrices (computed once)."""
        return self._covariance

    def translation_variance(self) -> NDArray[np.float64]:
        """`(M,)` one variance per constraint, in m²: the mean of its x and y variances.

        The seed's weights (§4.3) use a single variance per transform.
        """
        cov = self.covariance()
        return 0.5 * (cov[:, 0, 0] + cov[:, 1, 1])

    def with_edges(self, keep: NDArray[np.bool_]) -> PoseGraph:
        """The same keyframes with only the constraints where `keep` is true."""
        return replace(
            self,
            edge_i=self.edge_i[keep],
            edge_k=self.edge_k[keep],
            T_ik=self.T_ik[keep],
            information=self.information[keep],
            kind=self.kind[keep],
            edge_lines=None if self.edge_lines is None else self.edge_lines[keep],
        )

    def first_keyframes(self, limit: int) -> PoseGraph:
        """The subgraph of the first `limit` keyframes and the constraints among them."""
        if limit >= self.num_nodes:
            return self
        keep = (self.edge_i < limit) & (self.edge_k < limit)
        ids = self.node_ids
        return PoseGraph.from_edges(
            ids[:limit], ids[self.edge_i[keep]], ids[self.edge_k[keep]], self.T_ik[keep],
            information=self.information[keep], kind=self.kind[keep],
            initial_poses=None if self.initial_poses is None else self.initial_poses[:limit],
            fixed_id=None if self.fixed_keyframe is None or self.fixed_keyframe >= limit
            else ids[self.fixed_keyframe],
        )  # fmt: skip

    def held_at_fixed(self, poses: NDArray[np.float64]) -> NDArray[np.float64]:
        """`(N, 3)` poses re-expressed in the frame that puts the fixed keyframe at its
        initial pose (unchanged without one). The cost does not depend on the frame."""
        if self.fixed_keyframe is None or self.initial_poses is None:
            return poses
        j = self.fixed_keyframe
        T_new_old = compose_batch(self.initial_poses[j], inverse_batch(poses[j]))
        return align_batch(poses, SE2.from_array(T_new_old))

    def with_initial_poses(self, poses: NDArray[np.float64]) -> PoseGraph:
        return replace(self, initial_poses=np.asarray(poses, dtype=np.float64).reshape(-1, 3))
