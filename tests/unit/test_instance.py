"""One daemon per CAN channel (runtime.instance): the lock, the refusal naming the other pid, no stale lock."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import tempfile
import textwrap
from pathlib import Path

import pytest

from iiwa_comanip.errors import InstanceLockError
from iiwa_comanip.runtime.instance import InstanceLock, lock_path, runtime_dir

HOLDER = textwrap.dedent("""
    import sys, time
    from pathlib import Path
    from iiwa_comanip.runtime.instance import InstanceLock
    lock = InstanceLock("socketcan", "can0", Path(sys.argv[1])).acquire()
    print("held", flush=True)
    time.sleep(60)
""")


def test_a_second_lock_on_the_channel_is_refused_naming_the_holder(tmp_path: Path) -> None:
    first = InstanceLock("socketcan", "can0", tmp_path).acquire()
    assert first.held and first.path.read_text() == f"{os.getpid()}\n"
    with pytest.raises(InstanceLockError) as err:
        InstanceLock("socketcan", "can0", tmp_path).acquire()
    assert err.value.pid == os.getpid() and err.value.channel == "socketcan:can0"
    assert f"pid {os.getpid()}" in str(err.value) and str(first.path) in str(err.value)
    # another channel, and the mock's virtual one, are other locks
    InstanceLock("socketcan", "can1", tmp_path).acquire().release()
    InstanceLock("virtual", "can0", tmp_path).acquire().release()
    first.release()
    assert first.path.read_text() == ""          # the file stays, emptied
    with InstanceLock("socketcan", "can0", tmp_path) as again:
        assert again.held
    first.release()                                # twice: nothing happens


def test_the_lock_dies_with_its_process(tmp_path: Path) -> None:
    holder = subprocess.Popen([sys.executable, "-c", HOLDER, str(tmp_path)], stdout=subprocess.PIPE, text=True)
    try:
        assert holder.stdout is not None and holder.stdout.readline().strip() == "held"
        with pytest.raises(InstanceLockError) as err:
            InstanceLock("socketcan", "can0", tmp_path).acquire()
        assert err.value.pid == holder.pid
        holder.send_signal(signal.SIGKILL)         # no clean-up at all
        holder.wait(10)
        lock = InstanceLock("socketcan", "can0", tmp_path).acquire()
        assert lock.path.read_text() == f"{os.getpid()}\n"
        lock.release()
    finally:
        if holder.poll() is None:
            holder.kill()
            holder.wait()


def test_lock_names_and_directory(tmp_path: Path) -> None:
    assert lock_path("socketcan", "can0", tmp_path) == tmp_path / "socketcan-can0.lock"
    assert lock_path("virtual", "../../x y", tmp_path).name == "virtual-.._.._x_y.lock"
    assert runtime_dir({"RUNTIME_DIRECTORY": "/run/a:/run/b"}) == Path("/run/a")
    xdg = tmp_path / "xdg"
    xdg.mkdir()
    d = runtime_dir({"XDG_RUNTIME_DIR": str(xdg)})
    assert d in (Path("/run/iiwa-comanip"), xdg / "iiwa-comanip")
    assert runtime_dir({}) in (Path("/run/iiwa-comanip"), Path(tempfile.gettempdir()) / f"iiwa-comanip-{os.getuid()}")


def test_an_unusable_directory_is_a_clear_error(tmp_path: Path) -> None:
    blocker = tmp_path / "file"
    blocker.write_text("")
    with pytest.raises(InstanceLockError, match="cannot take the instance lock"):
        InstanceLock("socketcan", "can0", blocker / "sub").acquire()
