"""Logging of the console script: level from ``-v`` / ``-q``, syslog priorities when stderr is the journal.

Under systemd, a service's stderr is a stream to journald and ``$JOURNAL_STREAM`` holds that stream's
``DEVICE:INODE`` (``systemd.exec(5)``). When stderr is that stream, every line starts with its syslog
priority ``<N>`` (``sd-daemon(3)``: ``<2>`` critical, ``<3>`` error, ``<4>`` warning, ``<6>`` info,
``<7>`` debug), so ``journalctl -p warning -u iiwa-comanip`` shows every warning and fault; the time
stamp is left to the journal. Every line of a multi-line record (a traceback) carries the priority.
Elsewhere (a terminal, a pipe, a file) lines are ``time LEVEL logger: message``.
"""

from __future__ import annotations

import logging
import os
import sys
from collections.abc import Mapping
from typing import TextIO

__all__ = ["JournalFormatter", "configure_logging", "level_for", "stderr_is_journal", "syslog_priority"]

CONSOLE_FORMAT = "%(asctime)s %(levelname)s %(name)s: %(message)s"
JOURNAL_FORMAT = "%(name)s: %(message)s"


def syslog_priority(levelno: int) -> int:
    """Python log level -> syslog priority (2 critical, 3 error, 4 warning, 5 notice, 6 info, 7 debug)."""
    if levelno >= logging.CRITICAL:
        return 2
    if levelno >= logging.ERROR:
        return 3
    if levelno >= logging.WARNING:
        return 4
    if levelno >= logging.INFO:
        return 6
    return 7


def stderr_is_journal(stream: TextIO | None = None, env: Mapping[str, str] | None = None) -> bool:
    """Whether ``stream`` (default stderr) is the journal stream named by ``$JOURNAL_STREAM``."""
    env = os.environ if env is None else env
    value = env.get("JOURNAL_STREAM", "")
    dev_text, sep, ino_text = value.partition(":")
    if not sep:
        return False
    stream = sys.stderr if stream is None else stream
    try:
        st = os.fstat(stream.fileno())
        return st.st_dev == int(dev_text) and st.st_ino == int(ino_text)
    except (OSError, ValueError, AttributeError):
        return False


class JournalFormatter(logging.Formatter):
    """Prefixes every line of a record with ``<N>``, its syslog priority."""

    def format(self, record: logging.LogRecord) -> str:
        prefix = f"<{syslog_priority(record.levelno)}>"
        return "\n".join(prefix + line for line in super().format(record).split("\n"))


def level_for(verbose: int = 0, quiet: int = 0) -> int:
    """INFO by default; each ``-v`` one step more (DEBUG), each ``-q`` one step less (WARNING, ERROR)."""
    steps = (logging.DEBUG, logging.INFO, logging.WARNING, logging.ERROR, logging.CRITICAL)
    i = 1 - int(verbose) + int(quiet)
    return steps[max(0, min(len(steps) - 1, i))]


def configure_logging(verbose: int = 0, quiet: int = 0, *, stream: TextIO | None = None,
                      env: Mapping[str, str] | None = None) -> logging.Handler:
    """One stream handler on the root logger (replacing earlier ones) at :func:`level_for`; returns it.

    canopen's NMT chatter is kept at WARNING unless ``-vv``.
    """
    stream = sys.stderr if stream is None else stream
    handler = logging.StreamHandler(stream)
    if stderr_is_journal(stream, env):
        handler.setFormatter(JournalFormatter(JOURNAL_FORMAT))
    else:
        handler.setFormatter(logging.Formatter(CONSOLE_FORMAT))
    root = logging.getLogger()
    for h in list(root.handlers):
        root.removeHandler(h)
    root.addHandler(handler)
    root.setLevel(level_for(verbose, quiet))
    logging.getLogger("canopen").setLevel(logging.DEBUG if verbose >= 2 else logging.WARNING)
    return handler
