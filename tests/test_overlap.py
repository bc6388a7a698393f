"""The simulator and the odometry in a worker process (`sim.harness.overlap`): the same run
bit for bit as inline, with GPS and loop closures; the worker's errors reach the caller."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
import yaml
from sim_worlds import box_room

from frontends.config import FrontEndConfig
from sim.errors import SimError
from sim.harness.loop import simulate_and_estimate
from sim.harness.overlap import ScanStream
from sim.harness.run_data import ExperimentConfig
from sim.world.config import world_to_yaml

#: two laps of the box room (about 40 s simulated): revisits for closures, GPS at 1 Hz
_LAPS = {
    "laps": {
        "start": [2.0, 2.0],
        "segments": [
            {"type": "goto", "to": [8.0, 2.0]},
            {"type": "goto", "to": [8.0, 4.0]},
            {"type": "goto", "to": [2.0, 4.0]},
            {"type": "goto", "to": [2.0, 2.0]},
            {"type": "rotate", "angle_deg": 90},
            {"type": "goto", "to": [8.0, 2.0]},
            {"type": "goto", "to": [8.0, 4.0]},
        ],
    }
}


@pytest.fixture(scope="module")
def laps_world(tmp_path_factory) -> Path:
    path = tmp_path_factory.mktemp("worlds") / "laps.yaml"
    world = box_room(routes=_LAPS, gps={"enabled": True, "rate_hz": 1.0, "sigma_m": 1.0})
    data = yaml.safe_load(world_to_yaml(world))
    del data["name"]
    path.write_text(yaml.safe_dump(data, sort_keys=False))
    return path


def test_the_overlapped_run_equals_the_inline_run_bit_for_bit(laps_world):
    config = ExperimentConfig(str(laps_world), route="laps", seed=3, baselines=False)
    inline = simulate_and_estimate(config, progress=False, overlap=False)
    overlapped = simulate_and_estimate(config, progress=False, overlap=True)
    assert overlapped.timings.overlapped and not inline.timings.overlapped
    assert overlapped.gps_used and len(overlapped.gps) >= 20  # measured 38 fixes attached
    assert len(overlapped.frontend.closures) >= 40  # measured 102 closures
    a, b = inline.frontend, overlapped.frontend
    assert np.array_equal(a.keyframe_odometry_poses, b.keyframe_odometry_poses)
    assert np.array_equal(np.array(a.scan_poses), np.array(b.scan_poses))
    assert [(c.i, c.k, *c.T_ik.as_array()) for c in a.closures] == [
        (c.i, c.k, *c.T_ik.as_array()) for c in b.closures
    ]
    assert np.array_equal(inline.truth, overlapped.truth)
    for method, poses in inline.estimates.items():
        assert np.array_equal(poses, overlapped.estimates[method]), method
    # the worker's CPU seconds are counted: the same work, about the same CPU time as inline
    # (measured 2.2 s inline, 2.5 s overlapped, 1.14; 1.50 at load 8, where two processes
    # contend for caches). Without the worker's seconds the ratio is about 0.5, counted twice
    # about 2.3: the bounds sit between those failures and the measured spread.
    ratio = overlapped.timings.loop_cpu_s / inline.timings.loop_cpu_s
    assert 0.75 < ratio < 1.85, ratio


def test_an_error_in_the_worker_is_raised_in_the_loop(laps_world):
    from sim.world.config import load_world

    world = load_world(laps_world)
    odometry = FrontEndConfig().odometry
    # a route the world does not have: the worker's Simulation refuses it, the caller hears
    with pytest.raises(SimError, match="has no route 'nowhere'"):
        ScanStream(world, "nowhere", 0, odometry, overlap=True)


def test_the_worker_ends_under_a_parent_that_catches_sigterm(laps_world):
    # `linslam run` turns SIGTERM into an interrupt and the fork inherits that handler; the
    # worker must still end when the loop terminates it (this hung the suite once: the
    # worker caught the loop's SIGTERM mid-exit and waited on its queue forever)
    import signal

    from sim.world.config import load_world

    def interrupt(*_):
        raise KeyboardInterrupt

    world = load_world(laps_world)
    previous = signal.signal(signal.SIGTERM, interrupt)
    try:
        stream = ScanStream(world, "laps", 0, FrontEndConfig().odometry, overlap=True)
        process = stream._process
        next(iter(stream.events()))
        stream.close()  # terminates the worker mid-route
        assert not process.is_alive() and process.exitcode == -signal.SIGTERM
        with pytest.raises(SimError, match="has no route 'nowhere'"):
            ScanStream(world, "nowhere", 0, FrontEndConfig().odometry, overlap=True)
    finally:
        signal.signal(signal.SIGTERM, previous)


def test_keyframe_steps_fitted_by_the_registrar_equal_the_front_ends_own(laps_world, monkeypatch):
    """The registrar's keyframes and step fits (made in the worker when overlapped, at every
    keyframe or only at some, the loop making the others) give the front-end exactly what it
    computes itself from a stream without them: the same keyframes, odometry covariances
    and closures; a registrar whose settings disagree with the front-end's is refused."""
    import itertools

    import sim.harness.overlap as overlap
    from frontends.pipeline import FrontEnd, OdometryOnlyBackEnd
    from frontends.scan_registrar import RegisteredScan, ScanRegistrar
    from linslam.errors import LinslamError
    from sim.world.config import load_world

    world = load_world(laps_world)
    config = FrontEndConfig()

    def run(**registrar) -> FrontEnd:
        frontend = FrontEnd(config, OdometryOnlyBackEnd())
        with ScanStream(world, "laps", 0, config.odometry, overlap=False, **registrar) as s:
            for event in s.events():
                if isinstance(event, RegisteredScan):
                    frontend.process_registered(event)
        return frontend

    own = run()
    made = run(keyframes=config.keyframes, step_fits=True)
    flip = itertools.cycle([True, True, False])  # the worker fits two steps of three
    monkeypatch.setattr(
        overlap, "ScanRegistrar", lambda *a: ScanRegistrar(*a[:3], fit_here=lambda: next(flip))
    )
    shared = run(keyframes=config.keyframes, step_fits=True)
    monkeypatch.undo()
    assert len(made.keyframes) >= 30 and len(made.closures) >= 40  # measured 65, 102
    a = np.array([o.covariance for o in own.odometry_constraints])
    for other in (made, shared):
        assert np.array_equal(own.keyframe_odometry_poses, other.keyframe_odometry_poses)
        assert np.array_equal(a, np.array([o.covariance for o in other.odometry_constraints]))
        assert [(c.i, c.k, *c.T_ik.as_array()) for c in own.closures] == [
            (c.i, c.k, *c.T_ik.as_array()) for c in other.closures
        ]
    with pytest.raises(LinslamError, match="from_registration"):
        run(keyframes=config.keyframes, step_fits=False)
