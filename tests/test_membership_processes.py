"""Open membership with real agent processes over Zenoh: leaves, crashes and joins, and exact numbers.

Oracles computed here from the scenario's matrices: each agent's entry value y_i(0) = C_i x_i(0)
(a joiner enters with its own output, its plant starting at x0 then), and the averages of the
survivors of each connected component. The in-process reference replays each run's membership,
edge by edge, from the agents' result files (membership.plan_from_records), and must equal the
processes' final states bit for bit.
"""
from __future__ import annotations

import json
import os
import re
import signal
import subprocess
from pathlib import Path

import numpy as np
import pytest

from agent_runtime.contract import keys, protocol
from agent_runtime.contract.protocol import EventKind, MemberKind
from agent_runtime.contract.run_folder import AgentProcesses, RunFolder
from agent_runtime.core.agent_designs import dynamics_of
from agent_runtime.core.membership import plan_from_records
from agent_runtime.core.network import simulate
from agent_runtime.core.scenario import load_scenario
from tests.procs import SCENARIOS, Watch, agent_cmd, client, consensus, result, wait_for, wait_running
from viewer.readback import read_table

#: |y_i(T) - target| at the end (the issue's bound); membership-ring runs 30 s so that agent 5 (an undamped
#: oscillator under its tracking loop, the slowest to settle) gets there after a change at t of about 4.
#: The exact check is the sum (sum_is_kept); a rejoin at t of about 11 gets ten times this bound.
CONVERGED = 1e-6

pytestmark = [pytest.mark.processes, pytest.mark.timeout(300)]

RING = SCENARIOS / "membership-ring.toml"
SPLIT = SCENARIOS / "membership.toml"


def entry(spec, i) -> float:
    a = spec.agent(i)
    return float((np.asarray(a.plant.C) @ np.asarray(a.x0))[0])


def launch(tmp_path: Path, scenario: Path, run_id: str, *extra: str) -> subprocess.Popen:
    return subprocess.Popen(consensus("run", str(scenario), "--runs-dir", str(tmp_path), "--run-id", run_id, *extra),
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, cwd=tmp_path,
                            start_new_session=True)


def launch_ring_running(tmp_path: Path, run_id: str):
    """`consensus run` of the ring at 4x real time, returned once every agent has reported step UNDER_WAY
    (watched with the launcher's certificate from the run's own bundle)."""
    spec = load_scenario(RING)
    run = launch(tmp_path, RING, run_id, "--realtime-factor", "4")
    folder = tmp_path / run_id
    alive = {"consensus run": run}
    wait_running(folder, spec.ids, alive=alive)
    with Watch.secure(spec, run_id, folder / "secure") as watch:
        watch.wait_under_way(alive=alive)
    return spec, run, folder


def finish(run: subprocess.Popen, timeout: float = 240.0) -> tuple[int, str]:
    try:
        out, err = run.communicate(timeout=timeout)
    finally:
        if run.poll() is None:
            os.killpg(run.pid, signal.SIGKILL)
    return run.returncode, out + err


def sum_is_kept(spec, folder: Path, survivors) -> None:
    """The exact part of the theory: the survivors' sum of z is the sum of their own entry values."""
    total = sum(result(folder, i)["final_z"][0] for i in survivors)
    expected = sum(entry(spec, i) for i in survivors)
    assert abs(total - expected) < 1e-12 * len(survivors) * max(1.0, abs(expected)) * 100, (total, expected)


def replay_matches(spec, folder: Path, ids) -> None:
    records = {}
    for i in spec.ids:
        try:
            records[i] = json.loads(RunFolder.at(folder).agent_result(i).read_text()).get("membership")
        except OSError:
            records[i] = None
    ref = simulate(spec, dynamics_of(spec), plan=plan_from_records(spec, records))
    for i in ids:
        np.testing.assert_array_equal(np.array(result(folder, i)["final_state"]), ref.final_states[i],
                                      err_msg=f"agent {i}")


def test_a_crash_leaves_five_that_reach_their_own_average(tmp_path):
    spec, run, folder = launch_ring_running(tmp_path, "crash")
    pid = AgentProcesses.read(RunFolder.at(folder).agents, folder.name).agents[4].pid
    os.kill(pid, signal.SIGKILL)
    code, out = finish(run)
    assert code == 0, out
    survivors = [1, 2, 3, 5, 6]
    average = np.mean([entry(spec, i) for i in survivors])
    for i in survivors:
        r = result(folder, i)
        assert r["status"] == "done", r
        assert abs(r["final_y"][0] - average) < CONVERGED, (i, r["final_y"], average)
    assert "(identical)" in out and "component [1, 2, 3, 5, 6]" in out, out
    sum_is_kept(spec, folder, survivors)
    replay_matches(spec, folder, survivors)


def test_a_scheduled_leave_splits_the_graph_and_each_part_reaches_its_own_average(tmp_path):
    spec = load_scenario(SPLIT)
    code, out = finish(launch(tmp_path, SPLIT, "split"))
    assert code == 0, out
    folder = tmp_path / "split"
    left = np.mean([entry(spec, 1), entry(spec, 2)])
    right = np.mean([entry(spec, i) for i in (4, 5, 6)])  # 6 joined at t = 4 with its own output
    for i, target in ((1, left), (2, left), (4, right), (5, right), (6, right)):
        assert abs(result(folder, i)["final_y"][0] - target) < 1e-6, (i, target)
    assert result(folder, 3)["status"] == "left"
    assert "component [1, 2]" in out and "component [4, 5, 6]" in out and "(identical)" in out, out
    summary = json.loads(RunFolder.at(folder).monitor_summary.read_text())
    assert summary["complete"], summary
    assert sorted(c["members"] for c in summary["components"]) == [[1, 2], [4, 5, 6]]
    assert any("agent 3 left" in e for e in summary["membership"]), summary["membership"]
    assert any("agent 6 joined at t = 4" in e for e in summary["membership"]), summary["membership"]
    replay_matches(spec, folder, [1, 2, 3, 4, 5, 6])
    # the recording itself: every step of each agent's membership, the steps around the leave and the join too
    table = read_table(tmp_path / "split.rrd").table
    steps = {i: set(np.round(table["t"][table["agent"] == i] / spec.h).astype(int).tolist()) for i in spec.ids}
    for i in spec.ids:
        rec = result(folder, i)["membership"]
        first, last = rec["first"], rec["last"]  # the steps it computed (a leaver's last one included)
        assert steps[i] == set(range(first, last + 1)), (i, first, last, sorted(set(range(first, last + 1)) - steps[i]))
        assert len(steps[i]) == summary["rows"][str(i)], (i, summary["rows"])


def test_consensus_leave_announces_the_last_step(tmp_path):
    spec, run, folder = launch_ring_running(tmp_path, "leave")
    proc = subprocess.run(consensus("leave", "leave", "--id", "2", "--runs-dir", str(tmp_path)), capture_output=True,
                          text=True, timeout=30)
    assert proc.returncode == 0, proc.stderr
    code, out = finish(run)
    assert code == 0, out
    r2 = result(folder, 2)
    assert r2["status"] == "left" and r2["membership"]["last"] < spec.n_steps, r2
    survivors = [1, 3, 4, 5, 6]
    average = np.mean([entry(spec, i) for i in survivors])
    for i in survivors:
        assert abs(result(folder, i)["final_y"][0] - average) < CONVERGED
    sum_is_kept(spec, folder, survivors)
    replay_matches(spec, folder, [1, 2, 3, 4, 5, 6])


def test_a_late_joiner_enters_with_its_own_output_and_the_average_includes_it(tmp_path, net):
    procs, endpoint = net
    scen = tmp_path / "late.toml"
    scen.write_text(RING.read_text().replace("x0 = [3.0]", "x0 = [3.0]\njoin_at = 10.0"))
    spec = load_scenario(scen, t_final=35.0)
    # at the wall clock's pace, 25 s after the join to agree. The joiner's process starts with the others and
    # waits for the run to come near its step 1000: started only once they stepped, its start and design
    # (an exec'd design worker) came too late at load 11 in two pytest workers, by 114 steps with join_at = 5 s
    # and by 27 with 10 s, and it then joined by handshake where it was offered, not as scheduled
    flags = dict(monitor=False, realtime=1.0, t_final=35.0)
    first = (1, 2, 3, 4, 5)
    for i in first:  # the run starts without its scheduled joiner: the barrier waits for these five only
        procs.start(f"agent-{i}", agent_cmd(scen, i, "late", endpoint, **flags))
    procs.start("agent-6", agent_cmd(scen, 6, "late", endpoint, **flags))
    wait_running(tmp_path, first, alive=procs.procs, log=lambda i: procs.log(f"agent-{i}"))
    for i in spec.ids:
        assert procs.wait(f"agent-{i}", 200) == 0, procs.log(f"agent-{i}")
    assert spec.window(6)[0] == 1000 and result(tmp_path, 6)["membership"]["first"] == 1000  # as scheduled
    average = np.mean([entry(spec, i) for i in spec.ids])
    for i in spec.ids:
        assert abs(result(tmp_path, i)["final_y"][0] - average) < CONVERGED, (i, result(tmp_path, i)["final_y"])
    sum_is_kept(spec, tmp_path, spec.ids)
    replay_matches(spec, tmp_path, list(spec.ids))


def test_a_killed_agent_restarted_rejoins_by_handshake(tmp_path, net):
    procs, endpoint = net
    # 60 s of simulated time: the restart (a new process, its design, its handshake) takes seconds of
    # wall time, more under load; whenever it rejoins, it gets the 19 s it needs to agree again
    spec = load_scenario(RING, t_final=60.0)
    flags = dict(monitor=False, realtime=2.0, t_final=60.0, insecure_rejoin=True)  # plain TCP: the rejoin opted in
    for i in spec.ids:
        procs.start(f"agent-{i}", agent_cmd(RING, i, "rejoin", endpoint, **flags))
    wait_running(tmp_path, spec.ids, alive=procs.procs, log=lambda i: procs.log(f"agent-{i}"))
    with Watch(spec, "rejoin", endpoint) as watch:
        watch.wait_under_way(alive=procs.procs)
        os.kill(procs.procs["agent-6"].pid, signal.SIGKILL)
        for i in (1, 5):  # its ring neighbours have dropped its first life before the second one starts
            watch.wait_event(lambda e, i=i: e.sender == i and e.kind == EventKind.LEFT and e.neighbour == 6,
                             f"agent {i} saying that agent 6 left")
    RunFolder.at(tmp_path).agent_result(6).unlink()
    procs.start("agent-6-again", agent_cmd(RING, 6, "rejoin", endpoint, **flags))
    for i in (1, 2, 3, 4, 5):
        assert procs.wait(f"agent-{i}", 200) == 0, procs.log(f"agent-{i}")
    assert procs.wait("agent-6-again", 60) == 0, procs.log("agent-6-again")
    r6 = result(tmp_path, 6)
    assert r6["membership"]["joined"] and r6["membership"]["first"] > 0, r6["membership"]
    assert (spec.n_steps - r6["membership"]["first"]) * spec.h >= 19.0, \
        f"rejoined too late to agree: {r6['membership']}"
    for i in (1, 5):  # its ring neighbours record two lives of their edge with 6
        assert len(result(tmp_path, i)["membership"]["edges"]["6"]) == 2, result(tmp_path, i)["membership"]
    average = np.mean([entry(spec, i) for i in spec.ids])  # it entered with its own output again
    sum_is_kept(spec, tmp_path, spec.ids)  # exact: its first life's flows left every neighbour's z
    for i in spec.ids:  # 19 s or more to agree again
        assert abs(result(tmp_path, i)["final_y"][0] - average) < 10 * CONVERGED, (i, result(tmp_path, i)["final_y"])
    # the reference replays both lives of agent 6, the first one (it left no record) inferred from its neighbours'
    # books: the survivors' states bit for bit
    replay_matches(spec, tmp_path, spec.ids)


def test_an_agent_dropped_as_silent_and_restarted_gets_a_second_life_of_each_edge(tmp_path, net):
    procs, endpoint = net
    spec = load_scenario(RING, t_final=60.0)
    # stage timeout 2 s: its neighbours drop the stopped agent long before its session's lease (10 s) ends
    flags = dict(monitor=False, realtime=2.0, t_final=60.0, insecure_rejoin=True, stage_timeout=2.0)
    for i in spec.ids:
        procs.start(f"agent-{i}", agent_cmd(RING, i, "redrop", endpoint, **flags))
    wait_running(tmp_path, spec.ids, alive=procs.procs, log=lambda i: procs.log(f"agent-{i}"))
    with Watch(spec, "redrop", endpoint) as watch:
        watch.wait_under_way(alive=procs.procs)
        os.kill(procs.procs["agent-6"].pid, signal.SIGSTOP)
        try:
            for i in (1, 5):  # its ring neighbours drop it: silent for the stage timeout
                watch.wait_event(lambda e, i=i: e.sender == i and e.kind == EventKind.LEFT and e.neighbour == 6,
                                 f"agent {i} saying that agent 6 left")
        finally:
            os.kill(procs.procs["agent-6"].pid, signal.SIGCONT)
    assert procs.wait("agent-6", 60) != 0, procs.log("agent-6")  # it reads the drop and stops, with an abort
    r6 = result(tmp_path, 6)
    assert (r6["status"], r6["fault"]) == ("fault", "dropped"), r6
    RunFolder.at(tmp_path).agent_result(6).unlink()
    procs.start("agent-6-again", agent_cmd(RING, 6, "redrop", endpoint, **flags))
    for i in (1, 2, 3, 4, 5):
        assert procs.wait(f"agent-{i}", 200) == 0, procs.log(f"agent-{i}")
    assert procs.wait("agent-6-again", 60) == 0, procs.log("agent-6-again")
    r6 = result(tmp_path, 6)
    assert r6["membership"]["joined"] and r6["status"] == "done", r6
    for i in (1, 5):  # the first life's abort does not end the second life: two lives, the last one to the end
        lives = result(tmp_path, i)["membership"]["edges"]["6"]
        # (the second one from the step this neighbour offered: the joiner entered at the first offer it took)
        assert len(lives) == 2 and lives[1][0] >= r6["membership"]["first"] and lives[1][2] is None, lives
    sum_is_kept(spec, tmp_path, spec.ids)  # exact: the first life's flows left every neighbour's z
    average = np.mean([entry(spec, i) for i in spec.ids])
    for i in spec.ids:
        assert abs(result(tmp_path, i)["final_y"][0] - average) < 10 * CONVERGED, (i, result(tmp_path, i)["final_y"])
    replay_matches(spec, tmp_path, spec.ids)  # both lives of agent 6 replayed (its first one's record removed)


def test_continue_on_a_directed_graph_is_refused_before_anything_starts(tmp_path):
    scen = tmp_path / "directed.toml"
    text = re.sub(r"\nundirected = .*", '\npreset = "directed_ring"', RING.read_text())
    assert 'preset = "directed_ring"' in text
    scen.write_text(text)
    proc = subprocess.run(consensus("run", str(scen), "--runs-dir", str(tmp_path / "runs")), capture_output=True,
                          text=True, timeout=60)
    assert proc.returncode == 2, proc.stdout + proc.stderr
    assert '"continue" needs undirected graphs' in proc.stderr and "Traceback" not in proc.stderr
    assert not (tmp_path / "runs").exists()


def test_a_fake_let_in_by_allow_insecure_rejoin_is_named_by_the_verdict_not_a_crash(tmp_path, net):
    """`consensus run --insecure --allow-insecure-rejoin`, then `consensus leave` of agent 1, then a process
    that is not agent 1 joins on its key, answers the offers and sends z = 100 for 30 steps.  The run says
    at the start what the opt-in risks; the verdict replays that life as agent 1's (inferred from the
    neighbours' books) and says the numbers differ (it used to crash with KeyError: 1)."""
    procs, endpoint = net
    spec = load_scenario(RING)
    run = launch(tmp_path, RING, "fakein", "--insecure", "--allow-insecure-rejoin", "--connect", endpoint,
                 "--agent-mode", "client", "--realtime-factor", "2")  # z/<i> through the router, where the fake is
    folder = tmp_path / "fakein"
    alive = {"consensus run": run}
    env = protocol.Envelope("fakein", spec.digest)
    fake = protocol.Writer(env, protocol.Origin.new(1))
    offered: list[int] = []
    session = client(endpoint)

    def answer(sample) -> None:
        j = keys.key_agent(str(sample.key_expr))
        try:
            msg = protocol.decode_z(sample.payload.to_bytes(), env, key_sender=j, m=1)
        except Exception:
            return
        if isinstance(msg, protocol.MemberMessage) and msg.kind is MemberKind.OFFER and msg.target == 1:
            session.put(keys.z_key("fakein", 1), fake.member(MemberKind.ANSWER, msg.step, j, stage=1))
            offered.append(msg.step)

    subs = [session.declare_subscriber(keys.z_key("fakein", j), answer) for j in (2, 6)]
    try:
        wait_running(folder, spec.ids, alive=alive)
        with Watch(spec, "fakein", endpoint) as watch:
            watch.wait_under_way(alive=alive)
            leave = subprocess.run(consensus("leave", "fakein", "--id", "1", "--runs-dir", str(tmp_path)),
                                   capture_output=True, text=True, timeout=30)
            assert leave.returncode == 0, leave.stderr
            for i in (2, 6):
                watch.wait_event(lambda e, i=i: e.sender == i and e.kind == EventKind.LEFT and e.neighbour == 1,
                                 f"agent {i} saying that agent 1 left", alive=alive)
            wait_for(lambda: session.put(keys.z_key("fakein", 1), fake.member(MemberKind.JOIN, protocol.HELLO_STEP, 1))
                     or offered, "an offer to the fake", 60, period=0.1, alive=alive)
            start = min(offered)

            def values() -> bool:  # z = 100 for 30 steps from the first offer, until both neighbours are past them
                for k in range(start, start + 30):
                    for s in range(4):
                        session.put(keys.z_key("fakein", 1), fake.stage(k, s, [100.0]))
                return all(watch.step(i) >= start + 30 for i in (2, 6))
            wait_for(values, "agents 2 and 6 past the fake's 30 steps", 120, period=0.2, alive=alive)
        code, out = finish(run)
    finally:
        for sub in subs:
            sub.undeclare()
        session.close()
    assert code == 1, out
    assert "Traceback" not in out and "KeyError" not in out, out
    assert "--allow-insecure-rejoin on plain TCP: any process that reaches the router can rejoin" in out, out
    assert re.search(r"in-process reference: largest state deviation \S+ \(DIFFERS\)", out), out
    for i in (2, 6):  # both took the fake in: a second life of their edge with agent 1
        assert len(result(folder, i)["membership"]["edges"]["1"]) == 2, result(folder, i)["membership"]
