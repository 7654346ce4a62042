"""Helpers for the multi-process tests: real agent processes over real Zenoh on loopback."""
from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
from collections.abc import Sequence
from pathlib import Path

from agent_runtime.system.processes import free_port  # noqa: F401  (re-exported for the tests)

ROOT = Path(__file__).resolve().parent.parent
SCENARIOS = ROOT / "scenarios"


def consensus(*args: str) -> list[str]:
    return [sys.executable, "-m", "agent_runtime.cli", *args]


class Procs:
    """Starts processes with logs in a folder and guarantees that none outlives the test."""

    def __init__(self, folder: Path) -> None:
        self.folder = folder
        self.procs: dict[str, subprocess.Popen] = {}

    def start(self, name: str, cmd: Sequence[str]) -> subprocess.Popen:
        log = open(self.folder / f"{name}.log", "wb")
        p = subprocess.Popen(list(cmd), stdout=log, stderr=subprocess.STDOUT, stdin=subprocess.DEVNULL,
                             cwd=self.folder, start_new_session=True)
        self.procs[name] = p
        return p

    def log(self, name: str) -> str:
        return (self.folder / f"{name}.log").read_text(errors="replace")

    def wait(self, name: str, timeout: float) -> int:
        return self.procs[name].wait(timeout=timeout)

    def wait_all(self, timeout: float) -> dict[str, int]:
        deadline = time.monotonic() + timeout
        return {n: p.wait(timeout=max(0.1, deadline - time.monotonic())) for n, p in self.procs.items()}

    def kill_all(self) -> None:
        for p in self.procs.values():
            if p.poll() is None:
                try:
                    os.killpg(p.pid, signal.SIGKILL)
                except ProcessLookupError:
                    pass
                p.wait()


def wait_for_log(procs: Procs, name: str, text: str, timeout: float = 60.0) -> None:
    """Until ``name``'s log holds ``text``; fails with the log if it exits first or never does."""
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        if text in procs.log(name):
            return
        if procs.procs[name].poll() is not None:
            raise AssertionError(f"{name} exited early:\n{procs.log(name)}")
        time.sleep(0.05)
    raise AssertionError(f"{name} never logged {text!r}:\n{procs.log(name)}")


def result(folder: Path, agent: int) -> dict:
    return json.loads((folder / f"agent-{agent}.json").read_text())


def agent_cmd(scenario: str | Path, agent: int, run_id: str, endpoint: str, *extra: str,
              mode: str = "client") -> list[str]:
    listen = ["--listen", "tcp/127.0.0.1:0"] if mode == "peer" else []
    return consensus("agent", str(scenario), "--id", str(agent), "--run-id", run_id, "--mode", mode,
                     "--connect", endpoint, *listen, "--result", f"agent-{agent}.json", *extra)


def monitor_cmd(scenario: str | Path, run_id: str, endpoint: str, out: str, *extra: str) -> list[str]:
    return consensus("monitor", str(scenario), "--run-id", run_id, "--mode", "client", "--connect", endpoint,
                     "--out", out, "--summary", "monitor.json", *extra)


def router_cmd(endpoint: str) -> list[str]:
    return consensus("router", "--listen", endpoint)


def write_scenario(path: Path, text: str) -> Path:
    path.write_text(text)
    return path


def paper_variant(path: Path, **replace: str) -> Path:
    """The paper scenario with some top-level lines replaced, e.g. t_final="4.0"."""
    lines = (SCENARIOS / "paper.toml").read_text().splitlines()
    out = []
    for line in lines:
        key = line.split("=", 1)[0].strip()
        if key in replace and "=" in line and not line.startswith((" ", "[")):
            out.append(f"{key} = {replace.pop(key)}")
        else:
            out.append(line)
    assert not replace, f"keys not found in paper.toml: {replace}"
    return write_scenario(path, "\n".join(out) + "\n")


def pids_with(*words: str) -> list[int]:
    """PIDs whose command line contains every word (reads /proc; no pgrep needed)."""
    found = []
    for entry in Path("/proc").iterdir():
        if not entry.name.isdigit() or int(entry.name) == os.getpid():
            continue
        try:
            argv = (entry / "cmdline").read_bytes().split(b"\0")
        except OSError:
            continue
        args = [a.decode(errors="replace") for a in argv if a]
        if all(any(w == a for a in args) for w in words):
            found.append(int(entry.name))
    return found


def free_port_block(n: int, attempts: int = 200) -> int:
    """The first of n consecutive TCP ports on 127.0.0.1 that were all free a moment ago."""
    import random
    import socket

    from agent_runtime.system.processes import ephemeral_range

    for _ in range(attempts):  # below the ephemeral range: no outgoing connection takes one before it is bound
        base = random.randrange(10000, ephemeral_range()[0] - n)
        held = []
        try:
            for p in range(base, base + n):
                s = socket.socket()
                held.append(s)
                s.bind(("127.0.0.1", p))
            return base
        except OSError:
            continue
        finally:
            for s in held:
                s.close()
    raise RuntimeError(f"no block of {n} free ports found")


def direct_table(folder: Path, ids, name: str = "direct.json") -> tuple[list[str], dict[int, str]]:
    """Without a bundle: every agent's direct endpoint in a table file, and the agent flags that use it."""
    from agent_runtime.system.processes import free_listen_ports

    table = {i: f"tcp/127.0.0.1:{port}" for i, port in zip(ids, free_listen_ports(len(ids)))}
    path = folder / name
    path.write_text(json.dumps({str(i): e for i, e in table.items()}))
    return ["--links", "direct", "--direct-table", str(path)], table


def injector(router_endpoint: str, direct: dict[int, str] | None = None):
    """A raw session on a run without TLS: a client of the router, or a peer that dials every direct listener."""
    from agent_runtime.contract.zenoh_options import ZenohOptions
    from agent_runtime.transport.zenoh_session import open_session

    if not direct:
        return open_session(ZenohOptions(mode="client", connect=(router_endpoint,), listen=()))
    return open_session(ZenohOptions(mode="peer", connect=tuple(direct.values()), listen=()),
                        [("scouting/gossip/enabled", "false")])
