"""agent_runtime/system: the atomic write and the process-group stop, with real files and real processes."""
from __future__ import annotations

import json
import os
import subprocess
import sys
import time
from pathlib import Path

import pytest

from agent_runtime.system.files import replacing, write_atomic, write_json_atomic
from agent_runtime.system.processes import free_port, stop_process_groups, tcp_listening, wait_listening


def test_an_atomic_write_replaces_the_whole_file_and_leaves_no_temporary(tmp_path: Path) -> None:
    path = tmp_path / "r.json"
    path.write_text("old")
    write_json_atomic(path, {"a": [1, 2.5]})
    assert json.loads(path.read_text()) == {"a": [1, 2.5]}
    write_atomic(path, b"\x00\x01")
    assert path.read_bytes() == b"\x00\x01"
    write_atomic(tmp_path / "pub", "text", mode=0o644)
    assert (tmp_path / "pub").stat().st_mode & 0o777 == 0o644
    assert sorted(p.name for p in tmp_path.iterdir()) == ["pub", "r.json"]


def test_a_failed_write_keeps_the_old_file_and_removes_its_temporary(tmp_path: Path) -> None:
    path = tmp_path / "table.csv"
    path.write_text("the old table")
    with pytest.raises(RuntimeError, match="half way"):
        with replacing(path) as tmp:
            tmp.write_text("half a tab")
            raise RuntimeError("half way")
    assert path.read_text() == "the old table"
    assert [p.name for p in tmp_path.iterdir()] == ["table.csv"]
    with pytest.raises(TypeError):  # not JSON: nothing is written at all
        write_json_atomic(path, {"x": object()})
    assert path.read_text() == "the old table" and len(list(tmp_path.iterdir())) == 1


#: a child that starts a grandchild in its own process group, prints both pids, then ignores SIGTERM or not
FAMILY = """
import os, signal, subprocess, sys, time
if sys.argv[1] == "stubborn":
    signal.signal(signal.SIGTERM, signal.SIG_IGN)
grand = subprocess.Popen([sys.executable, "-c", "import signal, time; signal.signal(signal.SIGTERM, signal.SIG_IGN); "
                          "time.sleep(600)"])
print(os.getpid(), grand.pid, flush=True)
time.sleep(600)
"""


def _family(kind: str) -> tuple[subprocess.Popen, int]:
    p = subprocess.Popen([sys.executable, "-c", FAMILY, kind], stdout=subprocess.PIPE, text=True,
                         start_new_session=True)
    _, grand = map(int, p.stdout.readline().split())  # waits for the line: both processes exist
    return p, grand


def _dead(pid: int) -> bool:
    try:
        stat = Path(f"/proc/{pid}/stat").read_text()
    except FileNotFoundError:
        return True
    return stat.rsplit(")", 1)[1].split()[0] in ("Z", "X")  # a zombie is dead, only not yet reaped


def _gone(pid: int, guard: float = 30.0) -> bool:
    """Whether ``pid`` dies (a SIGKILL is delivered when the process next runs); ``guard`` only bounds a hang."""
    deadline = time.monotonic() + guard
    while not _dead(pid):
        if time.monotonic() > deadline:
            return False
        time.sleep(0.01)
    return True


@pytest.mark.parametrize("kind", ["polite", "stubborn"])
def test_a_stop_takes_the_child_and_its_group_and_reaps_the_child(kind: str) -> None:
    p, grand = _family(kind)
    try:
        stop_process_groups([p], grace=0.5)
        assert p.returncode is not None  # reaped
        assert p.returncode == (-15 if kind == "polite" else -9)  # SIGTERM taken, or SIGKILL after the grace
        assert _gone(grand)  # the grandchild ignored SIGTERM: the group's SIGKILL took it
    finally:
        for pid in (p.pid, grand):
            try:
                os.kill(pid, 9)
            except ProcessLookupError:
                pass
        p.stdout.close()


def test_without_term_the_group_gets_sigkill_at_once_and_an_exited_child_is_left_alone() -> None:
    p, grand = _family("polite")
    done = subprocess.Popen([sys.executable, "-c", "pass"], start_new_session=True)
    done.wait()
    try:
        stop_process_groups([p, done], term=False)
        assert p.returncode == -9 and done.returncode == 0 and _gone(grand)
    finally:
        p.stdout.close()


def test_listen_ports_come_from_the_range_given_and_a_malformed_range_is_named(monkeypatch) -> None:
    from agent_runtime.system.processes import LISTEN_PORTS_ENV, ephemeral_range, free_listen_ports, listen_port_range

    assert listen_port_range({}) == (10000, ephemeral_range()[0])
    assert listen_port_range({LISTEN_PORTS_ENV: "20000-20100"}) == (20000, 20100)
    monkeypatch.setenv(LISTEN_PORTS_ENV, "20000-20100")
    ports = free_listen_ports(8)
    assert len(set(ports)) == 8 and all(20000 <= p < 20100 for p in ports), ports
    for bad in ("20000", "a-b", "30000-20000", "80-1000", "20000-70000"):
        with pytest.raises(ValueError) as err:
            listen_port_range({LISTEN_PORTS_ENV: bad})
        assert f"{LISTEN_PORTS_ENV}={bad!r}" in str(err.value) and "expected LO-HI" in str(err.value)


@pytest.mark.skipif(not Path("/proc/net/tcp").exists(), reason="reads /proc/net/tcp (Linux)")
def test_a_port_is_seen_listening_once_a_child_listens_and_a_child_that_exits_is_no_wait() -> None:
    import socket

    port = free_port()
    assert tcp_listening(port) is False
    child = subprocess.Popen([sys.executable, "-c", f"""
import socket, sys
s = socket.socket(); s.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1); s.bind(("127.0.0.1", {port}))
s.listen(); print("up", flush=True); sys.stdin.read()"""], stdin=subprocess.PIPE, stdout=subprocess.PIPE, text=True)
    try:
        assert wait_listening(port, child, timeout=30) is True
        assert child.stdout.readline().strip() == "up" and tcp_listening(port) is True
        socket.create_connection(("127.0.0.1", port), timeout=5).close()  # and it really accepts
    finally:
        child.communicate("", timeout=30)
    assert tcp_listening(port) is False
    gone = subprocess.Popen([sys.executable, "-c", "pass"])
    assert wait_listening(free_port(), gone, timeout=30) is False and gone.poll() is not None


def test_pin_own_code_passes_on_the_folder_this_process_found_its_code_in(monkeypatch, tmp_path):
    """Found through sys.path[0] (``python -m`` inside a checkout): that folder first on the children's
    PYTHONPATH, once; found anywhere else: the environment is left alone (a -P child finds it the same way)."""
    import sys as _sys

    import agent_runtime
    from agent_runtime.system.processes import pin_own_code

    root = str(Path(agent_runtime.__file__).resolve().parents[1])
    monkeypatch.setattr(_sys, "path", [root, *_sys.path[1:]])
    env = {"PYTHONPATH": "/elsewhere"}
    pin_own_code(env)
    assert env["PYTHONPATH"].split(os.pathsep) == [root, "/elsewhere"]
    pin_own_code(env)
    assert env["PYTHONPATH"].split(os.pathsep) == [root, "/elsewhere"]  # not twice
    monkeypatch.setattr(_sys, "path", [str(tmp_path), *_sys.path[1:]])
    env = {}
    pin_own_code(env)
    assert env == {}
