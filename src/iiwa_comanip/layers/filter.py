"""Moving average filter layer (paper sec. 3.2, eq. 11).

``V_f = (1/K) Σ V_i`` over the last K twists. Before K samples have arrived, the mean of the
ones received so far (DESIGN.md), so the first output equals the first input.

The mean is recomputed from the ring buffer on every update (``K × dim`` additions, one numpy
call): unlike a running sum it cannot drift, and a large old sample leaves no residue after it
has dropped out of the window. The call is the ufunc's ``np.add.reduce`` into a preallocated
sum (``np.sum``'s Python wrapper costs twice the reduction itself for K = 20).
"""

from __future__ import annotations

from typing import Any

import numpy as np

_add_reduce = np.add.reduce   # (array, axis=, out=): the sum into a preallocated array


class MovingAverage:
    """Mean of the last ``size`` vectors of length ``dim`` (eq. 11)."""

    def __init__(self, size: int, dim: int = 3) -> None:
        if isinstance(size, bool) or not isinstance(size, int) or size < 1:
            raise ValueError(f"MovingAverage size = {size!r}: an integer >= 1 (K of eq. 11)")
        if isinstance(dim, bool) or not isinstance(dim, int) or dim < 1:
            raise ValueError(f"MovingAverage dim = {dim!r}: an integer >= 1")
        self.size = size
        self.dim = dim
        self._ring = np.zeros((size, dim))
        self._sum = np.zeros(dim)
        self._next = 0      # slot the next sample goes to
        self._count = 0     # samples held, <= size

    @property
    def count(self) -> int:
        """Number of samples currently averaged (``min(received since reset, size)``)."""
        return self._count

    def reset(self) -> None:
        """Forget every sample (e.g. at the start of a co-manipulation)."""
        self._next = 0
        self._count = 0

    def update(self, v: Any) -> np.ndarray:
        """Add one vector (length ``dim``) and return the mean of the last ``min(n, size)`` ones (a new array)."""
        self._ring[self._next] = v
        self._next += 1
        if self._next == self.size:
            self._next = 0
        if self._count < self.size:
            self._count += 1
            if self._count < self.size:
                # only the first `count` slots hold samples (they were filled from slot 0)
                _add_reduce(self._ring[:self._count], axis=0, out=self._sum)
                return self._sum / self._count
        _add_reduce(self._ring, axis=0, out=self._sum)
        return self._sum / self.size
