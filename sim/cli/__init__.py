"""The `linslam` console script: thin commands that call one library function each.

Every sub-command lives in its own module of this package and registers itself on `app`.
Heavy imports happen inside the commands so that `linslam --help` stays instant.
Known errors (`LinslamError`, `SimError`) become one line on stderr and exit code 2;
anything else is a bug and keeps its traceback.
"""

from __future__ import annotations

import logging
import sys

import typer

from linslam.errors import LinslamError
from sim.errors import SimError

app = typer.Typer(
    add_completion=False,
    no_args_is_help=True,
    pretty_exceptions_enable=False,
    help="linslam: a linear 2D pose-graph back-end, evaluated in the loop.",
)

# Sub-commands register themselves on import (one module per command).
from sim.cli import ablate as _ablate  # noqa: E402, F401
from sim.cli import compare as _compare  # noqa: E402, F401
from sim.cli import frontend as _frontend  # noqa: E402, F401
from sim.cli import run as _run  # noqa: E402, F401
from sim.cli import simulate as _simulate  # noqa: E402, F401
from sim.cli import solve as _solve  # noqa: E402, F401
from sim.cli import synth as _synth  # noqa: E402, F401


def main(argv: list[str] | None = None) -> int:
    """Entry point: run the CLI, turning known errors into one line."""
    logging.basicConfig(level=logging.WARNING, format="%(levelname)s %(name)s: %(message)s")
    try:
        # Standalone mode: usage errors print click's usage line and raise SystemExit(2).
        app(args=argv, prog_name="linslam", standalone_mode=True)
    except SystemExit as exit_:
        code = exit_.code
        return code if isinstance(code, int) else (0 if code is None else 1)
    except (LinslamError, SimError) as error:
        print(f"linslam: error: {error}", file=sys.stderr)
        return 2
    except MemoryError:  # outside a factorisation (which says more): still one line
        print(
            "linslam: error: out of memory; try a machine with more memory or a smaller "
            "graph (a factorisation that runs out names its system and size)",
            file=sys.stderr,
        )
        return 2
    except KeyboardInterrupt:
        print("linslam: interrupted", file=sys.stderr)
        return 130
    return 0


if __name__ == "__main__":
    sys.exit(main())
