"""The run folder (contract/run_folder.py): every file of a run by name, the small files read back checked,
and the monitor's failure read by the launcher from the monitor's summary, never from its log."""
from __future__ import annotations

import json
import sys
import textwrap
from pathlib import Path

import pytest

from agent_runtime.contract.protocol import EVENTS_KEPT, SCHEMA_VERSION, MonitorStatus, MonitorSummary
from agent_runtime.contract.run_folder import DEFAULT_RUNS_DIR, AgentProcesses, RunFolder, ViewerReady
from agent_runtime.core.errors import ConsensusError
from agent_runtime.system.processes import ProcessIdentity


def test_every_file_of_a_run_has_one_name(tmp_path: Path) -> None:
    f = RunFolder(tmp_path / "runs", "paper-1")
    inside = {f.agent_result(3): "agent-3.json", f.agent_log(3): "agent-3.log", f.monitor_summary: "monitor.json",
              f.monitor_log: "monitor.log", f.summary: "summary.txt", f.agents: "agents.json", f.designs: "designs",
              f.secure: "secure", f.scenario: "scenario.json", f.viewer_ready: "viewer-ready.json",
              f.viewer_server_log: "viewer-server.log"}
    for path, name in inside.items():
        assert path == tmp_path / "runs" / "paper-1" / name
    assert f.recording == tmp_path / "runs" / "paper-1.rrd"  # beside the folder, with the other runs' recordings
    assert f.monitor_server_log == tmp_path / "runs" / "paper-1.server.log"
    assert RunFolder.at(f.path) == f and RunFolder.at(".").agent_result(1) == Path("agent-1.json")
    assert f.inside_runs_dir() and not RunFolder(tmp_path / "runs", "..").inside_runs_dir()
    assert DEFAULT_RUNS_DIR == "runs"


def test_the_default_runs_dir_is_the_one_the_commands_and_the_api_use() -> None:
    import inspect

    from agent_runtime import api
    from agent_runtime.cli import build_parser
    from viewer import sinks

    parser = build_parser()
    sub = next(a for a in parser._actions if a.dest == "command")
    for command in ("run", "leave"):
        (runs,) = [a for a in sub.choices[command]._actions if a.dest == "runs_dir"]
        assert runs.default == DEFAULT_RUNS_DIR
    assert inspect.signature(api.run).parameters["runs_dir"].default == DEFAULT_RUNS_DIR
    assert inspect.signature(sinks.sinks_from_args).parameters["default_dir"].default == DEFAULT_RUNS_DIR


def test_the_ready_file_and_the_agents_file_round_trip(tmp_path: Path) -> None:
    ViewerReady(urls={"connect": "rerun+http://127.0.0.1:9876/proxy"}).write(tmp_path / "ready.json")
    assert ViewerReady.read(tmp_path / "ready.json").urls == {"connect": "rerun+http://127.0.0.1:9876/proxy"}
    agents = {2: ProcessIdentity(4242, 17, "boot", ("consensus", "agent", "--id", "2", "--run-id", "r")),
              10: ProcessIdentity(77, 18, "boot", ("x",))}
    AgentProcesses("r", agents).write(tmp_path / "agents.json")
    assert AgentProcesses.read(tmp_path / "agents.json", "r").agents == agents
    assert AgentProcesses("r", agents).entry_problem(2) is None
    assert "is not agent 10 of run 'r'" in AgentProcesses("r", agents).entry_problem(10)
    assert json.loads((tmp_path / "agents.json").read_text())["v"] == SCHEMA_VERSION


@pytest.mark.parametrize("content, words", [
    ("not json", ["unreadable record of agent processes"]),
    (json.dumps({"v": SCHEMA_VERSION - 1, "run_id": "r", "agents": {}}),
     [f"not a record of agent processes of schema {SCHEMA_VERSION}"]),
    (json.dumps({"v": SCHEMA_VERSION, "run_id": "r", "agents": {"x": {}, "3": {"pid": -1}}}),
     ["agent id 'x' is not a number", "agent 3: not a process identity"]),
    (json.dumps({"v": SCHEMA_VERSION, "run_id": "other", "agents": [1, 2]}),
     ["expected the agents of run 'r', found run 'other'", "field 'agents' must be a map, found list"]),
])
def test_a_malformed_agents_file_is_one_error_naming_the_file_and_every_problem(tmp_path, content, words):
    path = tmp_path / "agents.json"
    path.write_text(content)
    with pytest.raises(ConsensusError) as err:
        AgentProcesses.read(path, "r")
    assert str(path) in str(err.value) and all(w in str(err.value) for w in words), str(err.value)


def test_a_malformed_ready_file_and_monitor_summary_are_refused(tmp_path: Path) -> None:
    bad = tmp_path / "ready.json"
    bad.write_text(json.dumps({"v": SCHEMA_VERSION, "urls": {"connect": 5}}))
    with pytest.raises(ConsensusError, match="urls \\['connect'\\] are not texts"):
        ViewerReady.read(bad)
    MonitorSummary(run="r", status=MonitorStatus.FAILED, error="it broke").write(tmp_path / "m.json")
    back = MonitorSummary.read(tmp_path / "m.json")
    assert back.status is MonitorStatus.FAILED and back.error == "it broke"
    data = json.loads((tmp_path / "m.json").read_text())
    (tmp_path / "m.json").write_text(json.dumps({**data, "status": "fine", "error": 3}))
    with pytest.raises(ConsensusError) as err:
        MonitorSummary.read(tmp_path / "m.json")
    assert "status 'fine' is not one of" in str(err.value) and "field 'error' must be a text" in str(err.value)


def test_a_monitor_summary_keeps_the_first_events_and_counts_the_rest(tmp_path: Path) -> None:
    """A long run's warnings must not grow the monitor without bound: EVENTS_KEPT lines, then a count."""
    summary = MonitorSummary(run="r")
    for k in range(EVENTS_KEPT + 25):
        summary.add_event(f"t={k} warning: number {k}")
    assert len(summary.events) == EVENTS_KEPT and summary.events_not_kept == 25
    assert summary.events[0] == "t=0 warning: number 0" and summary.events[-1] == f"t={EVENTS_KEPT - 1} warning: " \
        f"number {EVENTS_KEPT - 1}"
    summary.write(tmp_path / "m.json")
    back = MonitorSummary.read(tmp_path / "m.json")
    assert back.events == summary.events and back.events_not_kept == 25


# --------------------------------------------------------------------------- the monitor's failure, from its summary

#: a stand-in monitor: its log says one thing (a decoy "error: " line), its summary another; it exits 2
MONITOR = textwrap.dedent("""
    import sys
    from agent_runtime.contract.protocol import MonitorStatus, MonitorSummary
    print("error: the words in the log, which nobody must read", flush=True)
    if sys.argv[2] == "summary":
        MonitorSummary(run="r", status=MonitorStatus.FAILED,
                       error="--viewer connect: the viewer at X refused the recording").write(sys.argv[1])
    sys.exit(2)
""")


@pytest.mark.parametrize("site2", ["exits", "never links"])
def test_the_launcher_starts_no_agent_before_every_sites_router_is_linked_and_names_the_one_that_is_not(
        tmp_path: Path, site2: str) -> None:
    from agent_runtime.launch.launcher import spawn, wait_for_router_links

    folder = RunFolder(tmp_path, "r")
    folder.path.mkdir()
    folder.router_linked("site1").write_text("2\n")
    code = "import sys; sys.exit(3)" if site2 == "exits" else "import time; time.sleep(60)"
    routers = {name: spawn([sys.executable, "-c", code], folder.router_log(name))
               for name in ("site1", "site2")}
    try:
        with pytest.raises(ConsensusError) as err:
            wait_for_router_links(routers, folder, timeout=120 if site2 == "exits" else 0.5)
    finally:
        for proc in routers.values():
            proc.kill()
            proc.wait()
    text = str(err.value)
    assert "site1" not in text.split(";")[0] and "no agent was started" in text, text
    assert str(folder.path / "router-site2.log") in text, text
    if site2 == "exits":
        assert text.startswith("the router of site2 exited with code 3 before it was linked"), text
    else:
        assert text.startswith("the router of site2 was not linked to every other site's router within 0.5 s"), text


def test_the_launcher_goes_on_once_every_sites_router_wrote_that_it_is_linked(tmp_path: Path) -> None:
    from agent_runtime.launch.launcher import spawn, wait_for_router_links

    folder = RunFolder(tmp_path, "r")
    folder.path.mkdir()
    linked = folder.router_linked("site2")
    # site2's router says it is linked only after a moment; the launcher waits for the file, not for a time
    routers = {"site1": spawn([sys.executable, "-c", "import time; time.sleep(60)"], folder.path / "router-site1.log"),
               "site2": spawn([sys.executable, "-c", f"import pathlib, time; time.sleep(0.3); "
                               f"pathlib.Path({str(linked)!r}).write_text('1'); time.sleep(60)"],
                              folder.path / "router-site2.log")}
    folder.router_linked("site1").write_text("1\n")
    try:
        wait_for_router_links(routers, folder, timeout=120)
        assert linked.exists() and all(p.poll() is None for p in routers.values())
    finally:
        for proc in routers.values():
            proc.kill()
            proc.wait()


@pytest.mark.parametrize("leaves", ["summary", "nothing"])
def test_the_launcher_says_why_the_monitor_stopped_as_its_summary_says(tmp_path: Path, leaves: str) -> None:
    from agent_runtime.launch.launcher import spawn, wait_for_viewer

    folder = RunFolder(tmp_path, "r")
    folder.path.mkdir()
    proc = spawn([sys.executable, "-c", MONITOR, str(folder.monitor_summary), leaves], folder.monitor_log)
    try:
        with pytest.raises(ConsensusError) as err:
            wait_for_viewer(proc, folder, timeout=120)  # the timeout only guards a hang: the child exits at once
    finally:
        proc.kill()
        proc.wait()
    text = str(err.value)
    assert "the words in the log" not in text and f"monitor log: {folder.monitor_log}" in text
    if leaves == "summary":
        assert text.startswith("--viewer connect: the viewer at X refused the recording (no agent was started")
    else:
        assert text.startswith("the monitor exited with status 2 and left no summary")
