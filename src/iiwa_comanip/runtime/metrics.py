"""Cumulative counters the loop keeps for ``/metrics`` (published in the status, exported by the UI process).

The loop thread only increments: :meth:`LatenessHistogram.observe` is one ``bisect`` and one list
increment per tick, :meth:`FaultCounts.update` one identity comparison per cycle. The UI process
turns :meth:`LatenessHistogram.as_dict` and :attr:`FaultCounts.by_code` (inside ``status["loop"]``
and ``status["fault_counts"]``) into Prometheus metrics (:mod:`iiwa_comanip.ui.metrics`).
"""

from __future__ import annotations

from bisect import bisect_left
from collections.abc import Sequence

__all__ = ["FaultCounts", "LATENESS_BUCKETS_US", "LatenessHistogram"]

#: upper bounds of the lateness buckets [us] (a tick ``lateness <= bound`` falls in that bucket)
LATENESS_BUCKETS_US: tuple[float, ...] = (10.0, 25.0, 50.0, 100.0, 250.0, 500.0, 1000.0, 2500.0, 5000.0,
                                          10000.0, 50000.0)


class LatenessHistogram:
    """Cumulative histogram of tick lateness (Prometheus semantics: ``le`` buckets, sum, count)."""

    def __init__(self, bounds_us: Sequence[float] = LATENESS_BUCKETS_US) -> None:
        self.bounds_us = tuple(float(b) for b in bounds_us)
        self._counts = [0] * (len(self.bounds_us) + 1)     # last: above every bound (+Inf only)
        self.sum_us = 0.0
        self.count = 0

    def observe(self, lateness_s: float) -> None:
        """One tick's lateness [s] (negative counts as 0)."""
        us = lateness_s * 1e6 if lateness_s > 0.0 else 0.0
        self._counts[bisect_left(self.bounds_us, us)] += 1
        self.sum_us += us
        self.count += 1

    def cumulative(self) -> list[int]:
        """Ticks with lateness <= each bound, then the total (the ``+Inf`` bucket)."""
        out = []
        acc = 0
        for c in self._counts:
            acc += c
            out.append(acc)
        return out

    def as_dict(self) -> dict[str, object]:
        """``{"le_us": [...], "counts": [cumulative..., total], "sum_us", "count"}`` (JSON-ready)."""
        return {"le_us": list(self.bounds_us), "counts": self.cumulative(), "sum_us": self.sum_us,
                "count": self.count}


class FaultCounts:
    """How many faults latched, by code, over the process' life (a new latch = a new fault object)."""

    def __init__(self) -> None:
        self.by_code: dict[str, int] = {}
        self._last: object | None = None

    def update(self, fault: object | None) -> None:
        """Call every cycle with the controller's current fault (``Fault`` with ``.code.value``, or None)."""
        if fault is self._last:
            return
        self._last = fault
        if fault is not None:
            code = getattr(getattr(fault, "code", None), "value", str(fault))
            self.by_code[code] = self.by_code.get(code, 0) + 1
