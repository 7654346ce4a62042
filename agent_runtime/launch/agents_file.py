"""``<run folder>/agents.json``: which process is which agent of a running ``consensus run``.

Written by the launcher once every agent process started, removed by it when the run ends (however
it ends), read by ``consensus leave``.  A pid alone is not an identity (the kernel reuses pids once
their process ended), so each agent is recorded as a :class:`ProcessIdentity`: pid, start time,
boot id and command line.  ``consensus leave`` signals only a process that still matches all of them
and whose command line is that agent of that run (``check_entry``).

Why not reach the agent over the run's own authenticated Zenoh channel instead?  That needs a new
key, a new grant in the access-control policy and a handler in every agent, and on plain TCP anyone
could send it; the process check needs none of these, works the same with and without TLS, and
``consensus leave`` only ever worked on the machine that ran ``consensus run`` (it reads its folder).
"""
from __future__ import annotations

import json
import os
from collections.abc import Mapping, Sequence
from pathlib import Path

from agent_runtime.core.errors import ConsensusError
from agent_runtime.system.processes import ProcessIdentity, process_identity

AGENTS_FILE = "agents.json"
FORMAT = 2  # 1 (before): {"<id>": pid}


def write_agents_file(folder: Path, run_id: str, started: Mapping[int, tuple[int, Sequence[str]]]) -> Path:
    """Record each agent's process, from (pid, the command line it was started with), atomically."""
    agents = {}
    for i, (pid, argv) in sorted(started.items()):
        ident = process_identity(pid)
        if ident is None:  # it ended already (or no /proc): nothing to signal later
            continue
        agents[str(i)] = ident.with_argv(argv).to_json()
    path = folder / AGENTS_FILE
    tmp = folder / f".{AGENTS_FILE}.{os.getpid()}.tmp"
    tmp.write_text(json.dumps({"format": FORMAT, "run_id": run_id, "agents": agents}, indent=1))
    tmp.replace(path)
    return path


def remove_agents_file(folder: Path) -> None:
    """The run is over: its pids mean nothing any more."""
    try:
        (folder / AGENTS_FILE).unlink()
    except FileNotFoundError:
        pass


def read_agents_file(folder: Path, run_id: str) -> dict[int, ProcessIdentity]:
    """Agent id -> the identity recorded for it; ``ConsensusError`` (one line) for anything else."""
    path = folder / AGENTS_FILE
    try:
        data = json.loads(path.read_text())
    except FileNotFoundError:
        raise ConsensusError(f"{path}: no agents file: run {run_id!r} is not running (`consensus run` removes it "
                             f"when a run ends), or it is not a run in {folder.parent}") from None
    except (OSError, ValueError) as exc:
        raise ConsensusError(f"{path}: unreadable agents file ({exc})") from None
    if not isinstance(data, dict) or data.get("format") != FORMAT:
        found = data.get("format", 1) if isinstance(data, dict) else type(data).__name__
        raise ConsensusError(f"{path}: expected an agents file of format {FORMAT}, found format {found!r} (pids "
                             "without process identities): refusing to signal anything")
    if data.get("run_id") != run_id or not isinstance(data.get("agents"), dict):
        raise ConsensusError(f"{path}: expected the agents of run {run_id!r}, found run {data.get('run_id')!r}")
    out = {}
    try:
        for key, entry in data["agents"].items():
            if not key.isdigit():
                raise ValueError(f"agent id {key!r}")
            out[int(key)] = ProcessIdentity.from_json(entry)
    except ValueError as exc:
        raise ConsensusError(f"{path}: malformed agents file ({exc})") from None
    return out


def check_entry(ident: ProcessIdentity, agent: int, run_id: str) -> str | None:
    """Is the recorded command line that of agent ``agent`` of run ``run_id``?  None if so, else why not."""
    argv = list(ident.argv)

    def has(flag: str, value: str) -> bool:
        return any(a == flag and b == value for a, b in zip(argv, argv[1:])) or f"{flag}={value}" in argv

    if "agent" in argv and has("--id", str(agent)) and has("--run-id", run_id):
        return None
    return f"the recorded command line of pid {ident.pid} is not agent {agent} of run {run_id!r}"


__all__ = ["AGENTS_FILE", "check_entry", "read_agents_file", "remove_agents_file", "write_agents_file"]
