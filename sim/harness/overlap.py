"""The simulator and the lidar odometry as one stream, inline or in a worker process.

Neither the route nor the odometry depends on what the rest of the loop does (closures, the
back-end's estimate), nor do the keyframe decisions and the keyframe steps' second
registration (their covariances' measurement): `frontends.scan_registrar` explains why. On a
machine with two cores a worker process therefore runs the simulation (ray casting), the
registration of every scan and the keyframe decisions ahead of the rest of the front-end and
the back-end, which take them in order from a bounded queue; a keyframe step's fit runs in
the worker while it is well ahead of the loop (its queue half full), else in the loop, so
that neither process idles while the other has that work to do. Both ends compute exactly
what the inline loop computes, in the same order, so the results are the same bit for bit
(tested); only the wall time changes. The worker's CPU time is reported, so the loop's CPU
time counts both processes.

Events come in the simulator's order: `GroundTruth`, `RegisteredScan` (in place of each
`LidarScan`; the wheel odometry is consumed by the registration), `GpsFix`, `Collision`.
"""

from __future__ import annotations

import multiprocessing
import os
import pickle
import queue
import signal
import sys
import time
from collections.abc import Callable, Iterator
from dataclasses import dataclass
from typing import Any

from frontends.config import KeyframeConfig, OdometryConfig
from frontends.scan_registrar import ScanRegistrar
from sim.errors import SimError
from sim.world.config import WorldConfig

#: Messages (one per lidar scan, with the events before it) the worker may be ahead by: a
#: few seconds of scans absorb the loop's bursts (a keyframe's closure search takes tens of
#: scans' time) at a few MB (a 720-beam scan's points are ~30 kB).
_QUEUE_SCANS = 64
#: How often (s) a waiting loop checks that the worker is still alive.
_POLL_S = 1.0
#: How long (s) `close` waits for a terminated worker before killing it: with the default
#: SIGTERM action it is gone in milliseconds; this only bounds a worker that is not.
_STOP_S = 5.0


def overlap_available() -> bool:
    """A worker process helps: two cores or more, and not already inside a worker (an
    ablation's parallel cells use the cores themselves; a daemonic process may not fork;
    forking a Ray worker would copy its gRPC threads' locks)."""
    process = multiprocessing.current_process()
    return (
        (os.cpu_count() or 1) >= 2
        and not process.daemon
        and process.name == "MainProcess"
        and "ray" not in sys.modules
    )


@dataclass
class StreamTimings:
    """Seconds the simulator took (in the worker when overlapped; the odometry's travel with
    each `RegisteredScan`), and the worker's CPU seconds (0 inline: the loop's own CPU time
    holds it)."""

    simulation_s: float = 0.0
    worker_cpu_s: float = 0.0
    waited_s: float = 0.0  # the loop's wall seconds spent waiting for the worker


def _events(
    world: WorldConfig,
    route: str,
    seed: int,
    odometry: OdometryConfig,
    keyframes: KeyframeConfig | None,
    step_fits: bool,
    timings: StreamTimings,
    header: list[float],
    fit_here: Callable[[], bool] | None = None,
) -> Iterator[Any]:
    """The stream, computed here: simulator events with each scan registered."""
    from sim.world.simulation import LidarScan, Simulation, WheelOdometry

    registrar = ScanRegistrar(odometry, keyframes, step_fits, fit_here)
    wheel = None
    with Simulation(world, route=route, seed=seed) as sim:
        header.append(sim.duration_s)
        events = sim.run()
        while True:
            tic = time.perf_counter()
            event = next(events, None)
            timings.simulation_s += time.perf_counter() - tic
            if event is None:
                return
            if isinstance(event, WheelOdometry):
                wheel = event.pose
            elif isinstance(event, LidarScan):
                yield registrar.register(event.t_s, event.ranges_m, event.angles_rad, wheel)
            else:
                yield event


def _ahead(out: Any) -> bool:
    """The worker is well ahead of the loop (its queue half full or more): it has time for
    the keyframe steps' fits, which the loop otherwise makes. Where they run changes nothing
    but the time (the same computation), so the queue's timing may decide."""
    try:
        return out.qsize() >= _QUEUE_SCANS // 2
    except NotImplementedError:  # macOS has no sem_getvalue: the worker fits every step
        return True


def _worker(
    out: Any,
    world: WorldConfig,
    route: str,
    seed: int,
    odometry: OdometryConfig,
    keyframes: KeyframeConfig | None,
    step_fits: bool,
) -> None:
    """The worker process: the stream in messages of one scan and the events before it."""
    from frontends.scan_registrar import RegisteredScan

    # the fork inherits the parent's handlers (`linslam run` turns SIGTERM into an
    # interrupt): the loop alone decides, and its `terminate` must end the worker at once
    signal.signal(signal.SIGTERM, signal.SIG_DFL)
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    timings = StreamTimings()
    header: list[float] = []
    batch: list[Any] = []
    try:
        stream = _events(
            world, route, seed, odometry, keyframes, step_fits, timings, header, lambda: _ahead(out)
        )
        first = next(stream, None)
        out.put(("start", header[0]))
        if first is not None:
            batch.append(first)
        for event in stream:
            batch.append(event)
            if isinstance(event, RegisteredScan):
                out.put(("events", batch))
                batch = []
        timings.worker_cpu_s = time.process_time()
        out.put(("events", batch))
        out.put(("end", timings))
    except BaseException as error:  # handed to the loop, which raises it
        try:
            pickle.loads(pickle.dumps(error))  # the loop must be able to rebuild it
        except Exception:  # an error that cannot travel: its message does
            error = SimError(f"the simulation worker failed: {type(error).__name__}: {error}")
        out.put(("error", error))
    out.close()
    out.join_thread()


class ScanStream:
    """The stream of one simulated run, overlapped in a worker process or inline.

    with ScanStream(world, route, seed, odometry_config, overlap=True,
                    keyframes=keyframe_config, step_fits=True) as stream:
        for event in stream.events():
            ...
    stream.timings  # complete once the events are consumed
    """

    def __init__(
        self,
        world: WorldConfig,
        route: str,
        seed: int,
        odometry: OdometryConfig,
        *,
        overlap: bool,
        keyframes: KeyframeConfig | None = None,
        step_fits: bool = False,
    ) -> None:
        self.overlap = overlap
        self.timings = StreamTimings()
        self._args = (world, route, seed, odometry, keyframes, step_fits)
        self._process: Any = None
        self._queue: Any = None
        self._inline: Iterator[Any] | None = None
        header: list[float] = []
        if overlap:
            # fork: the worker inherits the world and the config, nothing is imported again
            context = multiprocessing.get_context("fork")
            self._queue = context.Queue(maxsize=_QUEUE_SCANS)
            self._process = context.Process(
                target=_worker, args=(self._queue, *self._args), daemon=True
            )
            self._process.start()
            try:
                kind, value = self._get()
                if kind == "error":
                    raise value
            except BaseException:
                self.close()
                raise
            self.duration_s = float(value)
        else:
            self._inline = _events(*self._args, self.timings, header)
            self._first = next(self._inline, None)
            self.duration_s = float(header[0])

    def _get(self) -> tuple[str, Any]:
        tic = time.perf_counter()
        try:
            while True:
                try:
                    return self._queue.get(timeout=_POLL_S)
                except queue.Empty:
                    if not self._process.is_alive():
                        raise SimError(
                            f"the simulation worker stopped (exit code "
                            f"{self._process.exitcode}) before the end of the route"
                        ) from None
        finally:
            self.timings.waited_s += time.perf_counter() - tic

    def events(self) -> Iterator[Any]:
        """Every event of the run in order (once)."""
        if not self.overlap:
            assert self._inline is not None
            if self._first is not None:
                yield self._first
            yield from self._inline
            return
        while True:
            kind, value = self._get()
            if kind == "events":
                yield from value
            elif kind == "end":
                waited = self.timings.waited_s
                self.timings = value
                self.timings.waited_s = waited
                return
            else:
                raise value

    def close(self) -> None:
        """Stop the worker if it still runs (idempotent)."""
        if self._process is not None:
            if self._process.is_alive():
                self._process.terminate()
            self._process.join(timeout=_STOP_S)
            if self._process.is_alive():  # never wait on a worker that does not stop
                self._process.kill()
                self._process.join()
            self._queue.close()
            self._queue.cancel_join_thread()
            self._process = None
        if self._inline is not None:
            self._inline.close()  # closes the simulation
            self._inline = None

    def __enter__(self) -> ScanStream:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()
