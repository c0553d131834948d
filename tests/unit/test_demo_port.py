"""``demo``'s check of the UI port: busy only while another program listens there (issue #17 item 2)."""

from __future__ import annotations

import socket

from iiwa_comanip.commands.demo import port_problem


def _listener() -> socket.socket:
    s = socket.socket()
    s.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
    s.bind(("127.0.0.1", 0))
    s.listen(1)
    return s


def _port_in_time_wait() -> int:
    """A port whose only socket is in TIME_WAIT: what a UI server leaves when it closed a browser's
    connection first (as it does when the demo ends with the tablet open)."""
    srv = _listener()
    port = srv.getsockname()[1]
    cli = socket.create_connection(("127.0.0.1", port))
    conn, _ = srv.accept()
    conn.close()                 # the server side closes first: TIME_WAIT on `port`
    cli.recv(1)
    cli.close()
    srv.close()
    return port


def test_a_port_left_in_time_wait_by_an_earlier_run_is_free() -> None:
    port = _port_in_time_wait()
    plain = socket.socket()      # the probe without SO_REUSEADDR (the old one) would call it busy
    try:
        plain.bind(("127.0.0.1", port))
        in_time_wait = False
    except OSError:
        in_time_wait = True
    finally:
        plain.close()
    assert in_time_wait, "the setup did not leave the port in TIME_WAIT"
    assert port_problem("127.0.0.1", port) is None


def test_a_port_another_program_listens_on_is_busy_and_says_why() -> None:
    srv = _listener()
    try:
        port = srv.getsockname()[1]
        why = port_problem("127.0.0.1", port)
    finally:
        srv.close()
    assert why is not None and f"another program listens on port {port} of 127.0.0.1" in why
    assert f"sport = :{port}" in why


def test_free_port_any_port_and_a_host_that_is_not_here() -> None:
    srv = _listener()
    port = srv.getsockname()[1]
    srv.close()
    assert port_problem("127.0.0.1", port) is None
    assert port_problem("127.0.0.1", 0) is None
    why = port_problem("192.0.2.1", port)           # TEST-NET-1: not an address of this machine
    assert why is not None and why.startswith("cannot listen on 192.0.2.1:")
