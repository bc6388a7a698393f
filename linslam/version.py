"""The code version: `git describe` of a checkout, else the installed package's version.

Recorded beside every result (a run's config.yaml) and printed by `linslam --version`, so
that a number can be traced to the code that produced it.
"""

from __future__ import annotations

import subprocess
from functools import cache
from importlib import metadata
from pathlib import Path


def package_version() -> str:
    """The installed distribution's version (pyproject.toml's), or "unknown"."""
    try:
        return metadata.version("linslam")
    except metadata.PackageNotFoundError:
        return "unknown"


@cache
def git_describe() -> str | None:
    """`git describe --always --dirty --tags` of the checkout holding this package, or None
    when it is not in a git checkout (an installed wheel) or git is absent."""
    root = Path(__file__).resolve().parents[1]
    if not (root / ".git").exists():  # a worktree's .git is a file, a clone's a folder
        return None
    try:
        done = subprocess.run(
            ["git", "describe", "--always", "--dirty", "--tags"],
            cwd=root,
            capture_output=True,
            text=True,
            timeout=10,
            check=False,
        )
    except (OSError, subprocess.SubprocessError):
        return None
    described = done.stdout.strip()
    return described if done.returncode == 0 and described else None


def code_version() -> dict[str, str | None]:
    """`{"package": "0.1.0", "git": "de0a1dd-dirty"}` (`git` None outside a checkout)."""
    return {"package": package_version(), "git": git_describe()}


def version_line() -> str:
    """One line for `--version`: `linslam 0.1.0 (git de0a1dd-dirty)`."""
    version = code_version()
    git = f" (git {version['git']})" if version["git"] else ""
    return f"linslam {version['package']}{git}"
