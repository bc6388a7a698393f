"""The CARMEN reader: scans, the honest wheel prior, the reference, broken input."""

import gzip
import math

import numpy as np
import pytest
from carmen_synthetic import cast, route, write_corrected_log
from shared_data import DATA_DIR

from frontends.carmen import flaser_angles, read_carmen_log
from frontends.log_folder import read_log_folder, write_log_folder
from frontends.recorded import read_recorded_log
from linslam.errors import InputError
from linslam.se2 import between_batch


@pytest.fixture
def corrected(tmp_path):
    return write_corrected_log(tmp_path / "room-corrected.log.gz", route(60))


def test_reference_is_the_laser_poses_and_ranges_are_read(corrected):
    log = read_carmen_log(corrected.path)
    assert log.scans == 60 and log.ranges_m.shape == (60, 180)
    np.testing.assert_allclose(log.truth_poses, corrected.reference, atol=1e-6)
    ranges = cast(corrected.reference[7], corrected.angles, 81.83)
    finite = np.isfinite(log.ranges_m[7])
    np.testing.assert_allclose(log.ranges_m[7][finite], ranges[finite], atol=1e-3)
    # every beam hits a wall of the room: only readings at the log's largest value are
    # taken for the sensor's "no return" (a handful at most)
    assert np.isinf(log.ranges_m).sum() <= 2


def test_wheel_prior_is_the_raw_increments_not_the_reference(corrected):
    # the ODOM stream is reset to the corrected pose after every scan: interpolating it at
    # the scan times would return the reference; the prior must carry the raw increments
    log = read_carmen_log(corrected.path)
    steps = between_batch(log.wheel_poses[:-1], log.wheel_poses[1:])
    np.testing.assert_allclose(steps, corrected.raw_increments[1:], atol=1e-5)
    truth_steps = between_batch(corrected.reference[:-1], corrected.reference[1:])
    assert np.median(np.abs(steps[:, 2] - truth_steps[:, 2])) > 0.004  # σ 0.01 rad written


def test_a_raw_log_has_no_reference_and_its_odometry_as_the_prior(tmp_path):
    written = write_corrected_log(tmp_path / "raw.log", route(40), resets=False)
    log = read_carmen_log(written.path)
    assert log.truth_poses is None
    steps = between_batch(log.wheel_poses[:-1], log.wheel_poses[1:])
    np.testing.assert_allclose(steps, written.raw_increments[1:], atol=1e-5)


def test_no_return_readings_become_invalid(tmp_path):
    # the room is 20 m across: beams through a doorway would read the sensor maximum
    written = write_corrected_log(tmp_path / "short.log", route(10), max_range=8.0)
    log = read_carmen_log(written.path)
    raw = np.array([cast(p, written.angles, 8.0) for p in written.reference])
    assert np.isinf(log.ranges_m[raw >= 8.0]).all()
    assert np.isfinite(log.ranges_m[raw < 8.0]).all()
    assert log.max_range_m == pytest.approx(8.0)


def test_beam_angles_depend_on_the_beam_count():
    even = flaser_angles(180)
    assert even[0] == pytest.approx(-math.pi / 2) and even[1] - even[0] == pytest.approx(
        math.radians(1.0)
    )
    assert even[-1] == pytest.approx(math.radians(89.0))
    odd = flaser_angles(361)
    assert odd[0] == pytest.approx(-math.pi / 2) and odd[-1] == pytest.approx(math.pi / 2)
    assert odd[1] - odd[0] == pytest.approx(math.radians(0.5))


def test_broken_timestamps_fall_back_to_scan_order(tmp_path):
    stamps = np.arange(30) * 0.2
    stamps[11] = stamps[9]  # goes backwards
    written = write_corrected_log(tmp_path / "back.log", route(30), stamps=stamps)
    log = read_carmen_log(written.path)
    assert any("not strictly increasing" in w for w in log.warnings)
    assert np.all(np.diff(log.scan_times_s) > 0)
    np.testing.assert_allclose(np.diff(log.scan_times_s), 0.2, atol=1e-9)
    zeros = write_corrected_log(tmp_path / "zeros.log", route(30), stamps=np.zeros(30))
    assert np.all(np.diff(read_carmen_log(zeros.path).scan_times_s) > 0)


def test_malformed_lines_are_skipped_with_a_warning(tmp_path):
    written = write_corrected_log(
        tmp_path / "bad.log", route(20), extra_lines=("FLASER 180 1 2 3", "ODOM x y z")
    )
    log = read_carmen_log(written.path)
    assert log.scans == 20
    assert any("2 malformed line(s) skipped" in w for w in log.warnings)


def test_robotlaser1_angles_and_maximum_come_from_the_message(tmp_path):
    ranges = " ".join(["1.5"] * 90 + ["30.0"] * 91)
    pose = "1 2 0.5 1 2 0.5"
    lines = [
        f"ROBOTLASER1 0 -1.5708 3.14159 0.017453 30.0 0.01 0 181 {ranges} 0 {pose} 0 0 0 0 0 "
        f"{t:.1f} h {t:.1f}"
        for t in (1.0, 2.0)
    ]
    path = tmp_path / "r1.log"
    path.write_text("\n".join(lines) + "\n")
    log = read_carmen_log(path)
    assert log.ranges_m.shape == (2, 181)
    assert log.angles_rad[0] == pytest.approx(-1.5708) and log.angles_rad[1] - log.angles_rad[
        0
    ] == pytest.approx(0.017453)
    assert np.isinf(log.ranges_m[:, 90:]).all()  # at the stated maximum: no return


def test_unreadable_input_is_one_clear_error(tmp_path):
    empty = tmp_path / "empty.log"
    empty.write_text("PARAM a b c\n")
    with pytest.raises(InputError, match="no laser scan"):
        read_carmen_log(empty)
    broken = tmp_path / "broken.log.gz"
    broken.write_bytes(b"not gzip at all")
    with pytest.raises(InputError, match="cannot read the CARMEN log"):
        read_carmen_log(broken)
    with pytest.raises(InputError, match="not a log this tool reads"):
        other = tmp_path / "x.bag"
        other.write_text("")
        read_recorded_log(other)


def test_import_writes_a_log_folder_that_reads_back(corrected, tmp_path):
    log = read_recorded_log(corrected.path)
    out = write_log_folder(log, tmp_path / "folder")
    back = read_log_folder(out)
    np.testing.assert_allclose(back.ranges_m, log.ranges_m, rtol=1e-6)
    for a, b in ((back.truth_poses, log.truth_poses), (back.wheel_poses, log.wheel_poses)):
        np.testing.assert_allclose(between_batch(a, b), 0.0, atol=1e-8)
    assert back.max_range_m == pytest.approx(log.max_range_m)
    with pytest.raises(InputError, match="not empty"):
        write_log_folder(log, out)


def test_intel_reads_with_its_backward_timestamps_and_no_leak():
    log = read_carmen_log(DATA_DIR / "carmen" / "intel-corrected.log.gz")
    assert log.scans == 910 and log.ranges_m.shape[1] == 180
    assert any("at 4 of 910 scans" in w for w in log.warnings)
    e = between_batch(
        between_batch(log.truth_poses[:-1], log.truth_poses[1:]),
        between_batch(log.wheel_poses[:-1], log.wheel_poses[1:]),
    )
    # measured: the raw wheel increments are off the reference by a median 2.56° per scan;
    # a leaked prior would be ~0
    assert np.degrees(np.median(np.abs(e[:, 2]))) > 1.0
    with gzip.open(DATA_DIR / "carmen" / "intel-corrected.log.gz", "rt") as handle:
        assert sum(line.startswith("FLASER") for line in handle) == 910
