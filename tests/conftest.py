"""Shared by every test directory.

- pytest-timeout's limit per test scales with the machine-speed factor: ``$IIWA_COMANIP_TIMEOUT_SCALE``
  (:mod:`iiwa_comanip.timescale`) multiplies the ``timeout`` of pyproject.toml and any
  ``@pytest.mark.timeout(...)``, as every other machine-speed timeout here;
- hypothesis has no deadline (a test never asserts wall-clock time: its default 200 ms per example
  failed on a loaded machine);
- the ``run_cli`` fixture runs a subcommand and keeps stdout *and* stderr for the assertion message.
- the daemons the tests start take their CAN channel's instance lock (``runtime.instance``) under
  ``$RUNTIME_DIRECTORY``: each test session gets a directory of its own, so test runs side by side (other
  worktrees, CI jobs on one machine) never refuse each other's mock daemons, while two daemons of one
  test still do. Subprocesses inherit it.
"""

from __future__ import annotations

import os
import shutil
import tempfile
from collections.abc import Callable
from dataclasses import dataclass

import pytest
from hypothesis import settings

from iiwa_comanip.timescale import timeout_scale

settings.register_profile("iiwa-comanip", deadline=None)
settings.load_profile("iiwa-comanip")

_RUNTIME_DIR: list[str] = []


def pytest_configure(config: pytest.Config) -> None:
    d = tempfile.mkdtemp(prefix="iiwa-comanip-test-run-")
    _RUNTIME_DIR.append(d)
    os.environ["RUNTIME_DIRECTORY"] = d


def pytest_unconfigure(config: pytest.Config) -> None:
    for d in _RUNTIME_DIR:
        shutil.rmtree(d, ignore_errors=True)


def pytest_collection_modifyitems(config: pytest.Config, items: list[pytest.Item]) -> None:
    scale = timeout_scale()
    if scale == 1.0:
        return
    base = float(config.getini("timeout") or 0)
    for item in items:
        marker = item.get_closest_marker("timeout")
        limit = float(marker.args[0]) if marker is not None and marker.args else base
        if limit > 0:
            item.add_marker(pytest.mark.timeout(limit * scale), append=False)   # found first


@dataclass
class CliRun:
    """One ``iiwa-comanip`` command run in-process: its exit code and what it wrote. ``str()`` shows both
    streams, so ``assert run.rc == 0, run`` explains a failure with the command's own error message."""

    argv: tuple[str, ...]
    rc: int
    out: str
    err: str

    def __str__(self) -> str:
        return (f"iiwa-comanip {' '.join(self.argv)} -> exit {self.rc}\n--- stdout ---\n{self.out[-4000:]}"
                f"\n--- stderr ---\n{self.err[-4000:]}")


@pytest.fixture
def run_cli(capsys: pytest.CaptureFixture[str]) -> Callable[..., CliRun]:
    """``run_cli("simulate", "--path", ...)`` runs ``iiwa_comanip.cli.main`` and returns a :class:`CliRun`."""
    from iiwa_comanip.cli import main

    def run(*argv: str) -> CliRun:
        capsys.readouterr()                          # what came before is not this command's
        rc = main(list(argv))
        captured = capsys.readouterr()
        return CliRun(tuple(argv), rc, captured.out, captured.err)

    return run
