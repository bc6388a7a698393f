"""The `linslam` console script: the core commands of `linslam.cli` and the harness's.

One module per command, each a plain function that `linslam.cli.make_app` registers.
`solve` and `synth` need the core dependencies only; `run`, `simulate`, `frontend` and
`ablate` need the `sim` extra, `compare` the `baselines` one: without it a command says in
one line which extra to install. Known errors (`LinslamError`, `SimError`) become one line
on stderr and exit code 2; anything else is a bug and keeps its traceback.
"""

from __future__ import annotations

import sys

from linslam.cli import CORE_COMMANDS
from linslam.cli import main as _core_main
from sim.cli.ablate import ablate
from sim.cli.compare import compare
from sim.cli.frontend import frontend
from sim.cli.import_log import import_log
from sim.cli.run import run
from sim.cli.simulate import simulate
from sim.errors import SimError

#: The harness's sub-commands, beside the core ones.
HARNESS_COMMANDS = (ablate, compare, frontend, import_log, run, simulate)

#: Top-level module -> the extra of pyproject.toml that installs it.
EXTRAS = {
    "pybullet": "sim",
    "kiss_icp": "sim",
    "matplotlib": "sim",
    "yaml": "sim",
    "tqdm": "sim",
    "gtsam": "baselines",
    "ray": "ray",
}


def main(argv: list[str] | None = None) -> int:
    """Entry point of the console script: every sub-command, known errors as one line."""
    return _core_main(
        argv,
        commands=sorted((*CORE_COMMANDS, *HARNESS_COMMANDS), key=lambda c: c.__name__),
        known_errors=(SimError,),
        extras=EXTRAS,
    )


if __name__ == "__main__":
    sys.exit(main())
