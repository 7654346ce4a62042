"""Timing async for real: agent processes on their own clocks over Zenoh, injected loss and delay, the .rrd read back.

The oracles are computed here, apart from the code under test: the target from the scenario's
matrices and weights alone (sum w_i C_i x_i(0) / sum w_i), the sum after the flush with
``math.fsum``, the trajectories replayed from the agents' step logs (``replay_network``), every
row of the recording against those logs, and the losses against the fates the fault seed gives.
"""
from __future__ import annotations

import json
import math
import os
import signal
import subprocess
import time
import tomllib
from dataclasses import replace
from pathlib import Path
from types import SimpleNamespace

import numpy as np
import pytest

from agent_runtime import api
from agent_runtime.contract import keys, protocol
from agent_runtime.contract.async_log import read_async_log
from agent_runtime.contract.async_wire import encode_flow
from agent_runtime.contract.run_folder import AgentProcesses, RunFolder
from agent_runtime.core.agent_designs import dynamics_of
from agent_runtime.core.async_faults import Fate, FaultSpec, LinkFaults, clock_rate
from agent_runtime.core.async_flows import FlowMessage
from agent_runtime.core.async_network import async_setups, initial_states
from agent_runtime.core.async_replay import replay_network, same_bits
from agent_runtime.core.scenario import load_scenario
from tests.procs import ROOT, Procs, consensus, free_port, injector, wait_for
from viewer.readback import read_trajectories

pytestmark = [pytest.mark.processes, pytest.mark.timeout(300)]

SMALL = ROOT / "tests" / "data" / "async-small.toml"
T_FINAL = "20"  # the simulator reaches |e| ~ 1e-9 here under these faults; 1e-6 leaves room for a loaded machine
FAULTS = ("--loss", "0.2", "--delay-ms", "0:20", "--clock-drift", "0.01")
CRASH_GRACE = 2.0  # s of silence after which the crash test's survivors take a vanished neighbour as departed
SPEED = ("--realtime-factor", "1")  # at 2 a machine at load 10 left steps seconds late (|e| 5e-5 at T = 20)


def independent_target(path: Path, members=None) -> float:
    """sum w_i C_i x_i(0) / sum w_i from the file's tables and the scenario's drawn x0 (y_i(0) = C_i x_i(0))."""
    spec = load_scenario(path)
    raw = tomllib.loads(path.read_text())
    w = dict(zip([a["id"] for a in raw["agents"]], raw["weights"]))
    members = members or [a.id for a in spec.agents]
    y0 = {a.id: float((np.asarray(a.plant.C) @ np.asarray(a.x0)).item()) for a in spec.agents}
    return math.fsum(w[i] * y0[i] for i in members) / math.fsum(w[i] for i in members), w, y0


def run(tmp: Path, run_id: str, scenario: Path, *extra: str, timeout: float = 240) -> subprocess.CompletedProcess:
    return subprocess.run(consensus("run", str(scenario), "--t-final", T_FINAL, *SPEED, "--runs-dir", str(tmp),
                                    "--run-id", run_id, "--out", str(tmp / f"{run_id}.rrd"), *extra),
                          capture_output=True, text=True, timeout=timeout, cwd=tmp)


@pytest.fixture(scope="module", params=[(3, "cli"), (8, "api")], ids=["seed3-cli", "seed8-api"])
def lossy_run(request, tmp_path_factory):
    """The small async scenario under loss, delay and clock drift, once per fault seed: by `consensus run`, and by
    ``api.run`` (the same launcher and checks, from Python); what it printed, and the API's report."""
    seed, entry = request.param
    tmp = tmp_path_factory.mktemp(f"async-{seed}")
    report = None
    if entry == "cli":
        proc = run(tmp, "lossy", SMALL, *FAULTS, "--fault-seed", str(seed))
        out = SimpleNamespace(returncode=proc.returncode, stdout=proc.stdout + proc.stderr)
    else:
        report = api.run(SMALL, runs_dir=tmp, run_id="lossy", out=tmp / "lossy.rrd", t_final=float(T_FINAL),
                         realtime=float(SPEED[1]), loss=0.2, delay_ms="0:20", clock_drift=0.01, fault_seed=seed)
        out = SimpleNamespace(returncode=report.exit_code, stdout=report.summary)
    return tmp, RunFolder(tmp, "lossy"), out, seed, report


def test_an_async_run_reaches_the_target_of_its_initial_outputs_with_its_sum_exact(lossy_run):
    tmp, folder, proc, seed, report = lossy_run
    assert proc.returncode == 0, proc.stdout
    if report is not None:  # the API's verdict: the async checks, each passed
        assert report.ok and [c.kind for c in report.verdict.checks if c.kind in ("flows", "replay")] == [
            "flows", "replay"], report.summary
        assert all(c.passed for c in report.verdict.checks), [(c.kind, c.failures) for c in report.verdict.checks]
        assert report.recording == tmp / "lossy.rrd" and report.recording.exists()
    target, w, y0 = independent_target(SMALL)
    results = {i: json.loads(folder.agent_result(i).read_text()) for i in w}
    for i, r in results.items():
        assert r["status"] == "done", r
        assert abs(r["final_y"][0] - target) <= 1e-6, f"agent {i}: y(T) = {r['final_y']}, target {target}"
        assert r["asynchronous"]["flushed"] and r["asynchronous"]["unflushed"] == {}
        assert sum(r["rejected"].values()) == 0 and r["conflicts"] == []
    start = math.fsum(w[i] * y0[i] for i in w)
    end = math.fsum(w[i] * results[i]["final_z"][0] for i in w)
    assert abs(end - start) / math.fsum(abs(w[i] * y0[i]) for i in w) <= 1e-12
    assert "bit-identical" in proc.stdout and "timing async" in proc.stdout


def test_every_trajectory_replays_bit_for_bit_from_the_step_logs(lossy_run):
    tmp, folder, proc, seed, _ = lossy_run
    spec = load_scenario(SMALL, t_final=float(T_FINAL))
    logs = {i: read_async_log(folder.async_log(i)) for i in spec.ids}
    dyn = dynamics_of(spec)
    setups = {i: replace(s, incarnation=logs[i].incarnation) for i, s in async_setups(spec, dyn).items()}
    replayed = replay_network(setups, initial_states(spec, dyn), {i: lg.record for i, lg in logs.items()})
    for i in spec.ids:
        assert logs[i].states.shape[0] == spec.n_steps_of(i) + 1 and not logs[i].torn
        assert same_bits(replayed[i].states, logs[i].states), f"agent {i}"
        final = json.loads(folder.agent_result(i).read_text())
        assert final["final_z"] == list(replayed[i].final_z)
        # every neighbour value it used was a real message of its sender, some of them late or superseded
        assert any(u for u in logs[i].record.steps)


def test_the_recording_holds_every_step_of_every_agent_at_its_own_times(lossy_run):
    tmp, folder, proc, seed, _ = lossy_run
    spec = load_scenario(SMALL, t_final=float(T_FINAL))
    tab = read_trajectories(str(tmp / "lossy.rrd"))
    for i in spec.ids:
        rows = tab["agent"] == i
        n, h = spec.n_steps_of(i), spec.h_of(i)
        assert rows.sum() == n + 1, f"agent {i}: {rows.sum()} rows, expected {n + 1} (its own steps)"
        np.testing.assert_allclose(tab["t"][rows], np.arange(n + 1) * h, rtol=0, atol=1e-9)
        z_logged = read_async_log(folder.async_log(i)).states[:, -1]
        np.testing.assert_array_equal(tab["z"][rows], z_logged)  # the rows are what the agent computed


def test_the_losses_are_the_fates_the_fault_seed_gives_and_the_counters_add_up(lossy_run):
    tmp, folder, proc, seed, _ = lossy_run
    spec = load_scenario(SMALL, t_final=float(T_FINAL))
    f = FaultSpec(loss=0.2, delay_ms=(0.0, 20.0), clock_drift=0.01, fault_seed=seed)
    total = {"sent": 0, "lost": 0}
    superseded = 0
    for i in spec.ids:
        a = json.loads(folder.agent_result(i).read_text())["asynchronous"]
        n, h = spec.n_steps_of(i), spec.h_of(i)
        assert a["rate"] == clock_rate(f, i) and a["rate"] != 1.0
        for j, link in a["links"].items():
            fates = [LinkFaults(f, i, int(j)).fate(k * h, k)[0] for k in range(n + 1)]
            assert link["sent"] == n + 1, f"link {i}->{j}"
            assert link.get("lost", 0) == fates.count(Fate.LOST), f"link {i}->{j}"
            assert link.get("delayed", 0) == fates.count(Fate.SENT)  # every delivered copy waited in [0, 20] ms
            total["sent"] += link["sent"] + link.get("resent sent", 0)
            total["lost"] += link.get("lost", 0) + link.get("resent lost", 0)
        c = a["counters"]
        assert c["sent"] == sum(x["sent"] + x.get("resent sent", 0) for x in a["links"].values())
        assert c["new"] > 0
        # copies overtake each other only from a neighbour that steps faster than the largest delay (20 ms):
        # agent 5 hears only agents 1 and 4 (h = 0.02), so it may see no reordering at all
        if any(spec.h_of(j) < 0.020 for j in map(int, a["links"])):
            assert c.get("superseded", 0) > 0, f"agent {i}: no reordering seen, {c}"
        superseded += c.get("superseded", 0)
        assert c["undelivered"] == 0
    assert 0.15 < total["lost"] / total["sent"] < 0.25
    assert superseded > 100  # reordering really happened on the wire
    assert f"{total['sent']} sent, {total['lost']} lost" in proc.stdout


def _steps_logged(folder: RunFolder, agent: int) -> int:
    try:
        return read_async_log(folder.async_log(agent)).states.shape[0] - 1
    except Exception:  # not there yet, or its header not written yet
        return -1


def _wait_for(what: str, cond, proc: subprocess.Popen, timeout: float = 120.0) -> None:
    """Until ``cond()`` (a file the run writes); fails if the run ends first or it never comes."""
    wait_for(cond, what, timeout, alive={"the run": proc})


def _continue_scenario(tmp_path: Path) -> Path:
    scenario = tmp_path / "async-continue.toml"
    scenario.write_text(SMALL.read_text().replace('timing = "async"', 'timing = "async"\non_departure = "continue"', 1))
    return scenario


def _signal_agent_3(tmp_path: Path, scenario: Path, run_id: str, signum: int, *extra: str) -> tuple[int, str]:
    """`consensus run` of ``scenario`` under the faults; ``signum`` to agent 3 at its step 400 (t = 2 s)."""
    folder = RunFolder(tmp_path, run_id)
    proc = subprocess.Popen(consensus("run", str(scenario), "--t-final", T_FINAL, *SPEED, *FAULTS, "--fault-seed",
                                      "5", *extra, "--runs-dir", str(tmp_path), "--run-id", run_id,
                                      "--out", str(tmp_path / f"{run_id}.rrd")),
                            stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True, cwd=tmp_path)
    try:
        _wait_for("agent 3's step 400 (t = 2 s)", lambda: _steps_logged(folder, 3) >= 400, proc)
        os.kill(AgentProcesses.read(folder.agents, run_id).agents[3].pid, signum)
        out, _ = proc.communicate(timeout=240)
    finally:
        if proc.poll() is None:
            proc.kill()
    return proc.returncode, out


def test_a_crash_with_continue_leaves_the_survivors_at_their_own_average(tmp_path):
    scenario = _continue_scenario(tmp_path)
    folder = RunFolder(tmp_path, "crash")
    # a crash and a cut look the same to a receiver (its token vanishes, it falls silent): a short grace
    # makes the survivors take the silence as a departure well before the end (the default outlasts a 20 s cut);
    # SIGKILL is a crash: no last word, its token vanishes with its session
    code, out = _signal_agent_3(tmp_path, scenario, "crash", signal.SIGKILL, "--silence-grace", str(CRASH_GRACE))
    assert code == 0, out
    survivors = [1, 2, 4, 5]
    target, w, y0 = independent_target(scenario, survivors)
    results = {i: json.loads(folder.agent_result(i).read_text()) for i in survivors}
    for i, r in results.items():
        assert r["status"] == "done"
        assert abs(r["final_y"][0] - target) <= 1e-6, f"agent {i}: y(T) = {r['final_y']}, survivors' {target}"
        assert r["asynchronous"]["dropped"] == ([3] if i in (2, 4) else []), f"agent {i}"  # 3's neighbours: 2, 4
        assert r["asynchronous"]["flushed"]
        if i in (2, 4):  # it waited out the grace in silence before it dropped agent 3
            assert r["asynchronous"]["silence"]["longest_of"] == 3
            assert r["asynchronous"]["silence"]["longest_s"] >= CRASH_GRACE
    start = math.fsum(w[i] * y0[i] for i in survivors)
    end = math.fsum(w[i] * results[i]["final_z"][0] for i in survivors)
    assert abs(end - start) / math.fsum(abs(w[i] * y0[i]) for i in survivors) <= 1e-12
    crashed = read_async_log(folder.async_log(3))
    assert 400 <= crashed.states.shape[0] - 1 < 4000  # it stepped, then stopped for good
    assert "bit-identical" in out  # the survivors' and the crashed agent's logs replay, whatever it held


def test_a_sigterm_in_async_is_a_leave_its_neighbours_act_on_at_once_and_the_survivors_stay_exact(tmp_path):
    """SIGTERM is the agent's own word (an abort of kind "stopped"): its neighbours drop the edge at once,
    long before the default silence grace (60 s, beyond this 20 s run) could count a silence as a departure."""
    scenario = _continue_scenario(tmp_path)
    folder = RunFolder(tmp_path, "leave")
    code, out = _signal_agent_3(tmp_path, scenario, "leave", signal.SIGTERM)
    assert code == 0, out  # on_departure = "continue": the survivors' run is a whole run
    leaver = json.loads(folder.agent_result(3).read_text())
    assert leaver["status"] == "stopped" and "SIGTERM" in leaver["error"], leaver
    survivors = [1, 2, 4, 5]
    target, w, y0 = independent_target(scenario, survivors)
    results = {i: json.loads(folder.agent_result(i).read_text()) for i in survivors}
    for i, r in results.items():
        a = r["asynchronous"]
        assert r["status"] == "done" and a["flushed"], (i, r)
        assert a["dropped"] == ([3] if i in (2, 4) else []), f"agent {i}: {a['dropped']}"  # 3's neighbours
        assert abs(r["final_y"][0] - target) <= 1e-6, f"agent {i}: y(T) = {r['final_y']}, survivors' {target}"
        assert a["silence"]["grace_s"] == 60.0  # the default: no silence could have dropped agent 3 by T
    for i in (2, 4):
        assert f"agent {i} dropped neighbour 3" in folder.agent_log(i).read_text(errors="replace")
        assert "it stopped (stopped)" in folder.agent_log(i).read_text(errors="replace")
    start = math.fsum(w[i] * y0[i] for i in survivors)
    end = math.fsum(w[i] * results[i]["final_z"][0] for i in survivors)
    assert abs(end - start) / math.fsum(abs(w[i] * y0[i]) for i in survivors) <= 1e-12
    assert "bit-identical" in out


def test_a_sigterm_in_async_with_on_departure_stop_stops_every_agent_naming_the_one_that_left(tmp_path):
    folder = RunFolder(tmp_path, "stop")
    code, out = _signal_agent_3(tmp_path, SMALL, "stop", signal.SIGTERM)  # the file's policy: stop
    assert code == 1, out
    results = {i: json.loads(folder.agent_result(i).read_text()) for i in (1, 2, 3, 4, 5)}
    assert results[3]["status"] == "stopped" and "SIGTERM" in results[3]["error"], results[3]
    for i, other in ((2, 4), (4, 2)):  # its neighbours stop on its word, or on the other's that relays it
        r = results[i]
        assert r["status"] == "fault" and r["fault"] == "aborted" and r["culprit"] in (3, other), (i, r)
        assert "agent 3" in r["error"] and 'on_departure = "stop"' in r["error"], r["error"]
    assert 3 in (results[2]["culprit"], results[4]["culprit"])  # the first to stop heard it from agent 3 itself
    for i, theirs in ((1, (2, 5)), (5, (4, 1))):  # the rest stop on the next word: no one runs on in a torn network
        assert results[i]["status"] == "fault" and results[i]["culprit"] in theirs, (i, results[i])
    assert "agent 3" in out


def _membership_scenario(tmp_path: Path) -> Path:
    """The small scenario with agent 5 joining at its t = 2 and agent 3 leaving at its t = 4 (own clocks)."""
    text = _continue_scenario(tmp_path).read_text()
    text = text.replace("id = 3\n", "id = 3\nleave_at = 4.0\n", 1).replace("id = 5\n", "id = 5\njoin_at = 2.0\n", 1)
    scenario = tmp_path / "async-members.toml"
    scenario.write_text(text)
    return scenario


def test_a_scheduled_join_and_leave_keep_the_sum_exact_and_the_finishers_at_their_own_average(tmp_path):
    scenario = _membership_scenario(tmp_path)
    proc = run(tmp_path, "members", scenario, *FAULTS, "--fault-seed", "5")
    out = proc.stdout + proc.stderr
    assert proc.returncode == 0, out
    folder = RunFolder(tmp_path, "members")
    spec = load_scenario(scenario, t_final=float(T_FINAL))
    finishers = [1, 2, 4, 5]
    target, w, y0 = independent_target(scenario, finishers)  # agent 5 enters with its own output C x0
    results = {i: json.loads(folder.agent_result(i).read_text()) for i in spec.ids}
    h3, h5 = spec.h_of(3), spec.h_of(5)
    assert results[3]["status"] == "left" and results[3]["step"] == round(4.0 / h3), results[3]
    for i in finishers:
        r = results[i]
        assert r["status"] == "done", r
        assert abs(r["final_y"][0] - target) <= 1e-6, f"agent {i}: y(T) = {r['final_y']}, its component's {target}"
        assert r["asynchronous"]["flushed"] and r["asynchronous"]["dropped"] == ([3] if i in (2, 4) else [])
    start = math.fsum(w[i] * y0[i] for i in finishers)
    end = math.fsum(w[i] * results[i]["final_z"][0] for i in finishers)
    assert abs(end - start) / math.fsum(abs(w[i] * y0[i]) for i in finishers) <= 1e-12
    # the joiner's life begins at its step 400 from x0, and nobody used a value of it before that
    first5, n5 = round(2.0 / h5), spec.n_steps_of(5)
    log5 = read_async_log(folder.async_log(5))
    assert log5.states.shape[0] == n5 - first5 + 1
    assert log5.states[0, -1] == y0[5]  # z_5 = y_5 = C_5 x_5(0) at its entry
    for i in (1, 4):  # its neighbours
        used = [seq for step in read_async_log(folder.async_log(i)).record.steps for j, _, seq in step if j == 5]
        assert used and min(used) >= first5, f"agent {i} used agent 5's sequence {min(used)} before its entry"
    tab = read_trajectories(str(tmp_path / "members.rrd"))
    for i, (k0, k1) in {3: (0, round(4.0 / h3)), 5: (first5, n5), 1: (0, spec.n_steps_of(1))}.items():
        rows = tab["agent"] == i
        np.testing.assert_allclose(tab["t"][rows], np.arange(k0, k1 + 1) * spec.h_of(i), rtol=0, atol=1e-9)
    assert "bit-identical" in out and "recording" in out and ": complete" in out
    assert "agent 5 joined at t = 2" in out and "agent 3 left at t = 4" in out


def test_a_forged_flow_message_is_a_conflict_naming_its_sender(tmp_path):
    spec = load_scenario(SMALL, t_final=float(T_FINAL))
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    procs = Procs(tmp_path)
    folder = RunFolder(tmp_path, "forged")
    try:
        procs.start_router(endpoint)
        # clients: the stage values travel through the router, where the injector puts its own
        run_proc = procs.start("run", consensus("run", str(SMALL), "--t-final", T_FINAL, *SPEED, "--insecure",
                                                "--connect", endpoint, "--agent-mode", "client", "--no-monitor",
                                                "--runs-dir", str(tmp_path), "--run-id", "forged"))
        _wait_for("agent 1's step 100", lambda: _steps_logged(folder, 1) >= 100, run_proc)
        env = protocol.Envelope("forged", spec.digest)
        writer = protocol.Writer(env, protocol.Origin(2, 2**62))
        h = spec.h_of(2)
        # the same sequence with two values, "from" a life of agent 2 newer than any real one (incarnations are
        # 48-bit): without TLS anyone can put on its key
        forged = [encode_flow(writer, FlowMessage(sender=2, incarnation=2**62, seq=7, t=7 * h, z=(z,), flows=()))
                  for z in (123.0, 456.0)]
        with injector(endpoint) as s:
            key = keys.z_key("forged", 2)

            def found() -> bool:
                return any("sent two different values" in folder.agent_log(i).read_text(errors="replace")
                           for i in (1, 3, 4) if folder.agent_log(i).exists())
            while not found():  # a put from a fresh session may precede its routes: put again until it lands
                assert run_proc.poll() is None, "the run ended before the forged messages arrived"
                for payload in forged:
                    s.put(key, payload)
                time.sleep(0.1)
        assert run_proc.wait(timeout=120) == 1  # the conflict stops the run: it cannot be trusted
        summary = folder.summary.read_text()
        assert "agent 2 sent two different values with sequence 7" in summary
        victims = [json.loads(folder.agent_result(i).read_text()) for i in (1, 3, 4)]
        named = [r for r in victims if r["fault"] == "conflict"]
        assert named and all(r["culprit"] == 2 for r in named)
    finally:
        procs.kill_all()
