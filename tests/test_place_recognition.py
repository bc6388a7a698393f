"""Place recognition without an estimate (`frontends.place_recognition`): the descriptor's
rotation invariance, a revisit found in a synthetic two-lap scene from appearance alone, and
the front-end closing loops from it with the estimate's candidates switched off."""

import math

import numpy as np
import pytest
from carmen_synthetic import cast, route, write_corrected_log

from frontends.config import PlaceRecognitionConfig
from frontends.keyframes import Keyframe
from frontends.place_recognition import (
    PlaceRecognizer,
    aligned_distance,
    polar_occupancy,
    ring_key,
)
from linslam.se2 import SE2, between_batch
from sim.harness.recorded import estimate_log
from sim.harness.run_data import ExperimentConfig

ANGLES = np.radians(np.arange(360) - 180.0)
RINGS, SECTORS, RADIUS = 24, 40, 12.0


def _points(pose: np.ndarray, angles: np.ndarray, rng: np.random.Generator) -> np.ndarray:
    ranges = cast(pose, angles, 30.0) + rng.normal(0.0, 0.01, len(angles))
    return np.column_stack([ranges * np.cos(angles), ranges * np.sin(angles)])


def _turned(xy: np.ndarray, turn_deg: float) -> np.ndarray:
    """The same points seen by a robot turned by `turn_deg` (each bearing falls by it)."""
    t = math.radians(turn_deg)
    c, s = math.cos(t), math.sin(t)
    return xy @ np.array([[c, -s], [s, c]])


def test_the_ring_key_ignores_rotation_and_the_shift_gives_the_heading():
    rng = np.random.default_rng(0)
    xy = _points(np.array([1.0, -4.0, 0.3]), ANGLES, rng)
    a = polar_occupancy(xy, RINGS, SECTORS, RADIUS)
    sector_deg = 360.0 / SECTORS
    # whole sectors: the descriptor's columns roll, exactly
    for turn_deg in (3 * sector_deg, 10 * sector_deg, -16 * sector_deg, 19 * sector_deg):
        b = polar_occupancy(_turned(xy, turn_deg), RINGS, SECTORS, RADIUS)
        assert np.array_equal(ring_key(a), ring_key(b))
        distance, shift = aligned_distance(b, a)
        assert distance == pytest.approx(0.0, abs=1e-12)
        heading = math.degrees(-shift * 2 * math.pi / SECTORS)  # θ of b's frame in a's
        assert math.remainder(heading - turn_deg, 360.0) == pytest.approx(0.0, abs=1e-9)
    # any other angle: points cross sector borders, ranges do not change
    other = polar_occupancy(_points(np.array([-7.0, 4.0, 2.0]), ANGLES, rng), RINGS, SECTORS, 12)
    far = aligned_distance(other, a)[0]  # measured 0.56
    for turn_deg in (31.7, -100.3, 158.2, 4.5):
        b = polar_occupancy(_turned(xy, turn_deg), RINGS, SECTORS, RADIUS)
        # measured: ring keys within 0.075, distance ≤ 0.173, heading within 4.5°
        assert np.abs(ring_key(a) - ring_key(b)).max() <= 0.2
        distance, shift = aligned_distance(b, a)
        assert distance < 0.35 < far
        heading = math.degrees(-shift * 2 * math.pi / SECTORS)
        assert abs(math.remainder(heading - turn_deg, 360.0)) <= sector_deg


def test_a_revisit_is_found_from_appearance_alone():
    """Two laps around the room, the second 0.3 m further out and half a keyframe along:
    with no estimate, each second-lap keyframe's best match is its first-lap place."""
    rng = np.random.default_rng(1)
    n = 72  # keyframes per lap (~0.5 m apart on the 36 m ellipse)
    s = np.concatenate([np.linspace(0, 2 * math.pi, n, endpoint=False)] * 2)
    s[n:] += math.pi / n
    scale = np.concatenate([np.full(n, 1.0), np.full(n, 1.04)])
    x, y = 7.0 * scale * np.cos(s), 4.0 * scale * np.sin(s)
    heading = np.arctan2(4.0 * np.cos(s), -7.0 * np.sin(s))
    poses = np.column_stack([x, y, heading])
    beams = np.radians(np.arange(180) - 90.0)  # a 180° scan, as the logs'
    keyframes = []
    for k, pose in enumerate(poses):
        p = np.column_stack([_points(pose, beams, rng), np.zeros(180)])
        keyframes.append(Keyframe(k, k, float(k), SE2.from_array(pose), p, p, 1.0))
    recognizer = PlaceRecognizer(
        PlaceRecognitionConfig(candidates=1), 0.5, 6.0, 12.0, history_m=3.0, spread=6
    )
    recognizer.add(keyframes)
    found = flipped = 0
    for k in range(n, 2 * n):
        (match,) = recognizer.candidates(k, k - 30)
        truth = between_batch(poses[match.i], poses[k])
        if math.hypot(truth[0], truth[1]) < 1.0:
            found += 1
            # the heading from the sector shift, or (the room is nearly symmetric under half
            # a turn) the other guess: within a sector and a half
            miss = min(
                abs(math.remainder(h - truth[2], 2 * math.pi))
                for h in (match.heading_rad, match.other_heading_rad)
            )
            assert miss <= math.radians(9.0)
            flipped += abs(math.remainder(match.heading_rad - truth[2], 2 * math.pi)) > 0.5
    # measured: 52 of 72 found, 5 of them by the other heading (the half-turn alias)
    assert found >= 40
    assert flipped <= 15


def test_the_front_end_closes_loops_from_place_recognition_alone(tmp_path):
    """The synthetic room log with the estimate's candidates off: every closure comes from
    place recognition, each agreeing with the back-end's relative estimate, none false.
    (Without that agreement the room's half-turn symmetry lets aliases 8-9 m off through:
    appearance and geometry alone cannot tell them apart; docs/decisions.md.)"""
    log = write_corrected_log(tmp_path / "room-corrected.log", route(100, laps=1.5))
    overrides = {
        "loop_closure": {"from_estimate": False},
        "place_recognition": {"enabled": True, "agree_with_estimate": True},
    }
    data = estimate_log(ExperimentConfig(log=str(log.path)), overrides=overrides, progress=False)
    fe = data.frontend
    assert fe.candidates and {v.source for v in fe.candidates} == {"place"}
    truth = data.truth
    errors = []
    for closure in fe.closures:
        e = between_batch(
            between_batch(truth[closure.i], truth[closure.k]), closure.T_ik.as_array()
        )
        errors.append((math.hypot(e[0], e[1]), math.degrees(abs(e[2]))))
    errors = np.array(errors)
    # measured: 22 closures of 32 candidates, within 1.3 mm and 0.013°
    assert len(errors) >= 10
    assert errors[:, 0].max() < 0.005 and errors[:, 1].max() < 0.05
