"""The core command line: `linslam solve` and `linslam synth`, on the library alone.

`make_app(commands)` builds the typer app from plain command functions; `main` runs it
with the CLI's error rule, the same for every command:

    exit 0  done
    exit 1  done, but some parts failed (an ablation's cells: listed, retried next time)
    exit 2  bad input or environment: one line on stderr, `linslam: error: ...`, saying
            what was wrong, where, and what to do (usage errors, `LinslamError` and the
            classes a caller adds, OS errors such as a full disk or a denied write, a
            missing optional dependency named by its extra)
    exit 3  a simulated robot hit an obstacle: the route ended early (the outputs are
            written whole, with the collision recorded)
    exit 130  interrupted (Ctrl-C, or SIGTERM in the long commands): one line

Anything else is a bug and keeps its traceback. The `linslam` console script (`sim.cli`)
is these two commands plus the harness's; a checkout with the core dependencies alone runs
them as `python -m linslam`. Heavy imports happen inside the commands, so that `--help`
loads neither numpy nor the extras.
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

#: Exit codes (the module docstring).
EXIT_ERROR = 2
EXIT_COLLISION = 3
EXIT_INTERRUPTED = 130


def _click_exceptions():
    """click's exception classes as typer uses them (recent typers carry their own click)."""
    try:
        from typer._click import exceptions
    except ImportError:  # typer < 0.2x: click itself
        from click import exceptions
    return exceptions


def _print_version(value: bool) -> None:
    if value:
        from linslam.version import version_line

        typer.echo(version_line())
        raise typer.Exit(0)


def _root(
    version: bool = typer.Option(
        False,
        "--version",
        is_eager=True,
        callback=_print_version,
        help="Print the version (git describe in a checkout) and exit.",
    ),
) -> None:
    """linslam: a linear 2D pose-graph back-end, evaluated in the loop."""


def make_app(commands: Iterable[Callable[..., None]], help: str = HELP) -> typer.Typer:
    """A typer app with one sub-command per function (named after it), and `--version`.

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
    app.callback(help=help)(_root)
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


def one_line(text: str) -> str:
    """Whitespace (newlines included) collapsed: an error message as one line."""
    return " ".join(str(text).split())


def os_error_message(error: OSError) -> str:
    """`cannot write out.g2o: Permission denied` from an OSError (what, where, why)."""
    where = error.filename if error.filename is not None else ""
    if getattr(error, "filename2", None):
        where = f"{where} -> {error.filename2}"
    reason = error.strerror or one_line(str(error)) or type(error).__name__
    return f"{where}: {reason}" if where else reason


def validation_message(error: Exception) -> str:
    """A pydantic ValidationError as one line: `field: reason; other: reason`."""
    errors = getattr(error, "errors", None)
    if not callable(errors):
        return one_line(str(error))
    parts = []
    for item in errors():
        where = ".".join(str(p) for p in item.get("loc", ())) or "value"
        parts.append(f"{where}: {item.get('msg', 'invalid')} (got {item.get('input')!r})")
    return "; ".join(parts)


def _usage_error_line(error: Exception) -> str:
    ctx = getattr(error, "ctx", None)
    command = ctx.command_path if ctx is not None else "linslam"
    return f"{command}: error: {one_line(error.format_message())} (see '{command} --help')"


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
    command = typer.main.get_command(make_app(commands))
    args = sys.argv[1:] if argv is None else list(argv)
    click_errors = _click_exceptions()
    try:
        # Not click's standalone mode: it turns Ctrl-C into "Aborted!" and exit code 1, and
        # prints usage errors on four lines. Every outcome is decided here instead.
        with command.make_context("linslam", args) as ctx:
            command.invoke(ctx)
    except typer.Exit as exit_:  # --help, --version, typer.Exit(code)
        return int(exit_.exit_code)
    except click_errors.NoArgsIsHelpError as error:
        error.show()  # the help text itself, for `linslam` and `linslam CMD` without arguments
        return EXIT_ERROR
    except click_errors.ClickException as error:  # usage errors: bad option, missing argument
        print(f"{_usage_error_line(error)}", file=sys.stderr)
        return EXIT_ERROR
    except (KeyboardInterrupt, typer.Abort):
        print("linslam: interrupted", file=sys.stderr)
        return EXIT_INTERRUPTED
    except (LinslamError, *known_errors) as error:
        print(f"linslam: error: {one_line(str(error))}", file=sys.stderr)
        return EXIT_ERROR
    except MemoryError:  # outside a factorisation (which says more): still one line
        print(
            "linslam: error: out of memory; try a machine with more memory or a smaller "
            "graph (a factorisation that runs out names its system and size)",
            file=sys.stderr,
        )
        return EXIT_ERROR
    except ModuleNotFoundError as error:
        message = missing_extra_message(error, extras or {})
        if message is None:
            raise
        print(f"linslam: error: {message}", file=sys.stderr)
        return EXIT_ERROR
    except BrokenPipeError:  # `linslam ... | head`: the reader left; nothing to say
        return 0
    except OSError as error:  # a full disk, a denied write, a folder where a file goes
        print(f"linslam: error: {os_error_message(error)}", file=sys.stderr)
        return EXIT_ERROR
    except Exception as error:
        if type(error).__name__ == "ValidationError" and "pydantic" in type(error).__module__:
            print(f"linslam: error: {validation_message(error)}", file=sys.stderr)
            return EXIT_ERROR
        raise
    return 0
