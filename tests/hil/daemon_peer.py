"""The daemon of the FRI HIL test: ``Daemon.run`` (what ``iiwa-comanip run --hw real`` runs) with the
operator's tablet replaced by line commands on stdin, answered by one JSON line each (the tablet's UI
server process does not start within its 20 s under qemu software emulation):

    start PATH [ROUTE]  Start co-manipulation on PATH (ROUTE forward (default) or reverse, lane half-width 0.5 m)
    reset           the tablet's Reset
    status          {"state", "faults", "fri", "last_command_result", "forces", "pose"}

    python tests/hil/daemon_peer.py CONFIG
"""

from __future__ import annotations

import json
import queue
import sys
import threading


def main(config_path: str) -> int:
    from iiwa_comanip.runtime.config import load_config
    from iiwa_comanip.runtime.daemon import Daemon, DaemonOptions
    from iiwa_comanip.runtime.hardware import RealHardware

    commands: queue.SimpleQueue[str] = queue.SimpleQueue()

    def read() -> None:
        for line in sys.stdin:
            commands.put(line.strip())

    threading.Thread(target=read, daemon=True).start()

    def on_cycle(runtime, t: float) -> None:        # the loop thread: never blocks on the queue
        while True:
            try:
                words = commands.get_nowait().split()
            except queue.Empty:
                return
            if not words:
                continue
            if words[0] == "start":
                route = words[2] if len(words) > 2 else "forward"
                runtime.apply_command("start", {"path": words[1], "route": route, "lane_half_width_m": 0.5})
            elif words[0] == "reset":
                runtime.apply_command("reset", {})
            st = runtime.status(t)
            print(json.dumps({k: st.get(k) for k in ("state", "faults", "fri", "last_command_result", "forces",
                                                          "pose")}),
                  flush=True)

    from iiwa_comanip.timescale import scaled

    # the first samples: fri-robot starts beside the daemon (each takes minutes to import under emulation)
    options = DaemonOptions(hardware=RealHardware(realtime=False), ui=False, realtime=False, on_cycle=on_cycle,
                            arm_wait_s=scaled(30.0))
    return Daemon(load_config(config_path), options).run()


if __name__ == "__main__":
    import logging

    logging.basicConfig(level=logging.INFO, format="%(asctime)s %(levelname)s %(name)s: %(message)s")
    sys.exit(main(sys.argv[1]))
