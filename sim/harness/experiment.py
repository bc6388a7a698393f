"""The end-to-end experiment: simulator -> front-end -> online back-end -> evaluation.

    metrics = run_experiment(ExperimentConfig("worlds/office.yaml"), Path("runs/office"))

`run_experiment` is one pure function of its config (and seed): `sim.harness.loop` drives
the route (or `sim.harness.recorded` a recorded log's scans, `config.log`) with the front-end
and the gated online back-end in the loop and runs the baselines; `sim.harness.run_folder`
evaluates the run and writes its folder whole or not at all (its docstring lists the files).
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

from sim.harness.loop import simulate_and_estimate
from sim.harness.recorded import estimate_log
from sim.harness.run_data import ExperimentConfig
from sim.harness.run_folder import check_replaceable, write_run


def run_experiment(
    config: ExperimentConfig,
    out_dir: Path,
    *,
    progress: bool = True,
    threads: int | None = None,
    overwrite: bool = False,
    frontend_overrides: dict[str, Any] | None = None,
) -> dict[str, Any]:
    """Run the whole pipeline and write `out_dir` whole or not at all.

    Args:
        config: the experiment.
        out_dir: the run folder: new or empty, or a previous run's (replaced) with
            `overwrite`.
        progress: progress on stderr (simulated time, keyframes, loop closures).
        threads: threads of KISS-ICP and of the lidar's ray casting (default 1).
        frontend_overrides: front-end settings beyond those derived from the world's sensor
            or the log (a nested mapping as in a front-end YAML; only what it names changes).

    Returns:
        the `metrics.json` dictionary.

    Raises:
        InputError, SimError (ConfigError): bad config or world, unusable output folder.
    """
    out_dir = Path(out_dir)
    config.validate()
    check_replaceable(out_dir, overwrite=overwrite)
    if config.log is not None:
        data = estimate_log(
            config, overrides=frontend_overrides, progress=progress, threads=threads
        )
    else:
        data = simulate_and_estimate(
            config, progress=progress, threads=threads, overrides=frontend_overrides
        )
    return write_run(data, out_dir, threads=threads, overwrite=overwrite)
