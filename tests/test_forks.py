"""The fork server (``launch/forks.py``): what a forked agent must not inherit, checked in real forked children.

The server here is the real one (``serve``, the same preload, the same child set-up), running a probe
instead of a ``consensus`` command: each child writes what it sees of itself to a JSON file.
"""
from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest
from procs import wait_for

from agent_runtime.contract.run_options import CLI_MODULE, module_argv
from agent_runtime.launch.forks import ForkServer

PROBE = r'''
import json, logging, os, random, signal, sys, threading

def probe(argv):
    out, mode = argv[0], argv[1]
    if mode == "exit3":
        return 3
    if mode == "hang":
        signal.pause()
    import numpy as np
    from agent_runtime.contract import protocol
    from agent_runtime.system.processes import process_age
    age = process_age()
    fds = {}
    for name in os.listdir("/proc/self/fd"):
        try:
            fds[name] = os.readlink(f"/proc/self/fd/{name}")
        except OSError:
            pass  # the directory listing's own descriptor, closed already
    data = {
        "started_ticks": int(open("/proc/self/stat", "rb").read().rsplit(b") ", 1)[1].split()[19]),
        "pid": os.getpid(), "ppid": os.getppid(), "pgid": os.getpgid(0), "sid": os.getsid(0),
        "incarnation": protocol.Origin.new(1).incarnation,
        "np_random": float(np.random.random()), "random": random.random(),
        "mask": sorted(int(s) for s in signal.pthread_sigmask(signal.SIG_BLOCK, [])),
        "sigchld_default": signal.getsignal(signal.SIGCHLD) == signal.SIG_DFL,
        "sigterm_default": signal.getsignal(signal.SIGTERM) == signal.SIG_DFL,
        "as_exec": [signal.getsignal(signal.SIGPIPE) == signal.SIG_IGN,
                    signal.getsignal(signal.SIGXFSZ) == signal.SIG_IGN,
                    signal.getsignal(signal.SIGINT) is signal.default_int_handler],
        "wakeup_fd": signal.set_wakeup_fd(-1),
        "fds": fds, "threads": len(os.listdir("/proc/self/task")), "py_threads": threading.active_count(),
        "log_handlers": len(logging.root.handlers), "zenoh_loaded": "zenoh" in sys.modules,
        "argv": sys.argv, "age": age,
        "ssl_loaded": "ssl" in sys.modules, "crypto_loaded": "cryptography" in sys.modules,
        "ssl_random": __import__("ssl").RAND_bytes(16).hex(),
    }
    from cryptography.hazmat.primitives import serialization
    from cryptography.hazmat.primitives.asymmetric import ec
    # a key made in the child: OpenSSL's generator must not be the server's copy in every child
    data["ec_public"] = ec.generate_private_key(ec.SECP256R1()).public_key().public_bytes(
        serialization.Encoding.X962, serialization.PublicFormat.CompressedPoint).hex()
    with open(out + ".tmp", "w") as f:
        json.dump(data, f)
    os.rename(out + ".tmp", out)
    return 0

from agent_runtime.launch.forks import serve
sys.exit(serve(probe))
'''


def _cmd(*args: str) -> list[str]:
    return module_argv(CLI_MODULE, *args)  # as the launcher builds a child's command line


@pytest.fixture
def server(tmp_path):
    srv = ForkServer(tmp_path / "server.log", argv=[sys.executable, "-c", PROBE])
    yield srv
    srv.close()


def _probe(server: ForkServer, tmp_path: Path, name: str) -> dict:
    out = tmp_path / f"{name}.json"
    child = server.fork(name, _cmd(str(out), "probe"), tmp_path / f"{name}.log")
    assert child.wait(timeout=60) == 0, (tmp_path / f"{name}.log").read_text()
    data = json.loads(out.read_text())
    assert data["pid"] == child.pid
    return data


def test_children_share_no_random_state_no_descriptor_no_signal_state(server, tmp_path):
    a, b = _probe(server, tmp_path, "a"), _probe(server, tmp_path, "b")
    server_pid = server.proc.pid
    for d, name in ((a, "a"), (b, "b")):
        assert d["ppid"] == server_pid  # forked, not exec'd by the launcher
        assert d["pgid"] == d["pid"] == d["sid"]  # its own session: stopped with its group, alone
        assert d["mask"] == []  # nothing blocked, as after an exec (the agent blocks its stop signals itself)
        assert d["sigchld_default"] and d["sigterm_default"]  # the server's SIGCHLD handler is gone
        assert d["wakeup_fd"] == -1  # and its wake-up pipe
        # what a fresh interpreter sets: SIGPIPE ignored (with SIG_DFL a closed socket killed agents: status -13)
        assert d["as_exec"] == [True, True, True]
        assert d["threads"] == 1 and d["py_threads"] == 1  # no zenoh runtime, no BLAS thread carried over
        assert d["zenoh_loaded"]  # imported once, in the server: the point of forking
        assert d["ssl_loaded"]  # so is what checks its bundle (ssl)
        assert not d["crypto_loaded"]  # and not cryptography: 8 MB in every agent's RSS (transport/certificates.py)
        assert d["log_handlers"] == 0  # logging is the child's own command's to set up
        assert d["argv"][1:] == [str(tmp_path / f"{name}.json"), "probe"]
        # exactly stdin, stdout, stderr: /dev/null and the child's own log, nothing of the server or a sibling
        assert sorted(d["fds"]) == ["0", "1", "2"], d["fds"]
        assert d["fds"]["0"] == os.devnull
        assert d["fds"]["1"] == d["fds"]["2"] == str(tmp_path / f"{name}.log")
    assert a["incarnation"] != b["incarnation"]  # protocol.Origin.new draws after the fork
    assert a["np_random"] != b["np_random"]  # numpy's global generator reseeded in each child
    assert a["random"] != b["random"]
    assert a["ec_public"] != b["ec_public"]  # OpenSSL's generator reseeded in each child
    assert a["ssl_random"] != b["ssl_random"]  # and the system OpenSSL's, which ssl (the bundle check) uses
    # launch_to_first_step counts from the child's own start (fork), not from the server's imports
    server_start = int(Path(f"/proc/{server_pid}/stat").read_bytes().rsplit(b") ", 1)[1].split()[19])
    server_age = time.clock_gettime(time.CLOCK_BOOTTIME) - server_start / os.sysconf("SC_CLK_TCK")
    for d in (a, b):
        assert d["started_ticks"] >= server_start
        assert 0 <= d["age"] < server_age  # the server had imported everything before this child began
    # the server itself runs one thread: it opened no zenoh session (a session starts the runtime's threads)
    assert len(os.listdir(f"/proc/{server_pid}/task")) == 1


def test_exit_codes_are_reported_like_popen(server, tmp_path):
    three = server.fork("three", _cmd(str(tmp_path / "x"), "exit3"), tmp_path / "three.log")
    hang = server.fork("hang", _cmd(str(tmp_path / "y"), "hang"), tmp_path / "hang.log")
    assert three.wait(timeout=60) == 3
    assert hang.poll() is None
    with pytest.raises(subprocess.TimeoutExpired):
        hang.wait(timeout=0.2)
    os.killpg(hang.pid, signal.SIGKILL)  # the launcher stops a child by its group
    assert hang.wait(timeout=60) == -signal.SIGKILL


def test_only_consensus_commands_are_forked(server, tmp_path):
    with pytest.raises(ValueError, match="consensus commands only"):
        server.fork("x", [sys.executable, "-c", "pass"], tmp_path / "x.log")


def test_children_die_with_the_server(tmp_path):
    srv = ForkServer(tmp_path / "server.log", argv=[sys.executable, "-c", PROBE])
    hang = srv.fork("hang", _cmd(str(tmp_path / "y"), "hang"), tmp_path / "hang.log")
    srv.proc.kill()
    srv.proc.wait()
    # PR_SET_PDEATHSIG: the kernel sends the orphan SIGTERM (it is not ours to reap: /proc says when it ended)
    wait_for(lambda: not Path(f"/proc/{hang.pid}").exists()
             or Path(f"/proc/{hang.pid}/stat").read_text().split(") ")[1][0] in "ZX",
             timeout=30, what=f"the orphaned child {hang.pid} to end")
    assert hang.poll() is not None


def test_a_preloaded_scenario_is_used_only_while_its_file_is_unchanged(tmp_path, monkeypatch):
    """The fork server checks the run's scenario once; a child gets that spec only for the very same text."""
    from agent_runtime.core import scenario

    monkeypatch.setattr(scenario, "_PRELOADED", {})
    path = tmp_path / "paper.toml"
    text = (Path(__file__).resolve().parent.parent / "scenarios" / "paper.toml").read_text()
    path.write_text(text)
    spec = scenario.preload_scenario(path)
    assert scenario.load_scenario(path) is spec
    assert scenario.load_scenario(path, t_final=1.0) is not spec  # other overrides: loaded and checked anew
    path.write_text(text.replace("t_final = 30.0", "t_final = 7.0"))
    changed = scenario.load_scenario(path)
    assert changed is not spec and changed.t_final == 7.0 and changed.digest != spec.digest
