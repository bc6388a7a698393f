"""Wheel odometry: the trajectory as noisy wheel encoders of a differential drive see it.

Each step's true motion (distance d, turn Δθ) splits into wheel travels
`d ∓ Δθ b/2`. Each wheel's measured travel has a calibration error (scale) and a random
walk error of standard deviation `wheel_noise_per_sqrt_m * sqrt(|travel|)`, so the error
does not depend on the step rate; the robot's assumed wheel base may be off too. The
measured travels integrate back into a pose (exact arcs). An in-place rotation therefore
also drifts in position, as on a real robot. With all noise zero it equals the ground truth.
"""

from __future__ import annotations

import numpy as np
from numpy.typing import NDArray

from sim.world.config import WheelOdometryConfig
from sim.world.robot import integrate_arcs


def integrate_wheel_odometry(
    config: WheelOdometryConfig,
    wheel_base_m: float,
    start_pose: NDArray[np.float64],
    step_distance_m: NDArray[np.float64],
    step_turn_rad: NDArray[np.float64],
    rng: np.random.Generator,
) -> NDArray[np.float64]:
    """Odometry poses (N, 3) for the per-step true motions (N,) (element 0: the start)."""
    half_base = 0.5 * wheel_base_m
    left = step_distance_m[1:] - half_base * step_turn_rad[1:]
    right = step_distance_m[1:] + half_base * step_turn_rad[1:]
    k = config.wheel_noise_per_sqrt_m
    noise = rng.standard_normal((2, len(left)))
    left = left * (1.0 + config.scale_error_left) + k * np.sqrt(np.abs(left)) * noise[0]
    right = right * (1.0 + config.scale_error_right) + k * np.sqrt(np.abs(right)) * noise[1]
    assumed_base = wheel_base_m * (1.0 + config.wheel_base_error)
    return integrate_arcs(
        np.asarray(start_pose, dtype=np.float64),
        0.5 * (left + right),
        (right - left) / assumed_base,
    )
