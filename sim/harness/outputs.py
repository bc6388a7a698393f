"""The one rule for output folders of `run`, `simulate` and `frontend`.

- No `--out`: a new folder named after the work and the time it started
  (`runs/office-loop-0-20250101-120000/`), so running the same command twice keeps both.
- `--out DIR` that does not exist or is empty: written there.
- `--out DIR` that holds a previous output of the same command: replaced only with
  `--overwrite` (the new folder appears whole, then the old one is removed).
- Anything else (a file, a folder of other files): refused, never replaced.

The check runs before any work, so a refusal costs nothing; the writers check again when
they rename their finished folder into place.
"""

from __future__ import annotations

import os
from datetime import datetime
from pathlib import Path

from linslam.errors import InputError

#: Where the dated default folders go (relative to the working directory).
RUNS = Path("runs")


def dated_folder(name: str, runs: Path = RUNS, now: datetime | None = None) -> Path:
    """`runs/<name>-<YYYYmmdd-HHMMSS>`, with `-2`, `-3`, ... if that already exists."""
    stamp = (now or datetime.now()).strftime("%Y%m%d-%H%M%S")
    candidate = runs / f"{name}-{stamp}"
    n = 2
    while candidate.exists():
        candidate = runs / f"{name}-{stamp}-{n}"
        n += 1
    return candidate


def is_previous_output(folder: Path, markers: tuple[str, ...]) -> bool:
    """Does `folder` hold every marker file of a previous output?"""
    return all((folder / name).is_file() for name in markers)


def check_output_folder(
    folder: Path, *, overwrite: bool, markers: tuple[str, ...], kind: str
) -> None:
    """Raise `InputError` unless `folder` may be written (see the module docstring).

    Args:
        folder: the output folder.
        overwrite: the user asked to replace a previous output.
        markers: the files every previous output of this kind holds.
        kind: what the output is, for the message ("run folder", "log folder").
    """
    folder = Path(folder)
    if folder.exists() and not folder.is_dir():
        raise InputError(f"exists and is not a folder; give a new --out for the {kind}", folder)
    if not folder.is_dir() or not any(folder.iterdir()):
        if folder.is_dir() and not os.access(folder, os.W_OK):
            raise InputError("the folder is not writable; choose another --out", folder)
        return
    if not is_previous_output(folder, markers):
        raise InputError(
            f"the folder exists and is not a previous {kind} (it lacks {', '.join(markers)}); "
            "it is never replaced: choose another --out or empty it",
            folder,
        )
    if not overwrite:
        raise InputError(
            f"holds a previous {kind}; pass --overwrite to replace it, or choose another --out",
            folder,
        )
