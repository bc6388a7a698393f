"""Is the odometry's distance bias the simulator's or KISS-ICP's? (issue 13)

    .venv/bin/python -m benchmarks.distance_bias [--routes office/loop campus/short]
        [--noise 0 0.03] [--seed 0]

Each route is driven with the whole pipeline in the loop (no baselines) at each lidar range
noise σ (the world's lidar otherwise unchanged, a temporary copy of the world file). Over
the keyframe steps that drive straight (true step > 0.3 m, turn < 0.01 rad), the odometry's
step length against the true one: the mean relative error (± its standard error) and the
total distance's. Noise-free scans from the simulator give the simulator's own bias (its
ray casting and keyframe timing); the change with noise is the registration's.
"""

from __future__ import annotations

import argparse
import tempfile
from pathlib import Path

import numpy as np
import yaml

from linslam.se2 import between_batch
from sim.harness.loop import simulate_and_estimate
from sim.harness.run_data import ExperimentConfig

WORLDS = Path(__file__).resolve().parents[1] / "worlds"


def step_length_bias(world: str, route: str, noise_m: float, seed: int) -> dict[str, float]:
    """Mean relative error of straight keyframe steps' lengths, its standard error, and
    the straight distance's total relative error, with the lidar's range noise `noise_m`."""
    document = yaml.safe_load((WORLDS / f"{world}.yaml").read_text())
    document.setdefault("lidar", {})["range_noise_sigma_m"] = noise_m
    with tempfile.TemporaryDirectory() as folder:
        path = Path(folder) / f"{world}.yaml"
        path.write_text(yaml.safe_dump(document))
        data = simulate_and_estimate(
            ExperimentConfig(world=str(path), route=route, seed=seed, gps=False, baselines=False),
            progress=False,
        )
    odometry = data.frontend.keyframe_odometry_poses
    true = between_batch(data.truth[:-1], data.truth[1:])
    measured = between_batch(odometry[:-1], odometry[1:])
    length = np.hypot(true[:, 0], true[:, 1])
    straight = (length > 0.3) & (np.abs(true[:, 2]) < 0.01)
    error = np.hypot(measured[straight, 0], measured[straight, 1]) - length[straight]
    share = error / length[straight]
    return {
        "steps": int(straight.sum()),
        "mean": float(share.mean()),
        "sem": float(share.std(ddof=1) / np.sqrt(len(share))),
        "total": float(error.sum() / length[straight].sum()),
    }


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--routes", nargs="*", default=["office/loop", "campus/short"])
    parser.add_argument("--noise", nargs="*", type=float, default=[0.0, 0.03])
    parser.add_argument("--seed", type=int, default=0)
    args = parser.parse_args()
    for spec in args.routes:
        world, route = spec.split("/", 1)
        for noise in args.noise:
            b = step_length_bias(world, route, noise, args.seed)
            print(
                f"{spec}, range noise {noise:g} m: {b['steps']} straight steps, step length "
                f"{100 * b['mean']:+.2f} ± {100 * b['sem']:.2f} %, total {100 * b['total']:+.2f} %",
                flush=True,
            )


if __name__ == "__main__":
    main()
