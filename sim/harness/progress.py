"""Progress of long work on stderr: a live bar on a terminal, plain lines in a log.

`Progress(total, unit, desc)` is a tqdm bar when stderr is a terminal; when it is not (a
CI log, `make run 2> log`, a scheduler's output file) it prints one plain line each time
another `step_pct` % is done, so that a log holds ten lines, not ten thousand carriage
returns. Both forms take the same calls: `update_to(n)`, `set_postfix(...)`, `write(line)`
(a message that does not break the bar), `close()`.
"""

from __future__ import annotations

import sys
from typing import Any, TextIO

#: A plain line every this many percent of the total.
PLAIN_STEP_PCT = 10


class Progress:
    """Progress towards `total` (in `unit`s) of the work named `desc`; see the module."""

    def __init__(
        self,
        total: float,
        unit: str,
        desc: str,
        *,
        enabled: bool = True,
        step_pct: int = PLAIN_STEP_PCT,
        stream: TextIO | None = None,
    ) -> None:
        self.total = float(total)
        self.unit = unit
        self.desc = desc
        self.enabled = enabled
        self.n = 0.0
        self._stream = stream if stream is not None else sys.stderr
        self._step = max(int(step_pct), 1)
        self._next_pct = self._step
        self._postfix: dict[str, Any] = {}
        self._bar = None
        if enabled and _is_terminal(self._stream):
            from tqdm import tqdm

            self._bar = tqdm(total=total, unit=unit, desc=desc, leave=False, file=self._stream)

    @property
    def plain(self) -> bool:
        """True when progress is printed as plain lines (stderr is not a terminal)."""
        return self.enabled and self._bar is None

    def update_to(self, n: float) -> None:
        """The work done so far is `n` (of `total`)."""
        self.n = float(n)
        if self._bar is not None:
            self._bar.update(self.n - self._bar.n)
            return
        if not self.enabled or self.total <= 0:
            return
        pct = 100.0 * self.n / self.total
        if pct + 1e-9 >= self._next_pct and pct < 100.0:
            self._line(f"{int(pct // self._step) * self._step:3d} %")
            self._next_pct = (int(pct // self._step) + 1) * self._step

    def update(self, step: float = 1.0) -> None:
        """`step` more units done."""
        self.update_to(self.n + step)

    def set_postfix(self, **values: Any) -> None:
        """Counters shown beside the bar (and in the next plain line)."""
        self._postfix = values
        if self._bar is not None:
            self._bar.set_postfix(values, refresh=False)

    def write(self, message: str) -> None:
        """A message line that does not break the bar."""
        if self._bar is not None:
            self._bar.write(message, file=self._stream)
        else:
            print(message, file=self._stream, flush=True)

    def close(self) -> None:
        """End the bar (a plain log gets its last line, 100 %, when the work was all done)."""
        if self._bar is not None:
            self._bar.close()
            self._bar = None
        elif self.plain and self.total > 0 and self.n >= self.total and self._next_pct <= 100:
            self._line("100 %")
            self._next_pct = 101
        self.enabled = False

    def __enter__(self) -> Progress:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def _line(self, pct: str) -> None:
        done = f"{self.n:.4g}/{self.total:.4g} {self.unit}"
        extra = "".join(f", {k} {v}" for k, v in self._postfix.items())
        print(f"{self.desc}: {pct} ({done}{extra})", file=self._stream, flush=True)


def _is_terminal(stream: TextIO) -> bool:
    try:
        return bool(stream.isatty())
    except (AttributeError, ValueError):  # a closed or exotic stream
        return False
