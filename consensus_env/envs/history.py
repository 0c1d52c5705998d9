"""The recent states of every row, kept for rendering."""

from __future__ import annotations

from typing import Any

import numpy as np
from numpy.typing import NDArray

HISTORY_LENGTH = 200


class TrajectoryBuffer:
    """Ring buffer of the last ``length`` states of ``B`` rows, for rendering.

    Arrays ``t (L, B)``, ``x, r (L, B, n)``; each row remembers how many entries belong to its
    current episode.
    """

    def __init__(self, batch_size: int, n: int, length: int = HISTORY_LENGTH) -> None:
        self.length = length
        self.t = np.zeros((length, batch_size))
        self.x = np.zeros((length, batch_size, n))
        self.r = np.zeros((length, batch_size, n))
        self.count = np.zeros(batch_size, dtype=np.intp)
        self.pos = 0

    def push(self, t: NDArray[Any], x: NDArray[Any], r: NDArray[Any]) -> None:
        """Append the states of all rows: ``t (B,)``, ``x, r (B, n)``."""
        self.t[self.pos], self.x[self.pos], self.r[self.pos] = t, x, r
        self.pos = (self.pos + 1) % self.length
        self.count = np.minimum(self.count + 1, self.length)

    def restart(self, rows: NDArray[np.intp], t: NDArray[Any], x: NDArray[Any], r: NDArray[Any]) -> None:
        """Start new episodes in ``rows``: their history becomes the single latest entry."""
        last = (self.pos - 1) % self.length
        self.t[last, rows], self.x[last, rows], self.r[last, rows] = t, x, r
        self.count[rows] = 1

    def row(self, b: int) -> tuple[NDArray[np.float64], NDArray[np.float64], NDArray[np.float64]]:
        """Row ``b``'s history in time order: ``t (k,)``, ``x, r (k, n)``."""
        k = int(self.count[b])
        idx = (self.pos - k + np.arange(k)) % self.length
        return self.t[idx, b], self.x[idx, b], self.r[idx, b]
