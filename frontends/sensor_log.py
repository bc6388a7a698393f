"""A recorded run as the front-end consumes it: scans, wheel odometry, reference poses.

`SensorLog` is data only, shared by the readers (`frontends.log_folder` for folders written
by `linslam simulate`, `frontends.carmen` for CARMEN logs) and by the code that runs the
front-end on a log (`frontends.offline`); `frontends.recorded.read_recorded_log` picks the
reader from the path.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
from numpy.typing import NDArray

from linslam.se2 import wrap_angle


@dataclass(frozen=True)
class SensorLog:
    """The streams of a recorded run the front-end needs.

    `wheel_poses` are wheel-odometry poses in their own frame (only increments are used);
    `truth_poses` the reference (ground truth of a simulation, or a corrected log's poses).
    `min_range_m`/`max_range_m`: the sensor's range as the recording states it (None when it
    does not say); ranges outside it are already `inf`. `warnings`: what the reader had to
    repair, one line each, for reports.
    """

    scan_times_s: NDArray[np.float64]  # (S,)
    ranges_m: NDArray[np.float64]  # (S, B), inf = invalid
    angles_rad: NDArray[np.float64]  # (B,) in the base frame
    wheel_times_s: NDArray[np.float64] | None = None
    wheel_poses: NDArray[np.float64] | None = None  # (W, 3)
    truth_times_s: NDArray[np.float64] | None = None
    truth_poses: NDArray[np.float64] | None = None  # (G, 3) world frame
    min_range_m: float | None = None
    max_range_m: float | None = None
    name: str = ""
    warnings: tuple[str, ...] = field(default=())

    @property
    def scans(self) -> int:
        return len(self.scan_times_s)

    def wheel_at_scans(self) -> NDArray[np.float64] | None:
        """`(S, 3)` wheel-odometry poses at the scan times, or None without wheel odometry."""
        if self.wheel_poses is None or self.wheel_times_s is None:
            return None
        return interpolate_poses(self.wheel_times_s, self.wheel_poses, self.scan_times_s)

    def truth_at_scans(self) -> NDArray[np.float64] | None:
        """`(S, 3)` reference poses at the scan times, or None without a reference."""
        if self.truth_poses is None or self.truth_times_s is None:
            return None
        return interpolate_poses(self.truth_times_s, self.truth_poses, self.scan_times_s)


def interpolate_poses(
    times_s: NDArray[np.float64], poses: NDArray[np.float64], query_s: NDArray[np.float64]
) -> NDArray[np.float64]:
    """`(Q, 3)` poses at `query_s`: linear in position and (unwrapped) heading, held at the ends."""
    heading = np.unwrap(poses[:, 2])
    out = np.column_stack(
        [
            np.interp(query_s, times_s, poses[:, 0]),
            np.interp(query_s, times_s, poses[:, 1]),
            np.interp(query_s, times_s, heading),
        ]
    )
    out[:, 2] = wrap_angle(out[:, 2])
    return out
