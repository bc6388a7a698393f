"""How fast the simulator runs against real time (issue 4: at least 50x on the office route).

    .venv/bin/python -m benchmarks.sim_speed

Runs the office world's default route (720-beam lidar at 10 Hz, GPS switched on at 1 Hz)
and variants measured in the same run, each three times (the fastest run counts: the
machine is shared). The realtime factor is simulated seconds over wall seconds, the whole
run included (planning, pybullet set-up, every event); the CPU column is the same over the
process's CPU time, which other users' load does not inflate (the load average is printed
for that reason). Ratios are against the first row.
"""

from __future__ import annotations

import argparse
import os
import time
from pathlib import Path

from sim.world.config import WorldConfig, load_world
from sim.world.simulation import Simulation

WORLDS = Path(__file__).resolve().parents[1] / "worlds"


def _variant(world: WorldConfig, **changes: dict) -> WorldConfig:
    data = world.model_dump()
    for section, values in changes.items():
        if isinstance(values, dict):
            data[section] = {**data[section], **values}
        else:
            data[section] = values
    return WorldConfig.model_validate(data)


def _measure(world: WorldConfig, route: str | None, repeats: int) -> tuple[float, float, float]:
    """(simulated s, best wall s, CPU s of that run) over `repeats` full runs."""
    best = (float("inf"), float("inf"))
    sim_s = 0.0
    for _ in range(repeats):
        wall0, cpu0 = time.perf_counter(), time.process_time()
        with Simulation(world, route, seed=0) as sim:
            for _event in sim.run():
                pass
            sim_s = sim.duration_s
        wall, cpu = time.perf_counter() - wall0, time.process_time() - cpu0
        best = min(best, (wall, cpu))
    return sim_s, *best


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--repeats", type=int, default=3)
    args = parser.parse_args()
    office = load_world(WORLDS / "office.yaml")
    spec = _variant(office, gps={"enabled": True, "rate_hz": 1.0})
    assert spec.lidar.beams == 720 and spec.lidar.rate_hz == 10
    rows = [
        ("office/loop: lidar 720 @ 10 Hz, GPS 1 Hz (the spec)", spec, None),
        ("  same, rayTestBatch on all cores (ray_threads=0)", _variant(spec, ray_threads=0), None),
        ("  same, 360 beams", _variant(spec, lidar={"beams": 360}), None),
        (
            "  lidar at 0.1 Hz: motion, odometry, GPS only",
            _variant(spec, lidar={"rate_hz": 0.1}),
            None,
        ),
        (
            "campus/short: lidar 720 @ 10 Hz to 80 m, GPS 1 Hz",
            load_world(WORLDS / "campus.yaml"),
            "short",
        ),
        ("warehouse/short: 121 shelving modules", load_world(WORLDS / "warehouse.yaml"), "short"),
    ]
    results = [(label, *_measure(world, route, args.repeats)) for label, world, route in rows]
    reference = results[0][1] / results[0][2]
    header = ("configuration", "sim s", "wall s", "x real time", "x (CPU)", "ratio")
    print("{:55s} {:>7s} {:>7s} {:>11s} {:>8s} {:>6s}".format(*header))
    for label, sim_s, wall_s, cpu_s in results:
        factor = sim_s / wall_s
        cells = (label, sim_s, wall_s, factor, sim_s / cpu_s, factor / reference)
        print("{:55s} {:7.1f} {:7.2f} {:11.1f} {:8.1f} {:6.2f}".format(*cells))
    cpu_reference = results[0][1] / results[0][3]
    verdict = "meets" if reference >= 50.0 else "MISSES"
    load = ", ".join(f"{value:.2f}" for value in os.getloadavg())
    print(
        f"\nthe spec row runs {reference:.1f}x faster than real time ({cpu_reference:.1f}x per "
        f"CPU second): {verdict} the 50x target; load average {load} on {os.cpu_count()} cores"
    )


if __name__ == "__main__":
    main()
