"""The core command line: `linslam solve` and `linslam synth`, on the library alone.

`make_app(commands)` builds the typer app from plain command functions; `main` runs it
with the CLI's error rule: known errors (`LinslamError`, plus the classes a caller adds)
and running out of memory become one line on stderr and exit code 2; a missing optional
dependency becomes one line naming the extra to install (exit code 2); anything else is a
bug and keeps its traceback.

The `linslam` console script (`sim.cli`) is these two commands plus the harness's; a
checkout with the core dependencies alone runs them as `python -m linslam`. Heavy imports
happen inside the commands, so that `--help` loads neither numpy nor the extras.
"""

from __future__ import annotations

import logging
import sys
from collections.abc import Callable, Iterable, Mapping

import typer

from linslam.cli.solve import solve
from linslam.cli.synth import synth
from linslam.errors import LinslamError

#: The commands that need the core dependencies only.
CORE_COMMANDS: tuple[Callable[..., None], ...] = (solve, synth)

HELP = "linslam: a linear 2D pose-graph back-end, evaluated in the loop."


def make_app(commands: Iterable[Callable[..., None]], help: str = HELP) -> typer.Typer:
    """A typer app with one sub-command per function (named after it).

    Plain-text help (no rich rendering): rich alone costs more start-up time than the
    0.5 s a `--help` may take.
    """
    app = typer.Typer(
        add_completion=False,
        no_args_is_help=True,
        pretty_exceptions_enable=False,
        rich_markup_mode=None,
        help=help,
    )
    for command in commands:
        app.command()(command)
    return app


def missing_extra_message(error: ModuleNotFoundError, extras: Mapping[str, str]) -> str | None:
    """One line naming the extra that provides the missing module, or None if none does."""
    module = (error.name or "").split(".")[0]
    extra = extras.get(module)
    if extra is None:
        return None
    return (
        f"this command needs the optional dependencies of linslam[{extra}] (no module named "
        f"{module!r}); install them with: pip install 'linslam[{extra}]'"
    )


def main(
    argv: list[str] | None = None,
    *,
    commands: Iterable[Callable[..., None]] = CORE_COMMANDS,
    known_errors: tuple[type[BaseException], ...] = (),
    extras: Mapping[str, str] | None = None,
) -> int:
    """Run the CLI on `argv` (default: `sys.argv[1:]`); returns the exit code.

    Args:
        commands: the sub-commands (default: the core ones).
        known_errors: exception classes printed as one line, beside `LinslamError`.
        extras: top-level module name -> the extra that installs it, for the one-line
            message when a command's import fails.
    """
    logging.basicConfig(level=logging.WARNING, format="%(levelname)s %(name)s: %(message)s")
    app = make_app(commands)
    try:
        # Standalone mode: usage errors print click's usage line and raise SystemExit(2).
        app(args=argv, prog_name="linslam", standalone_mode=True)
    except SystemExit as exit_:
        code = exit_.code
        return code if isinstance(code, int) else (0 if code is None else 1)
    except (LinslamError, *known_errors) as error:
        print(f"linslam: error: {error}", file=sys.stderr)
        return 2
    except MemoryError:  # outside a factorisation (which says more): still one line
        print(
            "linslam: error: out of memory; try a machine with more memory or a smaller "
            "graph (a factorisation that runs out names its system and size)",
            file=sys.stderr,
        )
        return 2
    except ModuleNotFoundError as error:
        message = missing_extra_message(error, extras or {})
        if message is None:
            raise
        print(f"linslam: error: {message}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print("linslam: interrupted", file=sys.stderr)
        return 130
    return 0
