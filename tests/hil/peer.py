"""The other process of a HIL test, over SocketCAN ``vcan0``.

    python tests/hil/peer.py echo COUNT          answer COUNT frames 0x123 with 0x321 (data reversed)
    python tests/hil/peer.py drives CONFIG_JSON  four MockDrives; line commands on stdin (below)
    python tests/hil/peer.py master CONFIG_JSON WHEELS_JSON
                                                 WheelDrives: start, then send WHEELS every cycle
                                                 and print one JSON feedback line per 10 cycles

``drives`` commands (one JSON line answers each): ``status`` -> {"states", "vel_rad_s",
"events"}; ``fault NODE CODE`` -> {"ok": true}; ``quit``. Every mode prints ``ready`` (as JSON
``{"ready": true, ...}``) when it is on the bus. ``CONFIG_JSON`` is a ``DriveConfig`` mapping.
"""

from __future__ import annotations

import json
import sys
import time


def _bus():
    import can
    return can.Bus(interface="socketcan", channel="vcan0")


def _say(obj: dict) -> None:
    print(json.dumps(obj), flush=True)


def echo(count: int) -> int:
    import can
    bus = _bus()
    _say({"ready": True})
    n = 0
    try:
        while n < count:
            msg = bus.recv(timeout=60.0)
            if msg is None:
                return 3
            if msg.arbitration_id == 0x123:
                bus.send(can.Message(arbitration_id=0x321, data=bytes(reversed(msg.data)), is_extended_id=False))
                n += 1
    finally:
        bus.shutdown()
    return 0


def drives(config_json: str) -> int:
    from iiwa_comanip.hw.drives import DriveConfig
    from iiwa_comanip.hw.mock_drives import MockDrives

    cfg = DriveConfig.from_mapping(json.loads(config_json), "hil")
    bus = _bus()
    tick = 2.0 / cfg.cycle_hz / 5           # a few ticks per cycle whatever the time scale
    mock = MockDrives(bus, cfg, tick_s=tick).start()
    _say({"ready": True, "nodes": list(cfg.node_ids)})
    try:
        for line in sys.stdin:
            words = line.split()
            if not words:
                continue
            if words[0] == "status":
                _say({"t": time.monotonic(),
                      "states": [mock.state(n).label for n in cfg.node_ids],
                      "vel_rad_s": [mock.velocity_rad_s(n) for n in cfg.node_ids],
                      "events": {str(n): mock.events(n) for n in cfg.node_ids}})
            elif words[0] == "fault":
                mock.inject_fault(int(words[1]), int(words[2], 0))
                _say({"ok": True})
            elif words[0] == "quit":
                break
            else:
                _say({"error": f"unknown command {words[0]!r}"})
    finally:
        mock.stop()
        bus.shutdown()
    return 0


def master(config_json: str, wheels_json: str) -> int:
    from iiwa_comanip.hw.drives import DriveConfig, WheelDrives

    cfg = DriveConfig.from_mapping(json.loads(config_json), "hil")
    wheels = tuple(float(w) for w in json.loads(wheels_json))
    bus = _bus()
    drv = WheelDrives(bus, cfg)
    drv.start()
    _say({"ready": True})
    period = 1.0 / cfg.cycle_hz
    next_t = time.monotonic()
    k = 0
    while True:                              # until killed
        fb = drv.read()
        drv.send(wheels)
        if k % 10 == 0:
            _say({"t": fb.t_s, "wheel_rad_s": list(fb.wheel_rad_s), "states": [s.label for s in fb.states],
                  "faults": [f"{f.node_id}:{f.code}" for f in fb.faults]})
        k += 1
        next_t += period
        time.sleep(max(0.0, next_t - time.monotonic()))


if __name__ == "__main__":
    mode = sys.argv[1]
    if mode == "echo":
        sys.exit(echo(int(sys.argv[2])))
    if mode == "drives":
        sys.exit(drives(sys.argv[2]))
    if mode == "master":
        sys.exit(master(sys.argv[2], sys.argv[3]))
    sys.exit(f"peer.py: unknown mode {mode!r}")
