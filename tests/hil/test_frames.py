"""The harness itself: two processes exchange frames over vcan0."""

from __future__ import annotations

import can

from _hil import scaled


def test_two_processes_exchange_frames_over_vcan0(spawn, can_bus):
    n = 200
    peer = spawn("echo", "echo", str(n))
    assert peer.json(scaled(30.0))["ready"]
    replies = []
    for k in range(n):
        can_bus.send(can.Message(arbitration_id=0x123, data=bytes([k & 0xFF, k >> 8, 0xAA]), is_extended_id=False))
        msg = can_bus.recv(timeout=scaled(2.0))
        while msg is not None and msg.arbitration_id != 0x321:
            msg = can_bus.recv(timeout=scaled(2.0))
        assert msg is not None, f"no answer to frame {k}"
        replies.append(bytes(msg.data))
    assert replies == [bytes([0xAA, k >> 8, k & 0xFF]) for k in range(n)]
    assert peer.proc.wait(timeout=scaled(5.0)) == 0
