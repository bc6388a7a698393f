"""`Rows`: a numpy array that grows along its first axis (amortised O(1) appends).

`data` is the whole storage (its first `n` rows valid): the online stages index and write
it in place, row by row, without slicing. `view` is the valid part.
"""

from __future__ import annotations

import numpy as np
from numpy.typing import ArrayLike, NDArray


class Rows:
    """A growable array of rows shaped `tail`."""

    def __init__(self, tail: tuple[int, ...] = (), dtype=np.float64, capacity: int = 64):
        self.data = np.zeros((capacity, *tail), dtype=dtype)
        self.n = 0

    def append(self, value) -> int:
        """Append one row; returns its index."""
        if self.n == len(self.data):
            self._grow(2 * len(self.data))
        self.data[self.n] = value
        self.n += 1
        return self.n - 1

    def append_many(self, values: ArrayLike) -> None:
        """Append `len(values)` rows."""
        values = np.asarray(values, dtype=self.data.dtype)
        need = self.n + len(values)
        if need > len(self.data):
            self._grow(max(2 * len(self.data), need))
        self.data[self.n : need] = values
        self.n = need

    def set_all(self, values: ArrayLike) -> None:
        """Replace the rows by `values` (copied)."""
        values = np.array(values, dtype=self.data.dtype, copy=True)
        if len(values) == 0:
            values = np.zeros((64, *self.data.shape[1:]), dtype=self.data.dtype)
            self.data, self.n = values, 0
            return
        self.data, self.n = values, len(values)

    @property
    def view(self) -> NDArray:
        """The valid rows (a view: writes go through)."""
        return self.data[: self.n]

    def _grow(self, capacity: int) -> None:
        grown = np.zeros((capacity, *self.data.shape[1:]), dtype=self.data.dtype)
        grown[: self.n] = self.data[: self.n]
        self.data = grown
