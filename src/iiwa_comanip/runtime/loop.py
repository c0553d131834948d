"""Fixed-rate loop on an absolute schedule, with overrun / skipped-tick counters and lateness statistics.

Schedule
--------
Tick ``k`` is due at the absolute time ``t_k = t0 + k * T`` with ``T = 1 / rate_hz`` and ``t0`` the clock
reading when the loop starts. Waiting for ``t_k`` sleeps until ``t_k - busy_wait_s`` and then spins on the
clock until ``t_k`` (the sleep of a general-purpose kernel wakes late by tens of microseconds; the spin
removes most of that). Because the schedule is absolute, a late wake-up does not shift the following ticks:
errors do not accumulate.

When :meth:`RateLoop.wait_next` is called for tick ``k`` at time ``now``:

* ``now < t_k``: wait for ``t_k`` (the normal case).
* ``t_k <= now < t_{k+1}``: the tick is late but still usable: it runs at once, late by ``now - t_k``, and
  the cycle that just ended counts as an **overrun** (its work ran past the next deadline).
* ``now >= t_{k+1}``: tick ``k`` was **missed entirely** (a stall). The loop does not catch up with a burst
  of back-to-back cycles: it skips ahead to the first tick ``t_j > now``, counts ``j - k`` **skipped**
  ticks and one overrun, and waits for ``t_j``. The tick reports ``dt_s = (j - k_prev) * T`` so the
  control layers integrate the real elapsed schedule time.
* The sleep itself wakes after ``t_{k+1}`` (an overloaded machine without real-time priority): the latest
  due tick ``t_j <= now`` is released at once instead, the ticks in between count as skipped (not as an
  overrun: the cycle's work was on time). So a released tick is always less than one period late.

Lateness ``now - t_k`` (after the wait) is kept in a fixed-size ring (the last ``window`` ticks);
percentiles are computed only when :meth:`RateLoop.stats` is called, never per tick. Consecutive overruns
form a *streak*; the supervisor latches a fault when the streak exceeds its limit.

The clock and sleep functions are injectable, so tests drive the loop with a fake clock.
"""

from __future__ import annotations

import math
import time
from dataclasses import asdict, dataclass
from collections.abc import Callable, Iterator

import numpy as np

__all__ = ["LoopStats", "RateLoop", "Tick"]


@dataclass(frozen=True, slots=True)
class Tick:
    """One scheduled cycle.

    ``index`` is the schedule index ``k`` (``t_k = t0 + k * T``), ``t_s`` the scheduled time ``t_k`` [s]
    and ``now_s`` the clock reading when the tick was released [s] (both on the loop's clock).
    ``lateness_s = now_s - t_s`` [s]. ``dt_s`` is the schedule time since the previous tick [s]
    (``T``, or a multiple of ``T`` after skipped ticks; ``0`` for the first tick). ``skipped`` is the
    number of ticks skipped just before this one; ``overrun`` says whether the previous cycle's work ran
    past its deadline.
    """

    index: int
    t_s: float
    now_s: float
    lateness_s: float
    dt_s: float
    skipped: int
    overrun: bool


@dataclass(frozen=True, slots=True)
class LoopStats:
    """Counters and lateness statistics of a :class:`RateLoop`.

    Percentiles are over the last ``window`` ticks (``samples`` of them); ``lateness_max_us`` and
    ``work_max_us`` are since the start. Work time is from a tick's release to the next call of
    ``wait_next`` (the cycle's own computation).
    """

    rate_hz: float
    ticks: int
    overruns: int
    skipped: int
    overrun_streak: int
    max_overrun_streak: int
    samples: int
    lateness_p50_us: float
    lateness_p99_us: float
    lateness_max_window_us: float
    lateness_max_us: float
    work_p50_us: float
    work_p99_us: float
    work_max_us: float

    def as_dict(self) -> dict[str, float | int]:
        """Plain dict for the status stream and JSON logs."""
        return asdict(self)

    def summary_line(self) -> str:
        """One log line, e.g. ``200 Hz: 4000 ticks, 0 overruns, 0 skipped, lateness p50 12 us ...``."""
        return (f"{self.rate_hz:g} Hz: {self.ticks} ticks, {self.overruns} overruns, {self.skipped} skipped, "
                f"lateness p50 {self.lateness_p50_us:.0f} us p99 {self.lateness_p99_us:.0f} us "
                f"max {self.lateness_max_us:.0f} us, work p99 {self.work_p99_us:.0f} us "
                f"max {self.work_max_us:.0f} us")


class RateLoop:
    """Release ticks at a fixed rate on an absolute schedule.

    >>> loop = RateLoop(200.0)
    >>> for tick in loop:          # or: tick = loop.wait_next()
    ...     controller.step(tick.dt_s)
    ...     if done: break

    Parameters: ``rate_hz`` [Hz] (> 0); ``clock`` a monotonic clock in seconds; ``sleep`` a function
    sleeping for a duration in seconds; ``busy_wait_s`` [s] the final part of each wait spent spinning on
    the clock instead of sleeping (``0`` disables the spin); ``window`` the number of recent ticks kept for
    the percentiles.
    """

    def __init__(self, rate_hz: float, clock: Callable[[], float] = time.monotonic,
                 sleep: Callable[[float], object] = time.sleep, busy_wait_s: float = 0.0002,
                 window: int = 10_000) -> None:
        if not (math.isfinite(rate_hz) and rate_hz > 0.0):
            raise ValueError(f"rate_hz must be a finite number > 0, got {rate_hz!r}")
        if not (math.isfinite(busy_wait_s) and busy_wait_s >= 0.0):
            raise ValueError(f"busy_wait_s must be a finite number >= 0, got {busy_wait_s!r}")
        if window < 1:
            raise ValueError(f"window must be >= 1, got {window!r}")
        self.rate_hz = float(rate_hz)
        self.period_s = 1.0 / self.rate_hz
        self.busy_wait_s = float(busy_wait_s)
        self._clock = clock
        self._sleep = sleep
        self._window = int(window)
        self._lateness = np.zeros(self._window)
        self._work = np.zeros(self._window)
        self.reset()

    # -- schedule ---------------------------------------------------------------------------------------
    def reset(self) -> None:
        """Forget the schedule and all statistics; the next ``wait_next`` starts a new schedule."""
        self._t0: float | None = None
        self._k = -1                 # index of the last released tick
        self._released_at = 0.0      # clock reading when the last tick was released
        self._ticks = 0
        self._overruns = 0
        self._skipped = 0
        self._streak = 0
        self._max_streak = 0
        self._n = 0                  # samples written to the rings (saturates logic via modulo)
        self._lateness_max = 0.0
        self._work_max = 0.0

    @property
    def started(self) -> bool:
        """Whether the schedule has started (the first tick was released)."""
        return self._t0 is not None

    @property
    def overrun_streak(self) -> int:
        """Consecutive cycles that ended past their deadline (0 after an on-time cycle)."""
        return self._streak

    def start(self, t0_s: float | None = None) -> None:
        """Start the schedule at ``t0_s`` (default: now). Called by the first ``wait_next`` if needed."""
        self.reset()
        self._t0 = self._clock() if t0_s is None else float(t0_s)

    def wait_next(self) -> Tick:
        """Wait for the next tick of the schedule and release it (see the module docstring)."""
        if self._t0 is None:
            self.start()
            assert self._t0 is not None
            return self._release(0, self._t0, skipped=0, overrun=False, work_s=None)
        t0 = self._t0
        period = self.period_s
        now = self._clock()
        work_s = now - self._released_at
        k = self._k + 1
        target = t0 + k * period
        overrun = now >= target
        skipped = 0
        if now >= target + period:                    # tick k missed entirely: skip, no burst
            j = int((now - t0) / period) + 1
            while t0 + j * period <= now:             # guard against rounding in the division
                j += 1
            skipped = j - k
            k = j
            target = t0 + k * period
        if now < target:
            sleep_s = target - self.busy_wait_s - now
            if sleep_s > 0.0:
                self._sleep(sleep_s)
            clock = self._clock
            now = clock()
            while now < target:                       # busy-wait tail
                now = clock()
            if now >= target + period:                # overslept past the next tick (loaded machine):
                j = int((now - t0) / period)          # release the latest due tick instead, so that
                while t0 + (j + 1) * period <= now:   # lateness < T and dt_s matches the elapsed time
                    j += 1
                while t0 + j * period > now:
                    j -= 1
                skipped += j - k
                k = j
                target = t0 + k * period
        return self._release(k, target, skipped=skipped, overrun=overrun, work_s=work_s, now=now)

    def __iter__(self) -> Iterator[Tick]:
        while True:
            yield self.wait_next()

    def _release(self, k: int, target: float, *, skipped: int, overrun: bool, work_s: float | None,
                 now: float | None = None) -> Tick:
        if now is None:
            now = target
        dt = 0.0 if self._k < 0 else (k - self._k) * self.period_s
        self._k = k
        self._released_at = now
        lateness = now - target
        i = self._n % self._window
        self._lateness[i] = lateness
        self._work[i] = work_s if work_s is not None else 0.0
        self._n += 1
        if lateness > self._lateness_max:
            self._lateness_max = lateness
        if work_s is not None and work_s > self._work_max:
            self._work_max = work_s
        self._ticks += 1
        self._skipped += skipped
        if overrun:
            self._overruns += 1
            self._streak += 1
            if self._streak > self._max_streak:
                self._max_streak = self._streak
        else:
            self._streak = 0
        return Tick(k, target, now, lateness, dt, skipped, overrun)

    # -- statistics -------------------------------------------------------------------------------------
    def stats(self) -> LoopStats:
        """Counters and percentiles (computed now, from the last ``window`` ticks)."""
        n = min(self._n, self._window)
        if n:
            lat = self._lateness[:n] * 1e6
            work = self._work[:n] * 1e6
            p50, p99 = (float(v) for v in np.percentile(lat, (50.0, 99.0)))
            w50, w99 = (float(v) for v in np.percentile(work, (50.0, 99.0)))
            lat_max_w = float(lat.max())
        else:
            p50 = p99 = w50 = w99 = lat_max_w = 0.0
        return LoopStats(
            rate_hz=self.rate_hz, ticks=self._ticks, overruns=self._overruns, skipped=self._skipped,
            overrun_streak=self._streak, max_overrun_streak=self._max_streak, samples=n,
            lateness_p50_us=p50, lateness_p99_us=p99, lateness_max_window_us=lat_max_w,
            lateness_max_us=self._lateness_max * 1e6,
            work_p50_us=w50, work_p99_us=w99, work_max_us=self._work_max * 1e6)
