"""Real-time setup of the control thread: SCHED_FIFO, CPU affinity, ``mlockall``, timer slack, frozen GC.

Each step is attempted on its own; a step the OS does not permit (no ``CAP_SYS_NICE`` / ``LimitRTPRIO``,
a ``RLIMIT_MEMLOCK`` too small, a CPU that is not available, a platform without ``prctl``) logs **one**
warning with the OS error and the loop runs without it. :class:`RtReport` says what was applied and what
degraded.

Scope (Linux): ``sched_setscheduler(0, ...)``, ``sched_setaffinity(0, ...)`` and ``PR_SET_TIMERSLACK``
act on the *calling thread*, and threads created afterwards inherit them. Call :func:`setup_realtime` from
the loop thread; helper threads (recorder writer, arm-link receiver, ...) call
:func:`demote_current_thread` when they start so they do not compete with the loop at real-time priority.
``mlockall`` acts on the whole process (every thread stack is locked too: with ``MCL_FUTURE`` each new
thread's stack is faulted in and locked, so keep the number of threads small).

Garbage collection: ``gc.collect(); gc.freeze(); gc.disable()`` moves every object alive at start-up to
the permanent generation and turns the cyclic collector off, so no collection pause can happen inside the
loop. Reference counting still frees acyclic garbage at once; the hot path must not create reference
cycles. :func:`collect_garbage` runs a collection explicitly at a safe time (e.g. while IDLE).
"""

from __future__ import annotations

import ctypes
import ctypes.util
import gc
import logging
import os
import platform
from dataclasses import dataclass, field
from collections.abc import Iterable

__all__ = ["RtReport", "RtStep", "collect_garbage", "demote_current_thread", "restore_gc", "setup_realtime"]

log = logging.getLogger(__name__)

#: mlockall flags on Linux for every architecture except alpha, powerpc and sparc (x86_64, aarch64, arm, riscv).
MCL_CURRENT = 1
MCL_FUTURE = 2
#: prctl option that sets the calling thread's timer slack [ns] (linux/prctl.h).
PR_SET_TIMERSLACK = 29
PR_GET_TIMERSLACK = 30


@dataclass(frozen=True, slots=True)
class RtStep:
    """One setup step: ``name``, whether it was ``applied``, and ``detail`` (the value set or the OS error)."""

    name: str
    applied: bool
    detail: str


@dataclass(frozen=True)
class RtReport:
    """What :func:`setup_realtime` applied and what degraded to a warning."""

    steps: tuple[RtStep, ...] = field(default_factory=tuple)
    kernel: str = ""
    preempt_rt: bool = False

    @property
    def applied(self) -> tuple[str, ...]:
        return tuple(s.name for s in self.steps if s.applied)

    @property
    def degraded(self) -> tuple[str, ...]:
        return tuple(s.name for s in self.steps if not s.applied)

    @property
    def fully_applied(self) -> bool:
        return all(s.applied for s in self.steps)

    def as_dict(self) -> dict[str, object]:
        return {"kernel": self.kernel, "preempt_rt": self.preempt_rt,
                "steps": {s.name: {"applied": s.applied, "detail": s.detail} for s in self.steps}}

    def summary_line(self) -> str:
        parts = [f"{s.name}={'ok' if s.applied else 'NO'}" for s in self.steps]
        return "real-time setup: " + ", ".join(parts) + (" (PREEMPT_RT kernel)" if self.preempt_rt else "")


def _libc() -> ctypes.CDLL | None:
    name = ctypes.util.find_library("c") or "libc.so.6"
    try:
        return ctypes.CDLL(name, use_errno=True)
    except OSError:
        return None


def _os_error_text(exc: OSError) -> str:
    code = exc.errno
    name = os.strerror(code) if code else str(exc)
    return f"{type(exc).__name__} errno {code} ({name})" if code else f"{type(exc).__name__}: {exc}"


def _errno_error(what: str) -> OSError:
    err = ctypes.get_errno()
    return OSError(err, f"{what}: {os.strerror(err)}")


def _mlockall(flags: int) -> None:
    libc = _libc()
    if libc is None or not hasattr(libc, "mlockall"):
        raise OSError(0, "libc with mlockall not found")
    if libc.mlockall(ctypes.c_int(flags)) != 0:
        raise _errno_error("mlockall")


def _set_timer_slack(ns: int) -> None:
    libc = _libc()
    if libc is None or not hasattr(libc, "prctl"):
        raise OSError(0, "libc with prctl not found")
    if libc.prctl(ctypes.c_int(PR_SET_TIMERSLACK), ctypes.c_ulong(ns), ctypes.c_ulong(0), ctypes.c_ulong(0),
                  ctypes.c_ulong(0)) != 0:
        raise _errno_error("prctl(PR_SET_TIMERSLACK)")


def setup_realtime(priority: int = 80, cpus: Iterable[int] | None = None, lock_memory: bool = True,
                   timer_slack_ns: int = 1, freeze_gc: bool = True) -> RtReport:
    """Make the calling thread as real-time as the OS permits; never raises for a refused step.

    ``priority`` is the SCHED_FIFO priority (1..99; ``0`` skips the scheduler step); ``cpus`` the CPU ids
    to pin the thread to (``None`` or empty: no pinning); ``lock_memory`` calls
    ``mlockall(MCL_CURRENT | MCL_FUTURE)``; ``timer_slack_ns`` [ns] sets the timer slack (the kernel's
    default is 50 us, ``1`` is the smallest; ``0`` skips the step); ``freeze_gc`` collects, freezes and
    disables the cyclic garbage collector.
    """
    if not 0 <= int(priority) <= 99:
        raise ValueError(f"priority must be in 0..99 (0 = leave the scheduler alone), got {priority!r}")
    if timer_slack_ns < 0:
        raise ValueError(f"timer_slack_ns must be >= 0, got {timer_slack_ns!r}")
    steps: list[RtStep] = []

    def attempt(name: str, action, detail_ok: str, hint: str) -> None:  # noqa: ANN001 - local helper
        try:
            action()
        except (OSError, AttributeError, ValueError) as exc:
            text = _os_error_text(exc) if isinstance(exc, OSError) else f"{type(exc).__name__}: {exc}"
            log.warning("real-time step %s not applied: %s; %s. Continuing without it.", name, text, hint)
            steps.append(RtStep(name, False, text))
        else:
            log.info("real-time step %s applied: %s", name, detail_ok)
            steps.append(RtStep(name, True, detail_ok))

    if priority:
        attempt("sched_fifo",
                lambda: os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(int(priority))),
                f"SCHED_FIFO priority {int(priority)}",
                "needs CAP_SYS_NICE or LimitRTPRIO>=priority (systemd) / rtprio in limits.conf")
    cpu_set = sorted({int(c) for c in cpus}) if cpus else []
    if cpu_set:
        attempt("affinity", lambda: os.sched_setaffinity(0, cpu_set), f"CPUs {cpu_set}",
                "the CPUs must exist and be allowed for this process (cgroup cpuset)")
    if lock_memory:
        attempt("mlockall", lambda: _mlockall(MCL_CURRENT | MCL_FUTURE), "MCL_CURRENT|MCL_FUTURE",
                "needs CAP_IPC_LOCK or LimitMEMLOCK=infinity (systemd) / memlock in limits.conf")
    if timer_slack_ns:
        attempt("timer_slack", lambda: _set_timer_slack(int(timer_slack_ns)), f"{int(timer_slack_ns)} ns",
                "prctl(PR_SET_TIMERSLACK) is Linux-only")
    if freeze_gc:
        def _freeze() -> None:
            gc.collect()
            gc.freeze()
            gc.disable()
        attempt("gc_freeze", _freeze, "collected, frozen and disabled", "")
    uname = platform.uname()
    kernel = f"{uname.system} {uname.release} {uname.version}"
    preempt_rt = "PREEMPT_RT" in uname.version or os.path.exists("/sys/kernel/realtime")
    report = RtReport(tuple(steps), kernel=kernel, preempt_rt=preempt_rt)
    log.info("%s", report.summary_line())
    return report


def collect_garbage(refreeze: bool = True) -> int:
    """Run a full cyclic collection now (call it outside the loop, e.g. while IDLE); returns the number of
    unreachable objects found. With ``refreeze`` the survivors are moved to the permanent generation again."""
    found = gc.collect()
    if refreeze:
        gc.freeze()
    return found


def restore_gc() -> None:
    """Undo :func:`setup_realtime`'s GC step (re-enable the collector, unfreeze), e.g. at shutdown or in tests."""
    gc.unfreeze()
    gc.enable()


def demote_current_thread() -> bool:
    """Put the calling thread back to SCHED_OTHER if it inherited a real-time policy; returns whether it
    changed anything. Helper threads call this first thing. Never raises."""
    try:
        if os.sched_getscheduler(0) in (os.SCHED_FIFO, os.SCHED_RR):
            os.sched_setscheduler(0, os.SCHED_OTHER, os.sched_param(0))
            return True
    except (OSError, AttributeError) as exc:
        log.warning("could not demote helper thread to SCHED_OTHER: %s", exc)
    return False
