"""The shared g2o data sets (../shared/data), as the benchmarks read them."""

from __future__ import annotations

from collections.abc import Iterator
from pathlib import Path

DATA = Path(__file__).resolve().parents[1] / ".." / "shared" / "data"


def shared_files(stems, say=print) -> Iterator[tuple[str, Path]]:
    """`(stem, path)` of each requested data set that exists; says which are skipped."""
    for stem in stems:
        path = DATA / f"{stem}.g2o"
        if path.exists():
            yield stem, path
        else:
            say(f"skip {stem}: {path} is absent")
