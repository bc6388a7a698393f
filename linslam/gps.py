"""GPS in the linear system (§4.2): geodetic fixes, similar triangles among fixed keyframes.

GPS gives positions, not relative poses, so it cannot enter through virtual nodes. But all
fixes live in one frame (local ENU about an origin), so any three fixed keyframes `i, j, k`
give the similar-triangle equation `p_k - p_i = ω (p_j - p_i)` with `ω = t_ik / t_ij`
computed from the fixes alone, and no virtual node.

Two kinds of triangles (§4.2):
- Process 3: consecutive fixes `g_i, g_{i+1}, g_{i+2}`, apex `g_{i+1}`;
- Process 4: random wide triangles, every side longer than `ε` and every ratio of two sides
  below `p_thres`, at most `f_max` draws for `Δ_req` triangles. **Reading:** the seed writes
  `break` (and some inverted comparisons) where a rejected draw is meant to be skipped; it is
  skipped and another drawn (DESIGN.md).

Each triangle's weight comes from the fixes' sigmas: the residual
`(p_k - p_i) - ω (p_j - p_i)` of noisy fixes has variance `σ_k² + |1-ω|² σ_i² + |ω|² σ_j²`.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass

import numpy as np
from numpy.typing import ArrayLike, NDArray

from linslam.errors import InputError


@dataclass(frozen=True)
class GeodeticOrigin:
    """The origin of the local ENU frame: latitude and longitude in degrees, altitude in metres."""

    lat_deg: float
    lon_deg: float
    alt_m: float = 0.0


def geodetic_to_enu(
    lat_deg: ArrayLike, lon_deg: ArrayLike, alt_m: ArrayLike, origin: GeodeticOrigin
) -> NDArray[np.float64]:
    """`(M, 2)` east/north offsets in metres of geodetic fixes (`pymap3d.geodetic2enu`)."""
    import pymap3d

    east, north, _ = pymap3d.geodetic2enu(
        np.asarray(lat_deg, float),
        np.asarray(lon_deg, float),
        np.asarray(alt_m, float),
        origin.lat_deg,
        origin.lon_deg,
        origin.alt_m,
    )
    return np.column_stack([np.atleast_1d(east), np.atleast_1d(north)])


@dataclass(frozen=True)
class GpsMeasurements:
    """GPS positions attached to keyframes, in a local ENU frame.

    Attributes:
        keyframe: `(M,)` keyframe indices (keyframe order), each at most once, ascending.
        enu_m: `(M, 2)` east/north positions in metres.
        sigma_m: `(M,)` horizontal standard deviation per axis, in metres.
    """

    keyframe: NDArray[np.intp]
    enu_m: NDArray[np.float64]
    sigma_m: NDArray[np.float64]

    def __post_init__(self) -> None:
        if not (len(self.keyframe) == len(self.enu_m) == len(self.sigma_m)):
            raise InputError("GPS arrays disagree in length")
        if not np.all(np.isfinite(self.enu_m)) or not np.all(np.isfinite(self.sigma_m)):
            raise InputError("GPS positions and sigmas must be finite")
        if np.any(self.sigma_m <= 0):
            raise InputError("every GPS fix needs a positive sigma (metres)")
        if len(self.keyframe) and self.keyframe.min() < 0:
            bad = int(np.flatnonzero(self.keyframe < 0)[0])
            raise InputError(
                f"GPS fix {bad} is attached to keyframe index {int(self.keyframe[bad])}: "
                "keyframe indices start at 0 (keyframe order); attach fixes by graph.index_of(id)"
            )
        if len(self.keyframe) > 1 and np.any(np.diff(self.keyframe) <= 0):
            raise InputError(
                "GPS keyframes must be ascending and unique; fuse repeated fixes first"
            )

    def __len__(self) -> int:
        return len(self.keyframe)

    def subset(self, keep: NDArray[np.bool_]) -> GpsMeasurements:
        """The fixes where `keep` is true."""
        return GpsMeasurements(self.keyframe[keep], self.enu_m[keep], self.sigma_m[keep])

    def chi2_of(self, poses: NDArray[np.float64]) -> NDArray[np.float64]:
        """`(M,)` squared normalised residuals `|p_i - enu_i|² / σ²` of `(N, 3)` poses."""
        r = poses[self.keyframe, :2] - self.enu_m
        return np.sum(r**2, axis=1) / self.sigma_m**2

    @staticmethod
    def from_fixes(keyframe: ArrayLike, enu_m: ArrayLike, sigma_m: ArrayLike) -> GpsMeasurements:
        """Fuse several fixes of one keyframe by inverse-variance weighting, sort by keyframe."""
        keyframe = np.asarray(keyframe, dtype=np.intp).reshape(-1)
        enu = np.asarray(enu_m, dtype=np.float64).reshape(-1, 2)
        sigma = np.broadcast_to(np.asarray(sigma_m, dtype=np.float64), keyframe.shape)
        if np.any(sigma <= 0) or not np.all(np.isfinite(sigma)):
            raise InputError("every GPS fix needs a positive, finite sigma (metres)")
        unique, inverse = np.unique(keyframe, return_inverse=True)
        w = sigma**-2
        total = np.bincount(inverse, w, len(unique))
        east = np.bincount(inverse, w * enu[:, 0], len(unique)) / total
        north = np.bincount(inverse, w * enu[:, 1], len(unique)) / total
        return GpsMeasurements(unique, np.column_stack([east, north]), total**-0.5)

    @staticmethod
    def from_geodetic(
        keyframe: ArrayLike,
        lat_deg: ArrayLike,
        lon_deg: ArrayLike,
        sigma_m: ArrayLike,
        alt_m: ArrayLike | None = None,
        origin: GeodeticOrigin | None = None,
    ) -> tuple[GpsMeasurements, GeodeticOrigin]:
        """From geodetic fixes; the ENU origin is `origin`, else the first fix."""
        lat = np.asarray(lat_deg, float).reshape(-1)
        lon = np.asarray(lon_deg, float).reshape(-1)
        alt = np.zeros_like(lat) if alt_m is None else np.asarray(alt_m, float).reshape(-1)
        if len(lat) == 0:
            raise InputError("no GPS fixes")
        if origin is None:
            origin = GeodeticOrigin(float(lat[0]), float(lon[0]), float(alt[0]))
        enu = geodetic_to_enu(lat, lon, alt, origin)
        return GpsMeasurements.from_fixes(keyframe, enu, sigma_m), origin


def attach_fixes_by_time(
    fix_t_s: ArrayLike, keyframe_t_s: ArrayLike, max_dt_s: float
) -> NDArray[np.intp]:
    """`(M,)` the keyframe nearest in time to every fix, -1 when none is within `max_dt_s`."""
    fix_t = np.asarray(fix_t_s, float)
    kf_t = np.asarray(keyframe_t_s, float)
    if len(kf_t) == 0:
        return np.full(len(fix_t), -1, dtype=np.intp)
    right = np.clip(np.searchsorted(kf_t, fix_t), 0, len(kf_t) - 1)
    left = np.clip(right - 1, 0, len(kf_t) - 1)
    nearest = np.where(np.abs(kf_t[left] - fix_t) <= np.abs(kf_t[right] - fix_t), left, right)
    nearest[np.abs(kf_t[nearest] - fix_t) > max_dt_s] = -1
    return nearest.astype(np.intp)


@dataclass(frozen=True)
class GpsOptions:
    """Settings of the GPS triangles (§4.2).

    Attributes:
        eps_m: sides must be longer than this (the seed's ε_thres); also keeps fixes that are
            closer than their noise out of triangles.
        p_thres: every ratio of two sides of a wide triangle must be below this.
        f_max: at most this many random draws (Process 4).
        delta_req: stop after this many wide triangles (Process 4); None: as many as fixes.
        consecutive, wide: switch Process 3 and Process 4 on or off.
        seed: seeds the random draws.
        gate_chi2: a fix whose normalised squared residual against the linear stage's answer
            exceeds this is left out (multipath); 13.8 is the 99.9% point of χ² with 2 degrees
            of freedom. None keeps every fix. Not applied with refine="none".
        gate_rounds: at most this many solve-and-gate rounds (a fix may come back).
    """

    eps_m: float = 5.0
    p_thres: float = 3.0
    f_max: int = 20_000
    delta_req: int | None = None
    consecutive: bool = True
    wide: bool = True
    seed: int = 0
    gate_chi2: float | None = 13.8
    gate_rounds: int = 3


def gate_fixes(
    gps: GpsMeasurements,
    gate_chi2: float | None,
    rounds: int,
    solve_with: Callable[[GpsMeasurements], NDArray[np.float64]],
    rejected: NDArray[np.bool_] | None = None,
) -> tuple[NDArray[np.float64], NDArray[np.bool_]]:
    """The GPS gate (multipath): solve with the fixes, leave out every fix whose χ² against
    the answer exceeds `gate_chi2`, and solve again (a fix may come back), until the set
    settles, fewer than two fixes would remain, or `rounds` solves are done.

    `solve_with(used)` returns `(N, 3)` poses solved with the fixes `used`. Returns the last
    poses and the mask of the fixes they were solved without. `gate_chi2=None`: one solve
    with every fix. `rejected`: the verdicts to start from (default: every fix in); an
    online caller passes its last ones, so that a settled gate costs one solve.
    """
    rejected = np.zeros(len(gps), dtype=bool) if rejected is None else np.array(rejected, bool)
    if gate_chi2 is None or np.sum(~rejected) < 2:
        rejected[:] = False
    for _ in range(1 if gate_chi2 is None else max(1, rounds)):
        used_rejected = rejected.copy()
        poses = solve_with(gps.subset(~used_rejected))
        if gate_chi2 is None:
            break
        outliers = gps.chi2_of(poses) > gate_chi2
        if np.array_equal(outliers, rejected) or np.sum(~outliers) < 2:
            break
        rejected = outliers
    return poses, used_rejected


@dataclass(frozen=True)
class GpsTriangles:
    """Similar-triangle rows `p_k - p_i = ω (p_j - p_i)` over keyframe indices, `(T,)` each."""

    i: NDArray[np.intp]
    j: NDArray[np.intp]
    k: NDArray[np.intp]
    omega: NDArray[np.complex128]
    weight: NDArray[np.float64]
    kind: NDArray[np.int8]  # 3: consecutive (Process 3), 4: wide (Process 4)

    def __len__(self) -> int:
        return len(self.i)


def _triangle_rows(gps: GpsMeasurements, a, b, c, kind: int) -> GpsTriangles:
    """Rows with apex `a`: `p_c - p_a = ω (p_b - p_a)`, `ω = t_ac / t_ab`."""
    z = gps.enu_m[:, 0] + 1j * gps.enu_m[:, 1]
    omega = (z[c] - z[a]) / (z[b] - z[a])
    s = gps.sigma_m
    variance = s[c] ** 2 + np.abs(1.0 - omega) ** 2 * s[a] ** 2 + np.abs(omega) ** 2 * s[b] ** 2
    return GpsTriangles(
        gps.keyframe[a],
        gps.keyframe[b],
        gps.keyframe[c],
        omega,
        1.0 / variance,
        np.full(len(a), kind, dtype=np.int8),
    )


def consecutive_triangles(gps: GpsMeasurements, eps_m: float) -> GpsTriangles:
    """Process 3: every three consecutive fixes with all sides longer than `eps_m`."""
    m = len(gps)
    a, b, c = np.arange(1, m - 1), np.arange(0, m - 2), np.arange(2, m)  # apex g_{i+1}
    z = gps.enu_m[:, 0] + 1j * gps.enu_m[:, 1]
    ok = (
        (np.abs(z[b] - z[a]) > eps_m)
        & (np.abs(z[c] - z[a]) > eps_m)
        & (np.abs(z[c] - z[b]) > eps_m)
    )
    return _triangle_rows(gps, a[ok], b[ok], c[ok], 3)


def wide_triangles(gps: GpsMeasurements, options: GpsOptions) -> GpsTriangles:
    """Process 4: random triples with sides > ε and side ratios < p_thres, seeded.

    Draws are made in vectorised batches but accepted in draw order, so the result is the
    sequential procedure's: at most `f_max` draws, stop at `Δ_req` triangles.
    """
    m = len(gps)
    required = m if options.delta_req is None else options.delta_req
    empty = np.zeros(0, dtype=np.intp)
    if m < 3 or required <= 0:
        return _triangle_rows(gps, empty, empty, empty, 4)
    rng = np.random.default_rng(options.seed)
    draws = rng.integers(0, m, size=(options.f_max, 3))
    z = gps.enu_m[:, 0] + 1j * gps.enu_m[:, 1]
    a, b, c = draws.T
    sides = np.stack([np.abs(z[a] - z[b]), np.abs(z[a] - z[c]), np.abs(z[b] - z[c])], axis=1)
    long_enough = np.all(sides > options.eps_m, axis=1)
    ratio = sides.max(axis=1) / np.maximum(sides.min(axis=1), 1e-300)
    accepted = np.flatnonzero(long_enough & (ratio < options.p_thres))[:required]
    return _triangle_rows(gps, a[accepted], b[accepted], c[accepted], 4)


def gps_triangles(gps: GpsMeasurements, options: GpsOptions = GpsOptions()) -> GpsTriangles:
    """Both kinds of triangles for a set of fixes."""
    parts = []
    if options.consecutive:
        parts.append(consecutive_triangles(gps, options.eps_m))
    if options.wide:
        parts.append(wide_triangles(gps, options))
    if not parts:
        empty = np.zeros(0, dtype=np.intp)
        return _triangle_rows(gps, empty, empty, empty, 4)
    return GpsTriangles(
        *(
            np.concatenate([getattr(p, f) for p in parts])
            for f in ("i", "j", "k", "omega", "weight", "kind")
        )
    )


def align_to_fixes(
    positions_xy: NDArray[np.float64], gps: GpsMeasurements
) -> tuple[float, NDArray[np.float64]]:
    """The rigid motion (no scale) that best maps keyframe positions onto their fixes.

    Weighted 2D Procrustes: returns the rotation angle and translation such that
    `R(θ) p + t ≈ enu` for the fixed keyframes. With a single fix only translation is found.
    """
    p = positions_xy[gps.keyframe]
    w = gps.sigma_m**-2
    w = w / w.sum()
    p_mean = w @ p
    q_mean = w @ gps.enu_m
    if len(gps) < 2:
        return 0.0, q_mean - p_mean
    dp = (p - p_mean)[:, 0] + 1j * (p - p_mean)[:, 1]
    dq = (gps.enu_m - q_mean)[:, 0] + 1j * (gps.enu_m - q_mean)[:, 1]
    theta = float(np.angle(np.sum(w * dq * np.conj(dp))))
    c, s = np.cos(theta), np.sin(theta)
    t = q_mean - np.array([[c, -s], [s, c]]) @ p_mean
    return theta, t
