"""Hardware-in-the-loop tests (test_frames.py first: it proves the harness): separate processes talking
over SocketCAN ``vcan0``.

They need a ``vcan0`` interface: run them with ``tools/vcan-run .venv/bin/python -m pytest tests/hil``
(it boots a small VM where the kernel has no CAN), or on a machine with native vcan (see the README).
Without ``vcan0`` every test here is skipped.

``IIWA_HIL_TIME_SCALE`` (set by ``tools/vcan-run``: 20 under qemu software emulation, else 1)
stretches every duration: timeouts are multiplied by it, the CAN cycle rate divided by it.
"""

from __future__ import annotations

import socket
import sys
from pathlib import Path

import pytest

from _hil import HERE, Peer


def _vcan0_usable() -> str | None:
    """None if vcan0 can be used, else why not."""
    if not Path("/sys/class/net/vcan0").exists():
        return "no vcan0 interface (run the HIL tests with tools/vcan-run, see README)"
    if not hasattr(socket, "AF_CAN"):
        return "no AF_CAN in this Python"
    try:
        s = socket.socket(socket.AF_CAN, socket.SOCK_RAW, socket.CAN_RAW)
        s.bind(("vcan0",))
        s.close()
    except OSError as exc:
        return f"vcan0 not usable: {exc}"
    return None


_SKIP = _vcan0_usable()


def pytest_collection_modifyitems(config: pytest.Config, items: list[pytest.Item]) -> None:
    for item in items:
        if HERE in Path(str(item.fspath)).resolve().parents:
            item.add_marker(pytest.mark.hil)
            if _SKIP:
                item.add_marker(pytest.mark.skip(reason=_SKIP))


@pytest.fixture
def spawn(tmp_path: Path):
    """``spawn(name, *args)`` starts ``python tests/hil/peer.py *args``; all are ended after the test."""
    peers: list[Peer] = []

    def _spawn(name: str, *args: str, argv: list[str] | None = None) -> Peer:
        cmd = argv if argv is not None else [sys.executable, str(HERE / "peer.py"), *args]
        p = Peer(cmd, tmp_path / f"{name}.stderr.log")
        peers.append(p)
        return p

    yield _spawn
    for p in peers:
        p.close()


@pytest.fixture
def can_bus():
    import can
    bus = can.Bus(interface="socketcan", channel="vcan0")
    yield bus
    bus.shutdown()


