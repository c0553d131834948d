"""RateLoop driven by a fake clock: absolute schedule, overruns, skips without a burst, lateness stats."""

from __future__ import annotations

import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from iiwa_comanip.runtime.loop import RateLoop


class FakeClock:
    """A clock that moves only when the loop sleeps, the 'work' advances it, or it is read (``read_step_s``)."""

    def __init__(self, t0: float = 100.0, oversleep_s: float = 0.0, read_step_s: float = 0.0) -> None:
        self.t = t0
        self.oversleep_s = oversleep_s
        self.read_step_s = read_step_s
        self.sleeps: list[float] = []
        self.reads = 0

    def clock(self) -> float:
        self.reads += 1
        self.t += self.read_step_s
        return self.t

    def sleep(self, d: float) -> None:
        assert d > 0.0
        self.sleeps.append(d)
        self.t += d + self.oversleep_s

    def work(self, d: float) -> None:
        self.t += d


def make(rate_hz: float = 200.0, **kw: float) -> tuple[RateLoop, FakeClock]:
    busy = kw.pop("busy_wait_s", 0.0)
    fc = FakeClock(**kw)
    return RateLoop(rate_hz, clock=fc.clock, sleep=fc.sleep, busy_wait_s=busy), fc


def test_on_time_ticks_follow_the_absolute_schedule() -> None:
    loop, fc = make(200.0)
    first = loop.wait_next()
    assert first.index == 0 and first.dt_s == 0.0 and first.t_s == 100.0
    for k in range(1, 50):
        fc.work(0.001)
        tick = loop.wait_next()
        assert tick.index == k
        assert tick.t_s == pytest.approx(100.0 + k * 0.005, abs=1e-12)
        assert tick.dt_s == pytest.approx(0.005)
        assert tick.lateness_s == pytest.approx(0.0, abs=1e-12)
        assert not tick.overrun and tick.skipped == 0
    s = loop.stats()
    assert (s.ticks, s.overruns, s.skipped, s.overrun_streak) == (50, 0, 0, 0)
    assert s.work_max_us == pytest.approx(1000.0)


def test_oversleep_does_not_accumulate_drift() -> None:
    """Each sleep wakes 300 us late; the schedule stays absolute, so tick k is still at t0 + k T."""
    loop, fc = make(200.0, oversleep_s=0.0003)
    loop.wait_next()
    for _ in range(100):
        fc.work(0.001)
        tick = loop.wait_next()
    assert tick.index == 100
    assert tick.t_s == pytest.approx(100.0 + 100 * 0.005, abs=1e-9)
    assert tick.lateness_s == pytest.approx(0.0003, abs=1e-9)
    s = loop.stats()
    assert s.overruns == 0 and s.skipped == 0
    assert s.lateness_p50_us == pytest.approx(300.0, abs=1e-3)
    assert s.lateness_max_us == pytest.approx(300.0, abs=1e-3)


def test_busy_wait_tail_sleeps_short_then_spins_to_the_deadline() -> None:
    loop, fc = make(100.0, busy_wait_s=0.0005, read_step_s=0.00001)
    t0 = loop.wait_next().t_s
    t_call = fc.t + 0.00001                  # the clock reading inside wait_next
    tick = loop.wait_next()
    # sleep requested = time to the deadline minus the busy-wait tail; then spin until the deadline
    assert fc.sleeps[-1] == pytest.approx(t0 + 0.01 - 0.0005 - t_call, abs=1e-9)
    assert tick.now_s >= tick.t_s
    assert tick.lateness_s < 0.00002
    assert fc.reads > 40  # ~50 spin reads of 10 us each


def test_late_cycle_runs_at_once_and_counts_an_overrun() -> None:
    loop, fc = make(200.0)
    loop.wait_next()
    fc.work(0.007)                       # 7 ms of work in a 5 ms period: late for tick 1, not for tick 2
    tick = loop.wait_next()
    assert tick.index == 1 and tick.overrun and tick.skipped == 0
    assert tick.lateness_s == pytest.approx(0.002)
    assert fc.sleeps == []               # no waiting when already late
    fc.work(0.001)
    tick = loop.wait_next()              # catches up on the absolute schedule: tick 2 at t0 + 10 ms
    assert tick.index == 2 and not tick.overrun
    assert tick.now_s == pytest.approx(100.010)
    s = loop.stats()
    assert s.overruns == 1 and s.skipped == 0 and s.overrun_streak == 0 and s.max_overrun_streak == 1


def test_stall_skips_ahead_without_a_catch_up_burst() -> None:
    loop, fc = make(200.0)
    loop.wait_next()
    fc.work(0.0312)                      # a 31.2 ms stall: ticks 1..6 (t <= 30 ms) are in the past
    tick = loop.wait_next()
    assert tick.index == 7 and tick.skipped == 6 and tick.overrun
    assert tick.t_s == pytest.approx(100.035)
    assert tick.dt_s == pytest.approx(0.035)
    assert tick.lateness_s == pytest.approx(0.0, abs=1e-12)   # waited for the next future tick
    # no burst: the following ticks are released one period apart
    releases = [tick.now_s]
    for _ in range(5):
        fc.work(0.001)
        releases.append(loop.wait_next().now_s)
    gaps = [b - a for a, b in zip(releases, releases[1:])]
    assert gaps == pytest.approx([0.005] * 5)
    s = loop.stats()
    assert s.skipped == 6 and s.overruns == 1 and s.ticks == 7


def test_oversleep_past_the_next_tick_releases_the_latest_due_tick() -> None:
    loop, fc = make(200.0)
    loop.wait_next()
    fc.work(0.001)
    fc.oversleep_s = 0.0115              # the sleep to t_1 = 5 ms wakes at 16.5 ms: ticks 1 and 2 are past
    tick = loop.wait_next()
    assert tick.index == 3 and tick.skipped == 2 and not tick.overrun
    assert tick.lateness_s == pytest.approx(0.0015)
    assert tick.dt_s == pytest.approx(0.015)
    fc.oversleep_s = 0.0
    fc.work(0.001)
    assert loop.wait_next().index == 4
    s = loop.stats()
    assert (s.skipped, s.overruns) == (2, 0)


@settings(max_examples=40, deadline=None)
@given(oversleeps=st.lists(st.floats(min_value=0.0, max_value=0.03), min_size=1, max_size=40))
def test_released_ticks_are_never_a_period_late(oversleeps: list[float]) -> None:
    loop, fc = make(200.0)
    prev = loop.wait_next()
    for o in oversleeps:
        fc.oversleep_s = o
        fc.work(0.001)
        tick = loop.wait_next()
        assert 0.0 <= tick.lateness_s < loop.period_s
        assert tick.index == prev.index + 1 + tick.skipped
        prev = tick


def test_overrun_streak_counts_consecutive_overruns_and_resets() -> None:
    loop, fc = make(200.0)
    loop.wait_next()
    for expected in (1, 2, 3):
        fc.work(0.0055)
        assert loop.wait_next().overrun
        assert loop.overrun_streak == expected
    fc.work(0.0005)
    assert not loop.wait_next().overrun
    s = loop.stats()
    assert s.overrun_streak == 0 and s.max_overrun_streak == 3 and s.overruns == 3


def test_lateness_percentiles_from_the_ring_window() -> None:
    lat = iter([0.0] + [i * 1e-6 for i in range(1, 101)])   # lateness 1..100 us, injected via oversleep
    fc = FakeClock()

    def sleep(d: float) -> None:
        fc.t += d + next(lat)

    loop = RateLoop(100.0, clock=fc.clock, sleep=sleep, busy_wait_s=0.0, window=50)
    next(lat)
    loop.wait_next()
    for _ in range(100):
        fc.work(0.001)
        loop.wait_next()
    s = loop.stats()
    assert s.samples == 50                                 # only the last 50 ticks: 51..100 us
    assert s.lateness_p50_us == pytest.approx(75.5, abs=1e-3)
    assert s.lateness_max_window_us == pytest.approx(100.0, abs=1e-3)
    assert s.lateness_max_us == pytest.approx(100.0, abs=1e-3)
    assert s.lateness_p99_us == pytest.approx(99.51, abs=1e-3)


@settings(max_examples=60, deadline=None)
@given(works=st.lists(st.floats(min_value=0.0, max_value=0.05), min_size=1, max_size=60))
def test_schedule_invariants_for_any_work_pattern(works: list[float]) -> None:
    """Indices strictly increase, ticks are never released early nor two within less than a period
    unless the cycle overran, and skipped ticks plus released ticks cover the schedule."""
    loop, fc = make(200.0)
    prev = loop.wait_next()
    for w in works:
        fc.work(w)
        tick = loop.wait_next()
        assert tick.index == prev.index + 1 + tick.skipped
        assert tick.now_s >= tick.t_s
        assert tick.lateness_s < loop.period_s                 # never a whole period late: it skips
        assert tick.dt_s == pytest.approx((tick.index - prev.index) * loop.period_s)
        if not tick.overrun:
            assert tick.now_s - prev.now_s >= loop.period_s - prev.lateness_s - 1e-9
        prev = tick
    s = loop.stats()
    assert s.ticks + s.skipped == prev.index + 1


def test_invalid_arguments() -> None:
    with pytest.raises(ValueError, match="rate_hz"):
        RateLoop(0.0)
    with pytest.raises(ValueError, match="busy_wait_s"):
        RateLoop(100.0, busy_wait_s=-1.0)


def test_stats_dict_and_line() -> None:
    loop, fc = make(200.0)
    loop.wait_next()
    d = loop.stats().as_dict()
    assert d["ticks"] == 1 and d["rate_hz"] == 200.0 and "lateness_p99_us" in d
    assert "200 Hz: 1 ticks, 0 overruns, 0 skipped" in loop.stats().summary_line()


# ------------------------------------------------------------------ LoopMonitor: on wall time, off the loop thread
def test_monitor_refreshes_every_second_of_clock_time_during_a_collapse() -> None:
    """#14 problem 5: the statistics were refreshed when ``tick.index % 200 == 0``; a loop collapsed to
    ~18 Hz (50 ms of work at 200 Hz) releases ticks 0, 11, 22, ... and hit that index once in 11 s. The
    monitor refreshes on the clock: once a second, with the overruns and skipped ticks of that second."""
    from iiwa_comanip.runtime.loop import LoopMonitor

    loop, fc = make(200.0)
    loop.wait_next()
    refreshed: list[tuple[float, int, int]] = []

    def wait(timeout_s: float) -> bool:
        """The loop runs meanwhile (50 ms of work per cycle) until the monitor's deadline; True = stop."""
        end = fc.t + timeout_s
        while fc.t < end:
            fc.work(0.050)
            loop.wait_next()
        return len(refreshed) >= 5

    monitor = LoopMonitor(loop, on_stats=lambda s: refreshed.append((fc.t, s.overruns, s.skipped)),
                          clock=fc.clock, wait=wait)
    monitor.run()                              # in this thread: the fake clock drives it
    assert monitor.refreshes == len(refreshed) == 5
    times = [t for t, _, _ in refreshed]
    # due every 1 s from the start; the loop's last cycle may finish up to one cycle (55 ms) past it
    for n, t in enumerate(times, start=1):
        assert 100.0 + n <= t < 100.0 + n + 0.056, times
    # per cycle: 1 overrun and 10 skipped ticks (hand count: 50 ms of work = 10 periods, the next due tick
    # is 11 periods on); ~18 cycles a second
    for (_, o0, s0), (_, o1, s1) in zip(refreshed, refreshed[1:]):
        assert 17 <= o1 - o0 <= 20 and 170 <= s1 - s0 <= 200 and (s1 - s0) == pytest.approx(10 * (o1 - o0), abs=10)
    assert monitor.latest is not None and monitor.latest.overruns == refreshed[-1][1]


def test_monitor_thread_computes_off_the_calling_thread() -> None:
    import threading
    import time

    from iiwa_comanip.runtime.loop import LoopMonitor

    loop = RateLoop(200.0)
    loop.wait_next()
    threads: list[int] = []
    got = threading.Event()

    def on_stats(_s: object) -> None:
        threads.append(threading.get_ident())
        if len(threads) >= 2:
            got.set()

    monitor = LoopMonitor(loop, on_stats=on_stats, period_s=0.02).start()
    try:
        assert got.wait(30.0), threads
    finally:
        t0 = time.monotonic()
        monitor.stop()
    assert time.monotonic() - t0 < 30.0
    assert threading.get_ident() not in threads and len(set(threads)) == 1
    n = monitor.refreshes
    time.sleep(0.1)
    assert monitor.refreshes == n                # stopped


def test_monitor_survives_a_failing_refresh() -> None:
    from iiwa_comanip.runtime.loop import LoopMonitor

    loop, fc = make(200.0)
    calls: list[int] = []

    def on_stats(_s: object) -> None:
        calls.append(1)
        if len(calls) == 1:
            raise RuntimeError("boom")

    def wait(timeout_s: float) -> bool:
        fc.t += timeout_s
        return len(calls) >= 3

    LoopMonitor(loop, on_stats=on_stats, clock=fc.clock, wait=wait).run()
    assert len(calls) == 3
    with pytest.raises(ValueError):
        LoopMonitor(loop, period_s=0.0)
