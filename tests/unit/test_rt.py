"""setup_realtime with monkeypatched OS calls: refused steps degrade to one warning each and a report."""

from __future__ import annotations

import ctypes
import errno
import gc
import logging
import os
import sys

import pytest

from iiwa_comanip.runtime import rt


class FakeLibc:
    def __init__(self, mlock_errno: int = 0, prctl_errno: int = 0) -> None:
        self.mlock_errno = mlock_errno
        self.prctl_errno = prctl_errno
        self.calls: list[tuple] = []

    def mlockall(self, flags: ctypes.c_int) -> int:
        self.calls.append(("mlockall", flags.value))
        if self.mlock_errno:
            ctypes.set_errno(self.mlock_errno)
            return -1
        return 0

    def prctl(self, option: ctypes.c_int, arg: ctypes.c_ulong, *rest: ctypes.c_ulong) -> int:
        self.calls.append(("prctl", option.value, arg.value))
        if self.prctl_errno:
            ctypes.set_errno(self.prctl_errno)
            return -1
        return 0


@pytest.fixture
def os_calls(monkeypatch: pytest.MonkeyPatch) -> dict[str, list]:
    calls: dict[str, list] = {"sched": [], "affinity": []}
    monkeypatch.setattr(os, "sched_setscheduler",
                        lambda pid, policy, param: calls["sched"].append((pid, policy, param.sched_priority)))
    monkeypatch.setattr(os, "sched_setaffinity", lambda pid, cpus: calls["affinity"].append((pid, list(cpus))))
    yield calls
    rt.restore_gc()


def test_everything_permitted_applies_every_step(monkeypatch: pytest.MonkeyPatch, os_calls: dict,
                                                 caplog: pytest.LogCaptureFixture) -> None:
    libc = FakeLibc()
    monkeypatch.setattr(rt, "_libc", lambda: libc)
    with caplog.at_level(logging.WARNING, logger="iiwa_comanip.runtime.rt"):
        report = rt.setup_realtime(priority=70, cpus=[1, 1], lock_memory=True, timer_slack_ns=1)
    assert report.fully_applied
    assert report.applied == ("sched_fifo", "affinity", "mlockall", "timer_slack", "gc_freeze")
    assert os_calls["sched"] == [(0, os.SCHED_FIFO, 70)]
    assert os_calls["affinity"] == [(0, [1])]
    assert ("mlockall", rt.MCL_CURRENT | rt.MCL_FUTURE) in libc.calls
    assert ("prctl", rt.PR_SET_TIMERSLACK, 1) in libc.calls
    assert not gc.isenabled() and gc.get_freeze_count() > 0
    assert caplog.records == []


def test_refused_steps_degrade_to_one_warning_each(monkeypatch: pytest.MonkeyPatch, os_calls: dict,
                                                   caplog: pytest.LogCaptureFixture) -> None:
    def refuse(pid: int, policy: int, param: os.sched_param) -> None:
        raise PermissionError(errno.EPERM, "Operation not permitted")

    def bad_cpu(pid: int, cpus: list[int]) -> None:
        raise OSError(errno.EINVAL, "Invalid argument")

    monkeypatch.setattr(os, "sched_setscheduler", refuse)
    monkeypatch.setattr(os, "sched_setaffinity", bad_cpu)
    monkeypatch.setattr(rt, "_libc", lambda: FakeLibc(mlock_errno=errno.ENOMEM, prctl_errno=errno.EINVAL))
    with caplog.at_level(logging.WARNING, logger="iiwa_comanip.runtime.rt"):
        report = rt.setup_realtime(priority=80, cpus=[7])
    assert report.degraded == ("sched_fifo", "affinity", "mlockall", "timer_slack")
    assert report.applied == ("gc_freeze",)
    details = {s.name: s.detail for s in report.steps}
    assert f"errno {errno.EPERM}" in details["sched_fifo"]
    assert f"errno {errno.ENOMEM}" in details["mlockall"]
    warnings = [r.getMessage() for r in caplog.records if r.levelno == logging.WARNING]
    assert len(warnings) == 4
    assert "sched_fifo" in warnings[0] and "LimitRTPRIO" in warnings[0]
    assert "mlockall" in warnings[2] and "LimitMEMLOCK" in warnings[2]
    assert "sched_fifo=NO" in report.summary_line()
    assert report.as_dict()["steps"]["mlockall"]["applied"] is False


def test_disabled_steps_are_not_attempted(monkeypatch: pytest.MonkeyPatch, os_calls: dict) -> None:
    libc = FakeLibc()
    monkeypatch.setattr(rt, "_libc", lambda: libc)
    report = rt.setup_realtime(priority=0, cpus=None, lock_memory=False, timer_slack_ns=0, freeze_gc=False)
    assert report.steps == ()
    assert os_calls == {"sched": [], "affinity": []} and libc.calls == []
    assert gc.isenabled()


def test_missing_libc_degrades(monkeypatch: pytest.MonkeyPatch, os_calls: dict) -> None:
    monkeypatch.setattr(rt, "_libc", lambda: None)
    report = rt.setup_realtime(priority=0, freeze_gc=False)
    assert report.degraded == ("mlockall", "timer_slack")


def test_bad_arguments_raise() -> None:
    with pytest.raises(ValueError, match="0..99"):
        rt.setup_realtime(priority=120)


@pytest.mark.skipif(not sys.platform.startswith("linux"), reason="prctl is Linux-only")
def test_real_timer_slack_is_set_on_this_thread() -> None:
    """The real prctl call (harmless: it only changes this thread's timer slack), read back."""
    libc = rt._libc()
    assert libc is not None
    before = libc.prctl(rt.PR_GET_TIMERSLACK, 0, 0, 0, 0)
    try:
        rt._set_timer_slack(1234)
        assert libc.prctl(rt.PR_GET_TIMERSLACK, 0, 0, 0, 0) == 1234
    finally:
        rt._set_timer_slack(before if before > 0 else 50_000)


def test_collect_garbage_finds_cycles_and_refreezes() -> None:
    gc.disable()
    try:
        a: list = []
        a.append(a)
        del a
        assert rt.collect_garbage() >= 1
        assert gc.get_freeze_count() > 0
    finally:
        rt.restore_gc()


def test_demote_current_thread_is_a_noop_for_normal_threads(monkeypatch: pytest.MonkeyPatch) -> None:
    changed: list = []
    monkeypatch.setattr(os, "sched_setscheduler", lambda *a: changed.append(a))
    monkeypatch.setattr(os, "sched_getscheduler", lambda pid: os.SCHED_OTHER)
    assert rt.demote_current_thread() is False and changed == []
    monkeypatch.setattr(os, "sched_getscheduler", lambda pid: os.SCHED_FIFO)
    assert rt.demote_current_thread() is True and changed[0][1] == os.SCHED_OTHER
