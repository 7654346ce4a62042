"""Every file a run writes, by name, and the formats of the small ones that cross a process boundary.

``consensus run`` gives each run a folder ``<runs>/<run-id>/`` (``RunFolder``)::

    agent-<i>.json      agent i's result (``protocol.AgentResult``)
    agent-<i>.log       agent i's stdout and stderr
    agent-<i>.steps     timing async: agent i's step log, what it computed and used (``async_log.py``)
    monitor.json        the monitor's summary (``protocol.MonitorSummary``), its failure included
    monitor.log         the monitor's stdout and stderr
    summary.txt         the summary as the launcher printed it (the verdict, ``launch/verdict.py``)
    agents.json         which process is which agent, while the run goes (``AgentProcesses``)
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
from agent_runtime.system.processes import ProcessIdentity, process_identity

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

    def async_log(self, agent: int) -> Path:
        """Timing async: agent i's step log (``contract/async_log.py``), which the launcher replays."""
        return self.path / f"agent-{agent}.steps"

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
    def direct_table(self) -> Path:
        """Every agent's direct endpoint, for peers without TLS (with TLS the bundle holds them)."""
        return self.path / "direct.json"

    @property
    def scenario(self) -> Path:
        return self.path / "scenario.json"

    def router_log(self, site: str) -> Path:
        """The log of a site's router that the launcher started (``consensus run --sites K``)."""
        return self.path / f"router-{site}.log"

    def router_linked(self, site: str) -> Path:
        """Written by a site's router once it is linked to every other site's router (``consensus router
        --linked-file``): the launcher starts no agent before every site's is there."""
        return self.path / f"router-{site}.linked"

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
class AgentProcesses:
    """``agents.json``: which process is which agent of a running ``consensus run`` (for ``consensus leave``).

    Written by the launcher once every agent process started, removed by it when the run ends
    (however it ends).  A pid alone is not an identity (the kernel reuses pids once their process
    ended), so each agent is recorded as a ``ProcessIdentity``: pid, start time, boot id and the
    command line the launcher started.  ``consensus leave`` signals only a process that still
    matches all of them and whose command line is that agent of that run (:meth:`entry_problem`).

    Why not reach the agent over the run's own authenticated Zenoh channel instead?  That needs a
    new key, a new grant in the access-control policy and a handler in every agent, and on plain TCP
    anyone could send it; the process check needs none of these, works the same with and without
    TLS, and ``consensus leave`` only ever worked on the machine that ran ``consensus run`` (it reads
    its folder).
    """

    run_id: str
    agents: Mapping[int, ProcessIdentity]

    @classmethod
    def started(cls, run_id: str, started: Mapping[int, tuple[int, Any]],
                shown: Any = None) -> "AgentProcesses":
        """From (pid, the command line it was started with) per agent; agents that ended already are left out.

        The command line is the one started, not read back: right after ``Popen`` returned,
        ``/proc/<pid>/cmdline`` was seen empty here (the exec not yet done).  ``shown``: the command line
        ``/proc`` shows for agents forked without exec (their fork server's, ``launch/forks.py``)."""
        agents = {}
        for i, (pid, argv) in sorted(started.items()):
            ident = process_identity(pid)
            if ident is not None:
                agents[i] = ident.with_argv(argv, shown)
        return cls(run_id, agents)

    def write(self, path: str | Path) -> None:
        write_json_atomic(path, {"v": SCHEMA_VERSION, "run_id": self.run_id,
                                 "agents": {str(i): ident.to_json() for i, ident in sorted(self.agents.items())}})

    @classmethod
    def read(cls, path: str | Path, run_id: str) -> "AgentProcesses":
        """The agents of run ``run_id``; one ``ConsensusError`` naming the file for anything else."""
        if not Path(path).exists():
            raise ConsensusError(f"{path}: no agents file: run {run_id!r} is not running (`consensus run` removes it "
                                 f"when a run ends), or it is not a run in {Path(path).parent.parent}")
        data = read_json_file(path, "record of agent processes")
        problems: list[str] = []
        if data.get("run_id") != run_id:
            problems.append(f"expected the agents of run {run_id!r}, found run {data.get('run_id')!r}")
        raw: Any = data.get("agents")
        agents: dict[int, ProcessIdentity] = {}
        if not isinstance(raw, dict):
            problems.append(f"field 'agents' must be a map, found {type(raw).__name__}")
        else:
            for key, entry in raw.items():
                if not (isinstance(key, str) and key.isdigit()):
                    problems.append(f"agent id {key!r} is not a number")
                    continue
                try:
                    agents[int(key)] = ProcessIdentity.from_json(entry)
                except ValueError as exc:
                    problems.append(f"agent {key}: {exc}")
        if problems:
            raise ConsensusError(problems, header=f"{path}: malformed agents file")
        return cls(run_id, agents)

    def entry_problem(self, agent: int) -> str | None:
        """Is the recorded command line of ``agent`` that of agent ``agent`` of this run?  None if so, else why not."""
        argv = list(self.agents[agent].argv)

        def has(flag: str, value: str) -> bool:
            return any(a == flag and b == value for a, b in zip(argv, argv[1:])) or f"{flag}={value}" in argv

        if "agent" in argv and has("--id", str(agent)) and has("--run-id", self.run_id):
            return None
        return (f"the recorded command line of pid {self.agents[agent].pid} is not agent {agent} of run "
                f"{self.run_id!r}")


__all__ = ["DEFAULT_RUNS_DIR", "AgentProcesses", "RunFolder", "ViewerReady"]
