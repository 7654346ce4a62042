"""Faults and bad input against real agent processes: clear errors, nothing hangs, numbers untouched."""
from __future__ import annotations

import math
import os
import signal
import struct
import subprocess
import time
from pathlib import Path

import numpy as np
import pytest

from agent_runtime.contract import keys, protocol
from agent_runtime.contract.protocol import Reject
from agent_runtime.contract.run_folder import AgentProcesses, RunFolder
from agent_runtime.core.agent_designs import dynamics_of
from agent_runtime.core.network import simulate
from agent_runtime.core.scenario import load_scenario
from agent_runtime.system.processes import process_identity
from tests.procs import (Watch, agent_cmd, client, consensus, direct_table, injector, monitor_cmd, paper_variant,
                         pids_with, result, wait_for, wait_matching, wait_routed, wait_running)

pytestmark = [pytest.mark.processes, pytest.mark.timeout(180)]

IDS = (1, 2, 3, 4)


def start_agents(procs, endpoint, scen, run_id, ids=IDS, links: tuple[list[str], dict[int, str]] = ([], {}),
                 **options):
    """Agents ``ids`` started by hand; ``links`` (the fixture's) puts them on direct links."""
    flags, _ = links
    if flags:  # ["--links", "direct", "--direct-table", PATH]
        options |= {"links": "direct", "direct_table": flags[-1]}
    for i in ids:
        procs.start(f"agent-{i}", agent_cmd(scen, i, run_id, endpoint, **options))


def under_way(procs, endpoint, folder: Path, scen: Path, run_id: str, ids=IDS) -> None:
    """Until the agents ``ids`` have passed the barrier and each has reported step UNDER_WAY."""
    alive = {f"agent-{i}": procs.procs[f"agent-{i}"] for i in ids}
    wait_running(folder, ids, alive=alive, log=lambda i: procs.log(f"agent-{i}"))
    with Watch(load_scenario(scen), run_id, endpoint) as watch:
        watch.wait_under_way(ids, alive=alive)


def launched_under_way(run: subprocess.Popen, folder: Path, scen: Path, run_id: str) -> None:
    """The same for a `consensus run` (secure: the watch has the launcher's certificate from the run's bundle)."""
    wait_running(folder, IDS, alive={"consensus run": run})
    with Watch.secure(load_scenario(scen), run_id, folder / "secure") as watch:
        watch.wait_under_way(alive={"consensus run": run})


@pytest.fixture(params=["routed", "direct"])
def links(request, tmp_path) -> tuple[list[str], dict[int, str]]:
    """The agents' flags and direct endpoints: stage values through the router, or on direct links."""
    return ([], {}) if request.param == "routed" else direct_table(tmp_path, (1, 2, 3, 4))


def test_neighbour_that_dies_stops_everyone_with_its_name(tmp_path, net, links):
    procs, endpoint = net
    scen = paper_variant(tmp_path / "long.toml", t_final="30.0")
    start_agents(procs, endpoint, scen, "die", monitor=False, realtime=2.0, links=links)
    under_way(procs, endpoint, tmp_path, scen, "die")
    killed = time.monotonic()
    os.kill(procs.procs["agent-3"].pid, signal.SIGKILL)
    stopped = {}
    for i in (1, 2, 4):
        code = procs.wait(f"agent-{i}", 30)  # the guard against a hang, not a timing claim
        stopped[i] = time.monotonic() - killed
        assert code == 3, procs.log(f"agent-{i}")
    print(f"seconds from SIGKILL of agent 3 to the exit of agents 1, 2, 4: {stopped}")
    for i in (2, 4):  # agent 3's out-neighbours name it
        r = result(tmp_path, i)
        assert (r["status"], r["fault"], r["culprit"]) == ("fault", "died", 3), r
        assert "agent 3 died" in r["error"] and "step" in r["error"] and "t = " in r["error"], r["error"]
        assert r["error"].startswith(f"agent {i}:")
    r1 = result(tmp_path, 1)  # agent 1 hears only agent 2, which stopped in turn and said why
    assert (r1["status"], r1["fault"], r1["culprit"]) == ("fault", "aborted", 2), r1
    assert "agent 2 stopped" in r1["error"] and "because of agent 3" in r1["error"], r1["error"]


def test_silent_neighbour_times_out_with_step_and_time(tmp_path, net, links):
    procs, endpoint = net
    scen = paper_variant(tmp_path / "long.toml", t_final="30.0")
    start_agents(procs, endpoint, scen, "silent", monitor=False, realtime=2.0, stage_timeout=1.0, links=links)
    under_way(procs, endpoint, tmp_path, scen, "silent")
    os.kill(procs.procs["agent-3"].pid, signal.SIGSTOP)
    try:
        for i in (2, 4):
            assert procs.wait(f"agent-{i}", 30) == 3, procs.log(f"agent-{i}")
            r = result(tmp_path, i)
            assert (r["fault"], r["culprit"]) == ("silent", 3), r
            assert "agent 3 went silent" in r["error"] and "within 1 s" in r["error"] and "step" in r["error"], r
        assert procs.wait("agent-1", 30) == 3
    finally:
        os.kill(procs.procs["agent-3"].pid, signal.SIGKILL)


def test_launcher_reports_a_dead_agent_and_exits_nonzero(tmp_path):
    scen = paper_variant(tmp_path / "long.toml", t_final="30.0")
    run = subprocess.Popen(consensus("run", str(scen), "--runs-dir", str(tmp_path), "--run-id", "lf",
                                     "--realtime-factor", "2", "--no-check"),
                           stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, cwd=tmp_path,
                           start_new_session=True)
    try:
        launched_under_way(run, tmp_path / "lf", scen, "lf")
        folder = RunFolder(tmp_path, "lf")  # which process is which agent: the launcher's agents file (a forked
        agents = wait_for(lambda: folder.agents.exists() and AgentProcesses.read(folder.agents, "lf").agents,
                          "the agents file", 60, alive={"consensus run": run})  # agent shows its server's argv
        os.kill(agents[2].pid, signal.SIGKILL)
        out, err = run.communicate(timeout=60)
    finally:
        if run.poll() is None:
            os.killpg(run.pid, signal.SIGKILL)
    assert run.returncode == 1, out + err
    assert "FAILED" in out and "agent 2 died" in out, out
    assert pids_with("--run-id", "lf") == [], "orphan processes"
    left = [i for i, ident in agents.items() if (now := process_identity(ident.pid)) and now.start == ident.start]
    assert left == [], f"orphan agents {left}"


def test_ctrl_c_stops_every_child(tmp_path):
    scen = paper_variant(tmp_path / "long.toml", t_final="30.0")
    run = subprocess.Popen(consensus("run", str(scen), "--runs-dir", str(tmp_path), "--run-id", "cc",
                                     "--realtime"),
                           stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, cwd=tmp_path)
    try:
        wait_running(tmp_path / "cc", IDS, alive={"consensus run": run})
        run.send_signal(signal.SIGINT)
        out, err = run.communicate(timeout=30)
    finally:
        if run.poll() is None:
            run.kill()
    assert run.returncode == 130, out + err
    assert "interrupted" in err
    assert pids_with("--run-id", "cc") == [], "orphan processes"


def _stage(run, dig, sender, k, s, z, v=protocol.SCHEMA_VERSION, inc=1, seq=10**9):
    """A stage message in the binary layout of protocol.py, with any field wrong."""
    env = protocol.Envelope(run, dig)
    return protocol.STAGE_HEADER.pack(protocol.STAGE_MAGIC, v, protocol.STAGE_TYPE, env.run_hash, env.digest_bytes,
                                      sender, inc, seq, k, s, len(z)) + struct.pack(f"<{len(z)}d", *z)


def test_bad_messages_are_rejected_counted_and_change_nothing(tmp_path, net, links):
    procs, endpoint = net
    scen = paper_variant(tmp_path / "mid.toml", t_final="20.0")
    spec = load_scenario(scen)
    run, dig = "inject", spec.digest
    start_agents(procs, endpoint, scen, run, monitor=False, realtime=4.0, links=links)
    wait_running(tmp_path, IDS, alive=procs.procs, log=lambda i: procs.log(f"agent-{i}"))
    session, observer = injector(endpoint, links[1]), client(endpoint)  # direct: a peer dialing every listener
    try:
        key2 = keys.z_key(run, 2)  # agents 1 and 3 hear agent 2
        bad = [
            b"\xff\x00 not msgpack",                                  # malformed
            _stage(run, dig, 2, 10**6, 0, [0.5], v=99),               # other schema version
            _stage("other-run", dig, 2, 10**6, 0, [0.5]),             # other run
            _stage(run, "0123456789abcdef", 2, 10**6, 0, [0.5]),      # other scenario digest
            _stage(run, dig, 3, 10**6, 0, [0.5]),                     # the key says 2, the sender 3
            _stage(run, dig, 4, 10**6, 0, [0.5]),                     # the key says 2, the sender 4
            _stage(run, dig, 2, 10**6, 0, [math.nan]),                # NaN
            _stage(run, dig, 2, 10**6, 0, [math.inf]),                # infinite
        ]
        pub = session.declare_publisher(key2)
        wait_matching(pub, key2)  # this session knows that 1 and 3 listen: it sends, it does not drop
        for payload in bad:
            pub.put(payload)
        if not links[1]:  # routed: the router has passed them on to 1 and 3 before the session closes
            wait_routed(session, observer)
        else:  # direct: no such witness; the session stays open until the agents end
            for i in (1, 2, 3, 4):
                procs.wait(f"agent-{i}", 90)
    finally:
        session.close()
        observer.close()
    for i in (1, 2, 3, 4):
        assert procs.wait(f"agent-{i}", 90) == 0, procs.log(f"agent-{i}")
    ref = simulate(spec, dynamics_of(spec))
    for i in spec.ids:
        np.testing.assert_array_equal(np.array(result(tmp_path, i)["final_state"]), ref.states[i][-1])
    expected = {str(Reject.MALFORMED): 1, str(Reject.SCHEMA): 1, str(Reject.RUN): 1, str(Reject.DIGEST): 1,
                str(Reject.SENDER_KEY): 2, str(Reject.NON_FINITE): 2}
    for i in (1, 3):
        assert result(tmp_path, i)["rejected"] == expected, (i, result(tmp_path, i)["rejected"])
        log_i = procs.log(f"agent-{i}")
        assert "rejected a message on consensus/inject/z/2" in log_i and "not a stage message" in log_i
        assert log_i.count("rejected a message") == len(expected), "each reason is logged once"
    for i in (2, 4):
        assert result(tmp_path, i)["rejected"] == {}


def test_agent_with_another_scenario_is_ignored_and_named_at_the_barrier(tmp_path, net, links):
    """Without authentication a token can be forged: a foreign digest never counts, and is named."""
    procs, endpoint = net
    a = paper_variant(tmp_path / "a.toml", t_final="5.0")
    b = paper_variant(tmp_path / "b.toml", t_final="6.0")
    start_agents(procs, endpoint, a, "mixed", ids=(1, 2, 3), monitor=False, barrier_timeout=8.0, links=links)
    start_agents(procs, endpoint, b, "mixed", ids=(4,), monitor=False, barrier_timeout=8.0, links=links)
    for i in (1, 2, 3, 4):
        assert procs.wait(f"agent-{i}", 60) == 3, procs.log(f"agent-{i}")
    digest_a, digest_b = load_scenario(a).digest, load_scenario(b).digest
    for i in (3, 4):  # neighbours of each other: each names the other's digest
        r = result(tmp_path, i)
        other = 4 if i == 3 else 3
        mine, theirs = (digest_a, digest_b) if i == 3 else (digest_b, digest_a)
        assert r["fault"] in ("barrier timeout", "aborted"), r  # itself, or a neighbour that gave up first
        assert f"agent {other} runs scenario digest {theirs}, this agent has {mine}" in r["error"], r["error"]
        assert "same scenario file" in r["error"]


def test_barrier_times_out_naming_the_missing_agents(tmp_path, net):
    procs, endpoint = net
    scen = paper_variant(tmp_path / "s.toml", t_final="5.0")
    start_agents(procs, endpoint, scen, "alone", ids=(1, 2), barrier_timeout=5.0)
    for i in (1, 2):
        assert procs.wait(f"agent-{i}", 60) == 3
        r = result(tmp_path, i)
        err = r["error"]
        # agents 3 and 4 never came; whichever of 1 and 2 gives up first tells the other, which stops too
        if r["fault"] == "barrier timeout":
            assert err.startswith(f"agent {i}: start barrier timed out after 5 s"), err
        else:
            assert (r["fault"], r["culprit"]) == ("aborted", 3 - i) and "gave up at the start barrier" in err, r
        assert "3, 4] are not present" in err and "the monitor is not present" in err, err
    assert {result(tmp_path, i)["fault"] for i in (1, 2)} >= {"barrier timeout"}, "one of them timed out itself"


def test_dead_monitor_does_not_stop_the_agents(tmp_path, net):
    procs, endpoint = net
    scen = paper_variant(tmp_path / "mid.toml", t_final="20.0")
    procs.start("monitor", monitor_cmd(scen, "nomon", endpoint, "nomon.rrd"))
    start_agents(procs, endpoint, scen, "nomon", realtime=4.0)
    under_way(procs, endpoint, tmp_path, scen, "nomon")
    os.kill(procs.procs["monitor"].pid, signal.SIGKILL)
    for i in (1, 2, 3, 4):
        assert procs.wait(f"agent-{i}", 90) == 0, procs.log(f"agent-{i}")
        assert "the monitor left" in procs.log(f"agent-{i}")
        assert result(tmp_path, i)["status"] == "done"


def test_refused_scenario_starts_nothing(tmp_path):
    proc = subprocess.run(consensus("run", str(Path(__file__).parent.parent / "scenarios" / "paper-as-printed.toml"),
                                    "--runs-dir", str(tmp_path)),
                          capture_output=True, text=True, timeout=60, cwd=tmp_path)
    assert proc.returncode == 2
    assert "agent 3" in proc.stderr and "regulator equations" in proc.stderr and "zero at s = 0" in proc.stderr
    assert not any(tmp_path.iterdir()), "nothing was started or written"
