"""The command line as a user meets it (issue #17 item 2): what ``demo`` prints and which port it takes,
``run`` on a machine without the robot's CAN bus, unknown path names, ``simulate``'s lane width.

Commands run as subprocesses; each assertion is on the stream the text belongs on (results on
stdout, errors and warnings on stderr) and shows the other stream when it fails.
"""

from __future__ import annotations

import errno
import json
import os
import socket
import subprocess
import sys
import time
import tomllib
from pathlib import Path

import httpx
import pytest

from iiwa_comanip.resources import config_dir
from iiwa_comanip.inspect_run import read_mcap
from iiwa_comanip.timescale import scaled

TOKEN = "cli-test-token-0042"


def cli(*argv: str, timeout_s: float = 180.0, cwd: Path | None = None) -> subprocess.CompletedProcess[str]:
    env = dict(os.environ, IIWA_COMANIP_UI_TOKEN=TOKEN, PYTHONUNBUFFERED="1")
    return subprocess.run([sys.executable, "-m", "iiwa_comanip", *argv], capture_output=True, text=True,
                          timeout=scaled(timeout_s), env=env, cwd=cwd)


def shown(res: subprocess.CompletedProcess[str]) -> str:
    return f"rc {res.returncode}\n--- stdout\n{res.stdout[-3000:]}\n--- stderr\n{res.stderr[-3000:]}"


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


# ------------------------------------------------------------------ demo
def _demo_in_background(port: int, run_dir: Path) -> subprocess.Popen[str]:
    env = dict(os.environ, IIWA_COMANIP_UI_TOKEN=TOKEN, PYTHONUNBUFFERED="1")
    return subprocess.Popen([sys.executable, "-m", "iiwa_comanip", "demo", "--max-time", "3", "--ui-bind",
                             f"127.0.0.1:{port}", "--run-dir", str(run_dir)],
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, env=env)


@pytest.mark.slow
def test_demo_prints_the_tablet_url_with_its_token_and_keeps_its_port_run_after_run(tmp_path: Path) -> None:
    """Run 1 serves a page on the port and closes that connection itself (TIME_WAIT on the port, as when
    the demo ends with a tablet open); run 2, right after, still gets the port."""
    port = free_port()
    proc = _demo_in_background(port, tmp_path / "run1")
    url = f"http://127.0.0.1:{port}"
    served = False
    deadline = time.monotonic() + scaled(90.0)
    while not served and time.monotonic() < deadline and proc.poll() is None:
        try:   # "Connection: close": the server closes first, so the TIME_WAIT is on its port
            served = httpx.get(url + "/tablet", headers={"Connection": "close"}, timeout=scaled(2.0)).status_code == 200
        except httpx.HTTPError:
            time.sleep(0.2)
    out, err = proc.communicate(timeout=scaled(120))
    first = subprocess.CompletedProcess(proc.args, proc.returncode, out, err)
    assert served, shown(first)
    assert first.returncode in (0, 3), shown(first)        # 3: not arrived within --max-time
    assert f"  tablet     {url}/tablet#token={TOKEN}" in first.stdout, shown(first)
    assert "the operator's screen" in first.stdout and f"  projector  {url}/projector" in first.stdout
    assert "cannot use port" not in first.stderr, shown(first)

    second = cli("demo", "--max-time", "3", "--ui-bind", f"127.0.0.1:{port}", "--run-dir", str(tmp_path / "run2"))
    assert second.returncode in (0, 3), shown(second)
    assert "cannot use port" not in second.stderr, shown(second)
    assert f"{url}/tablet#token={TOKEN}" in second.stdout, shown(second)
    assert read_mcap(tmp_path / "run2" / "run.mcap").complete, shown(second)     # #16: by default, whole run


@pytest.mark.slow
def test_demo_on_a_port_another_program_listens_on_says_why_and_where_it_went(tmp_path: Path) -> None:
    with socket.socket() as other:
        other.bind(("127.0.0.1", 0))
        other.listen(1)
        port = other.getsockname()[1]
        res = cli("demo", "--max-time", "2", "--ui-bind", f"127.0.0.1:{port}", "--run-dir", str(tmp_path / "run"))
    assert res.returncode in (0, 3), shown(res)
    assert f"cannot use port {port}: another program listens on port {port}" in res.stderr, shown(res)
    line = next((ln for ln in res.stdout.splitlines() if ln.startswith("  tablet     http://127.0.0.1:")), "")
    assert line and f":{port}/" not in line and line.endswith(f"/tablet#token={TOKEN}"), shown(res)


# ------------------------------------------------------------------ run
def _no_can_here() -> int | None:
    """The errno opening a SocketCAN socket on can0 gives here, or None if this machine has it."""
    try:
        s = socket.socket(socket.AF_CAN, socket.SOCK_RAW, socket.CAN_RAW)
    except OSError as exc:
        return exc.errno
    try:
        s.bind(("can0",))
    except OSError as exc:
        return exc.errno
    finally:
        s.close()
    return None


@pytest.mark.skipif(_no_can_here() not in (errno.EAFNOSUPPORT, errno.ENODEV),
                    reason="this machine has a can0 interface")
def test_run_without_hw_on_a_machine_without_can_says_to_use_hw_mock(tmp_path: Path) -> None:
    res = cli("run", "--no-ui", "--max-time", "2", "--run-dir", str(tmp_path / "run"), timeout_s=60)
    assert res.returncode == 1, shown(res)
    err = res.stderr.strip().splitlines()[-1]
    assert err.startswith("iiwa-comanip run: error: cannot open CAN socketcan:can0: "), shown(res)
    assert "iiwa-comanip run --hw mock" in err and "Traceback" not in res.stderr, shown(res)
    assert ("no SocketCAN" in err) if _no_can_here() == errno.EAFNOSUPPORT else ("no CAN interface can0" in err)
    explicit = cli("run", "--hw", "real", "--no-ui", "--max-time", "2", "--run-dir", str(tmp_path / "run2"),
                   timeout_s=60)
    assert explicit.returncode == 1 and "--hw mock" not in explicit.stderr, shown(explicit)   # asked for real


# ------------------------------------------------------------------ paths and lane width
def test_an_unknown_path_name_lists_the_known_ones(tmp_path: Path) -> None:
    names = sorted(tomllib.loads(f.read_text())["name"] for f in (config_dir() / "paths").glob("*.toml"))
    res = cli("simulate", "--path", "paper_rout", "--quiet", "--no-figure", "--out", str(tmp_path / "x"),
              timeout_s=60)
    assert res.returncode == 1, shown(res)
    assert "unknown path 'paper_rout'" in res.stderr and ", ".join(names) in res.stderr, shown(res)
    assert res.stdout == "", shown(res)


def test_simulate_takes_the_lane_width_from_the_config(tmp_path: Path) -> None:
    d = tomllib.loads((config_dir() / "robot.toml").read_text())["paths"]["lane_half_width_m"]
    out = tmp_path / "run"
    res = cli("simulate", "--path", "straight_demo", "--max-time", "3", "--quiet", "--no-figure",
              "--out", str(out), timeout_s=120)
    assert res.returncode == 0, shown(res)
    assert json.loads((out / "summary.json").read_text())["lane_half_width_m"] == d
    assert f"d = {d:g} m" in res.stdout, shown(res)
    assert read_mcap(out / "run.mcap").complete, shown(res)                     # #16: by default, whole run
