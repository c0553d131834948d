"""Shared by every test directory.

The daemons the tests start take their CAN channel's instance lock (``runtime.instance``) under
``$RUNTIME_DIRECTORY``: each test session gets a directory of its own, so test runs side by side (other
worktrees, CI jobs on one machine) never refuse each other's mock daemons, while two daemons of one
test still do. Subprocesses inherit it.
"""

from __future__ import annotations

import os
import shutil
import tempfile

import pytest

_RUNTIME_DIR: list[str] = []


def pytest_configure(config: pytest.Config) -> None:
    d = tempfile.mkdtemp(prefix="iiwa-comanip-test-run-")
    _RUNTIME_DIR.append(d)
    os.environ["RUNTIME_DIRECTORY"] = d


def pytest_unconfigure(config: pytest.Config) -> None:
    for d in _RUNTIME_DIR:
        shutil.rmtree(d, ignore_errors=True)
