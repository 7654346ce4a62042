"""Every file a run writes, by name, and the formats of the small ones that cross a process boundary.

``consensus run`` gives each run a folder ``<runs>/<run-id>/`` (``RunFolder``)::

    agent-<i>.json      agent i's result (``protocol.AgentResult``)
    agent-<i>.log       agent i's stdout and stderr
    monitor.json        the monitor's summary (``protocol.MonitorSummary``), its failure included
    monitor.log         the monitor's stdout and stderr
    summary.txt         the summary as the launcher printed it (the verdict, ``launch/verdict.py``)
    agents.json         agent id -> pid, for ``consensus leave`` (``AgentPids``)
    designs/            the agents' shared designs (``agent/design_cache.py``; unless --design-cache names one)
    secure/             the run's CA, certificates and access-control policy (``transport/security.py``)
    scenario.json       the scenario the processes read, when the Python API wrote it (``api.run``)
    viewer-ready.json   the monitor's live viewers took the recording: the agents may start (``ViewerReady``)
    viewer-server.log   the served web viewer's output (``--viewer serve``)

and the recording, by default beside the folder: ``<runs>/<run-id>.rrd``.  A
monitor started alone with ``--viewer serve`` logs its server to
``<runs>/<run-id>.server.log``.

The small files are JSON with the schema version ``v`` and are read back
with every field checked: a file of another version, a missing field or a
field of the wrong type is one ``ConsensusError`` naming the file.
"""
from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from agent_runtime.contract.protocol import SCHEMA_VERSION, read_json_file
from agent_runtime.core.errors import ConsensusError
from agent_runtime.system.files import write_json_atomic

#: where ``consensus run``, ``consensus leave``, a monitor alone and ``api.run`` put runs unless told
DEFAULT_RUNS_DIR = "runs"


@dataclass(frozen=True)
class RunFolder:
    """The files of run ``run_id`` under ``runs_dir``: ``<runs_dir>/<run_id>/...`` and ``<runs_dir>/<run_id>.rrd``."""

    runs_dir: Path
    run_id: str

    def __post_init__(self) -> None:
        object.__setattr__(self, "runs_dir", Path(self.runs_dir))

    @classmethod
    def at(cls, folder: str | Path) -> "RunFolder":
        """The run whose folder is ``folder`` (its name is the run id)."""
        folder = Path(folder)
        return cls(folder.parent, folder.name)

    @property
    def path(self) -> Path:
        return self.runs_dir / self.run_id

    def inside_runs_dir(self) -> bool:
        """Whether the folder is a direct child of ``runs_dir`` (a run id cannot climb out of it)."""
        return self.path.resolve().parent == self.runs_dir.resolve()

    def agent_result(self, agent: int) -> Path:
        return self.path / f"agent-{agent}.json"

    def agent_log(self, agent: int) -> Path:
        return self.path / f"agent-{agent}.log"

    @property
    def monitor_summary(self) -> Path:
        return self.path / "monitor.json"

    @property
    def monitor_log(self) -> Path:
        return self.path / "monitor.log"

    @property
    def summary(self) -> Path:
        return self.path / "summary.txt"

    @property
    def agents(self) -> Path:
        return self.path / "agents.json"

    @property
    def designs(self) -> Path:
        return self.path / "designs"

    @property
    def secure(self) -> Path:
        return self.path / "secure"

    @property
    def scenario(self) -> Path:
        return self.path / "scenario.json"

    @property
    def viewer_ready(self) -> Path:
        return self.path / "viewer-ready.json"

    @property
    def viewer_server_log(self) -> Path:
        return self.path / "viewer-server.log"

    @property
    def recording(self) -> Path:
        """The default recording: beside the folder, so that a run's .rrd files sit together."""
        return self.runs_dir / f"{self.run_id}.rrd"

    @property
    def monitor_server_log(self) -> Path:
        """The served web viewer's log of a monitor started alone (no run folder of its own)."""
        return self.runs_dir / f"{self.run_id}.server.log"


def _problem_if(cond: bool, problems: list[str], text: str) -> None:
    if cond:
        problems.append(text)


@dataclass(frozen=True)
class ViewerReady:
    """The monitor's word to the launcher: its live viewers took the recording (sink -> URL)."""

    urls: Mapping[str, str] = field(default_factory=dict)

    def write(self, path: str | Path) -> None:
        write_json_atomic(path, {"v": SCHEMA_VERSION, "urls": dict(self.urls)})  # the launcher waits for the file

    @classmethod
    def read(cls, path: str | Path) -> "ViewerReady":
        data = read_json_file(path, "viewer ready file")
        urls = data.get("urls")
        problems: list[str] = []
        _problem_if(not isinstance(urls, dict), problems, f"field 'urls' must be a map, found {type(urls).__name__}")
        if isinstance(urls, dict):
            bad = [k for k, v in urls.items() if not isinstance(v, str)]
            _problem_if(bool(bad), problems, f"urls {bad} are not texts")
        if problems:
            raise ConsensusError(problems, header=f"{path}: malformed viewer ready file")
        return cls(urls=dict(urls))


@dataclass(frozen=True)
class AgentPids:
    """``agents.json``: the pid of every agent process the launcher started (for ``consensus leave``)."""

    pids: Mapping[int, int]

    def write(self, path: str | Path) -> None:
        write_json_atomic(path, {"v": SCHEMA_VERSION, "pids": {str(i): pid for i, pid in sorted(self.pids.items())}})

    @classmethod
    def read(cls, path: str | Path) -> "AgentPids":
        data = read_json_file(path, "pid file")
        raw: Any = data.get("pids")
        problems: list[str] = []
        pids: dict[int, int] = {}
        if not isinstance(raw, dict):
            problems.append(f"field 'pids' must be a map, found {type(raw).__name__}")
        else:
            for key, pid in raw.items():
                if not (isinstance(key, str) and key.isdigit()):
                    problems.append(f"agent id {key!r} is not a number")
                elif type(pid) is not int or pid <= 0:
                    problems.append(f"agent {key}: pid {pid!r} is not a positive integer")
                else:
                    pids[int(key)] = pid
        if problems:
            raise ConsensusError(problems, header=f"{path}: malformed pid file")
        return cls(pids=pids)


__all__ = ["DEFAULT_RUNS_DIR", "AgentPids", "RunFolder", "ViewerReady"]
