"""The front-end's faster paths against the simple ones they replaced (issue 13, speed).

The loop closure's uniqueness test scores every placement of its window by correlative
matching instead of registering from eight shifted starts; both must reach the same verdict
on a scene that aliases (posts every 2 m along a corridor) and on one that does not (an
irregular room), closures and scores otherwise equal. A degenerate keyframe's candidates,
never accepted, are rejected without registration.
"""

import dataclasses
import math

import numpy as np
import pytest

from frontends.config import LoopClosureConfig
from frontends.keyframes import Keyframe
from frontends.loop_closure import LoopClosureVerifier
from frontends.odometry import scan_to_points
from linslam.se2 import SE2

#: The scenes' beam spacing and noise: a 720-beam lidar's 0.5° and the worlds' 2 cm.
_BEAMS = 720
_NOISE_M = 0.02


def _segments_corridor() -> list[tuple[float, float, float, float]]:
    """A 120 m corridor 4 m wide, with a 0.5 m post every 2 m on its north wall: a place
    and its neighbours 2 m along look alike."""
    walls = [(-60.0, -2.0, 60.0, -2.0), (-60.0, 2.0, 60.0, 2.0)]
    posts = [(x, 2.0, x, 1.5) for x in np.arange(-60.0, 60.1, 2.0)]
    return walls + posts


def _segments_room() -> list[tuple[float, float, float, float]]:
    """An irregular room (no two walls alike) with a box: every direction pinned, no alias."""
    outline = [(-4.0, -3.0), (5.0, -3.5), (6.0, 1.0), (2.5, 4.0), (-3.0, 3.0)]
    walls = [(*outline[j], *outline[(j + 1) % len(outline)]) for j in range(len(outline))]
    box = [(0.5, 0.5), (1.5, 0.5), (1.5, 1.3), (0.5, 1.3)]
    walls += [(*box[j], *box[(j + 1) % 4]) for j in range(4)]
    return walls


def _scan(segments, pose: SE2, max_range_m: float, rng) -> np.ndarray:
    """Ranges of a 360° scan from `pose` against `segments` (the nearest hit of each beam)."""
    angles = np.linspace(-math.pi, math.pi, _BEAMS, endpoint=False)
    world = pose.theta + angles
    d = np.column_stack([np.cos(world), np.sin(world)])  # (B, 2)
    ranges = np.full(_BEAMS, np.inf)
    for x0, y0, x1, y1 in segments:
        e = np.array([x1 - x0, y1 - y0])
        w = np.array([x0 - pose.x, y0 - pose.y])
        denominator = d[:, 0] * (-e[1]) - d[:, 1] * (-e[0])
        with np.errstate(divide="ignore", invalid="ignore"):
            t = (w[0] * (-e[1]) - w[1] * (-e[0])) / denominator
            u = (d[:, 0] * w[1] - d[:, 1] * w[0]) / denominator
        hit = (np.abs(denominator) > 1e-12) & (t > 0) & (u >= 0) & (u <= 1)
        ranges = np.where(hit & (t < ranges), t, ranges)
    ranges = ranges + rng.normal(0.0, _NOISE_M, _BEAMS)
    return scan_to_points(ranges, angles, 0.1, max_range_m)


def _keyframe(index: int, points: np.ndarray, pose: SE2) -> Keyframe:
    from kiss_icp.voxelization import voxel_down_sample

    # as the odometry thins scans (voxel 0.4 m): 1.5 voxels to query, 0.5 voxel for maps
    return Keyframe(
        index=index,
        scan_index=index,
        t_s=float(index),
        T_odom_base=pose,
        points_query=voxel_down_sample(points, 0.6),
        points_map=voxel_down_sample(points, 0.2),
        confidence=1.0,
    )


@pytest.mark.parametrize(("scene", "aliases"), [("corridor", True), ("room", False)])
def test_correlative_uniqueness_reaches_the_verdict_of_shifted_registrations(scene, aliases):
    rng = np.random.default_rng(0)
    segments = _segments_corridor() if scene == "corridor" else _segments_room()
    # the candidate (keyframe 1, its map with its two neighbours') sees farther than the
    # revisit (keyframe 3), so the revisit's scan lies inside the map also at the alias 2 m on
    poses = [SE2(-0.5, 0.0, 0.0), SE2(0.0, 0.0, 0.0), SE2(0.5, 0.0, 0.0)]
    keyframes = [_keyframe(j, _scan(segments, T, 30.0, rng), T) for j, T in enumerate(poses)]
    pose_i, pose_k = poses[1], SE2(0.3, -0.4, math.radians(4.0))
    keyframes.append(_keyframe(3, _scan(segments, pose_k, 8.0, rng), pose_k))
    estimate = np.array([T.as_array() for T in [*poses, pose_k]])
    verdicts = {}
    for search in ("correlative", "shifts"):
        config = LoopClosureConfig(
            min_keyframe_gap=1, local_map_keyframes=1, uniqueness_search=search
        )
        verdicts[search] = LoopClosureVerifier(config, 30.0).verify(keyframes, estimate, 1, 3)
    correlative, shifts = verdicts["correlative"], verdicts["shifts"]
    assert shifts.reason == ("ambiguous" if aliases else "accepted")
    assert correlative.reason == shifts.reason
    # the rest of the verdict does not depend on how the test searched
    assert correlative.T_ik.as_array() == pytest.approx(shifts.T_ik.as_array(), abs=0.0)
    assert (correlative.inlier_ratio, correlative.rmse_m) == (shifts.inlier_ratio, shifts.rmse_m)
    # and the registration is right: the true relative pose to 2 cm / 0.2°
    truth = (pose_i.inverse() @ pose_k).as_array()
    assert np.abs(correlative.T_ik.as_array()[:2] - truth[:2]).max() < 0.02
    assert abs(correlative.T_ik.theta - truth[2]) < math.radians(0.2)


def test_a_degenerate_keyframe_is_rejected_without_registration(monkeypatch):
    """A keyframe whose scan cannot fix every direction (a bare corridor) is never accepted,
    whatever its registration would find, so its candidates are not registered: the verdict
    is "degenerate" and no KISS-ICP call is made."""
    from frontends.odometry import scan_confidence

    rng = np.random.default_rng(1)
    bare = [(-60.0, -2.0, 60.0, -2.0), (-60.0, 2.0, 60.0, 2.0)]
    poses = [SE2(-0.5, 0.0, 0.0), SE2(0.0, 0.0, 0.0), SE2(0.5, 0.0, 0.0), SE2(0.2, 0.1, 0.0)]
    keyframes = []
    for j, T in enumerate(poses):
        points = _scan(bare, T, 8.0, rng)
        kf = _keyframe(j, points, T)
        confidence, _ = scan_confidence(points)
        keyframes.append(dataclasses.replace(kf, confidence=confidence))
    config = LoopClosureConfig(min_keyframe_gap=1, local_map_keyframes=1)
    assert keyframes[3].confidence < config.min_confidence
    estimate = np.array([T.as_array() for T in poses])
    verifier = LoopClosureVerifier(config, 30.0)
    calls = []
    monkeypatch.setattr(verifier, "_align", lambda *a, **k: calls.append(a) or a[2])
    verdict = verifier.verify(keyframes, estimate, 1, 3)
    assert verdict.reason == "degenerate" and not verdict.accepted
    assert calls == []


@pytest.mark.parametrize("seed", range(4))
def test_the_likelihood_grid_is_the_transform_of_every_cell(seed):
    """The correlative grid, computed only near the map's points, equals the definition at
    every cell: `rint(255 exp(-d²/2))`, d the distance (cells) to the nearest occupied cell,
    by brute force over all of them (maps of scattered and of snapped points, the latter
    with cells occupied twice)."""
    from frontends.correlative import CorrelativeGrid

    rng = np.random.default_rng(seed)
    xy = rng.uniform(-6.0, 6.0, size=(int(rng.integers(1, 60)), 2))
    if seed % 2:
        xy = np.round(xy)
    grid = CorrelativeGrid(xy, 0.25)
    rows, columns = grid.shape
    cells = np.floor((xy - grid.origin) / 0.25 + 0.5).astype(int)
    r, c = np.mgrid[0:rows, 0:columns]
    squared = np.min((r[..., None] - cells[:, 1]) ** 2 + (c[..., None] - cells[:, 0]) ** 2, axis=-1)
    expected = np.rint(255 * np.exp(-0.5 * squared.astype(float))).astype(np.uint8)
    assert np.array_equal(np.rint(grid.values * 255).astype(np.uint8), expected)
