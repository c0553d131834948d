"""One daemon per CAN channel: an advisory lock file that names its owner's pid.

Two daemons on one bus would both send the drives' target velocities. :class:`InstanceLock` takes
an exclusive ``flock(2)`` on ``<runtime dir>/<interface>-<channel>.lock`` without waiting and writes
the owner's pid into it; a second instance is refused with an
:class:`~iiwa_comanip.errors.InstanceLockError` naming that pid. The kernel drops the lock when the
owner exits, however it exits (a SIGKILL or a crash leaves no stale lock); the file itself stays
(unlinking a locked file lets a third process lock a new inode while a second still holds the old
one), emptied on release.

The runtime directory, in order: ``$RUNTIME_DIRECTORY`` (systemd's ``RuntimeDirectory=iiwa-comanip``,
``/run/iiwa-comanip``; the test suite points it at a temporary directory), ``/run/iiwa-comanip`` if it
exists and is writable, ``$XDG_RUNTIME_DIR/iiwa-comanip``, else ``<tmp>/iiwa-comanip-<uid>``.
``--hw mock`` locks its virtual channel (``virtual-<can.channel>``), so two mock daemons on one
config are refused like two real ones, and a mock daemon never blocks the real one.
"""

from __future__ import annotations

import fcntl
import os
import re
import tempfile
from collections.abc import Mapping
from pathlib import Path
from types import TracebackType

from iiwa_comanip.errors import InstanceLockError

__all__ = ["InstanceLock", "lock_path", "runtime_dir"]

RUNTIME_DIR_ENV = "RUNTIME_DIRECTORY"
SYSTEM_RUNTIME_DIR = Path("/run/iiwa-comanip")


def runtime_dir(env: Mapping[str, str] | None = None) -> Path:
    """Where the lock files live (see the module docstring for the order)."""
    env = os.environ if env is None else env
    given = env.get(RUNTIME_DIR_ENV, "").split(":")[0]
    if given:
        return Path(given)
    if SYSTEM_RUNTIME_DIR.is_dir() and os.access(SYSTEM_RUNTIME_DIR, os.W_OK | os.X_OK):
        return SYSTEM_RUNTIME_DIR
    xdg = env.get("XDG_RUNTIME_DIR", "")
    if xdg and Path(xdg).is_dir():
        return Path(xdg) / "iiwa-comanip"
    return Path(tempfile.gettempdir()) / f"iiwa-comanip-{os.getuid()}"


def lock_path(interface: str, channel: str, directory: Path | None = None) -> Path:
    """``<directory>/<interface>-<channel>.lock`` (characters other than ``[A-Za-z0-9_.-]`` become ``_``)."""
    name = re.sub(r"[^A-Za-z0-9_.-]", "_", f"{interface}-{channel}")
    return (directory if directory is not None else runtime_dir()) / f"{name}.lock"


class InstanceLock:
    """The lock of CAN ``interface:channel``; :meth:`acquire` or ``with InstanceLock(...):``."""

    def __init__(self, interface: str, channel: str, directory: Path | None = None) -> None:
        self.channel = f"{interface}:{channel}"
        self.path = lock_path(interface, channel, directory)
        self._fd: int | None = None

    @property
    def held(self) -> bool:
        return self._fd is not None

    def acquire(self) -> InstanceLock:
        """Take the lock at once or raise :class:`InstanceLockError` (the other pid, or why not)."""
        if self._fd is not None:
            return self
        try:
            self.path.parent.mkdir(mode=0o755, parents=True, exist_ok=True)
            fd = os.open(self.path, os.O_RDWR | os.O_CREAT | os.O_CLOEXEC, 0o644)
        except OSError as exc:
            raise InstanceLockError(self.channel, None, str(self.path), exc.strerror or str(exc)) from None
        try:
            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            pid = _read_pid(fd)
            os.close(fd)
            raise InstanceLockError(self.channel, pid, str(self.path)) from None
        except OSError as exc:
            os.close(fd)
            raise InstanceLockError(self.channel, None, str(self.path), exc.strerror or str(exc)) from None
        os.ftruncate(fd, 0)
        os.pwrite(fd, f"{os.getpid()}\n".encode(), 0)
        self._fd = fd
        return self

    def release(self) -> None:
        """Empty the file and drop the lock; safe to call twice."""
        fd, self._fd = self._fd, None
        if fd is None:
            return
        try:
            os.ftruncate(fd, 0)
        except OSError:
            pass
        os.close(fd)                      # closing the last descriptor drops the flock

    def __enter__(self) -> InstanceLock:
        return self.acquire()

    def __exit__(self, exc_type: type[BaseException] | None, exc: BaseException | None,
                 tb: TracebackType | None) -> None:
        self.release()


def _read_pid(fd: int) -> int | None:
    try:
        text = os.pread(fd, 32, 0).decode("ascii", "replace").strip()
    except OSError:
        return None
    return int(text) if text.isdigit() else None
