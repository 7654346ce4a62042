"""The distributed runtime, for real: agent processes, Zenoh sessions on loopback, the .rrd read back.

Every number checked here crossed process boundaries over Zenoh.  The
in-process reference (itself checked against the matrix exponential in
``test_network.py``) is the oracle for bit-exactness; the average of the
initial outputs, computed here from the scenario's matrices, is the oracle
for convergence.
"""
from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from agent_runtime.contract.run_folder import RunFolder
from agent_runtime.core.agent_designs import design_network
from agent_runtime.core.network import simulate
from agent_runtime.core.scenario import load_scenario
from tests.procs import (SCENARIOS, Procs, agent_cmd, client, consensus, free_port, monitor_cmd, paper_ring,
                         paper_variant, result, wait_present)
from viewer.readback import entity_row_counts, has_blueprint, read_events, read_graph_log, read_trajectories

pytestmark = [pytest.mark.processes, pytest.mark.timeout(240)]

PAPER = SCENARIOS / "paper.toml"


def reference(path: Path, controller: str | None = None):
    spec = load_scenario(path, controller=controller)
    dyn = {i: d for i, (d, _) in design_network(spec).items()}
    return spec, simulate(spec, dyn)


def independent_average(spec) -> float:
    return float(np.mean([(np.asarray(a.plant.C) @ np.asarray(a.x0)).item() for a in spec.agents]))


def check_recording_against_reference(rrd: Path, spec, ref) -> None:
    tab = read_trajectories(str(rrd))
    for n, i in enumerate(spec.ids):
        rows = tab["agent"] == i
        t = tab["t"][rows]
        assert len(t) == spec.n_steps + 1, f"agent {i}: {len(t)} rows in the recording, expected {spec.n_steps + 1}"
        np.testing.assert_allclose(t, ref.t, rtol=0, atol=1e-9)
        for name, arr in (("y", ref.y), ("z", ref.z), ("u", ref.u)):
            dev = np.abs(tab[name][rows] - arr[:, n, 0]).max()
            assert dev <= 1e-12, f"agent {i}: {name} deviates from the in-process reference by {dev:.3e}"


@pytest.fixture(scope="module", params=["state", "output"])
def paper_run(request, tmp_path_factory):
    """`consensus run scenarios/paper.toml` for real, once per controller (ctr:state, ctr:output)."""
    controller = request.param
    tmp = tmp_path_factory.mktemp(f"paper-{controller}")
    rrd = tmp / f"paper-{controller}.rrd"
    proc = subprocess.run(consensus("run", str(PAPER), "--controller", controller, "--runs-dir", str(tmp),
                                    "--run-id", f"t-{controller}", "--out", str(rrd)),
                          capture_output=True, text=True, timeout=200, cwd=tmp)
    assert proc.returncode == 0, proc.stdout + proc.stderr
    spec, ref = reference(PAPER, controller)
    return controller, tmp / f"t-{controller}", rrd, proc.stdout, spec, ref


def test_paper_run_matches_reference_and_reaches_average(paper_run):
    controller, folder, rrd, stdout, spec, ref = paper_run
    avg = independent_average(spec)
    assert spec.schedule.switch_steps(spec.h, spec.n_steps + 1)[1] == (500, 1), "G1/G2 switching is exercised"
    for i in spec.ids:
        r = result(folder, i)
        assert r["status"] == "done"
        assert abs(r["final_y"][0] - avg) < 1e-5, f"agent {i}: y(T) = {r['final_y']} vs Ave(y(0)) = {avg}"
        np.testing.assert_array_equal(np.array(r["final_state"]), ref.states[i][-1])
        assert sum(r["rejected"].values()) == 0
    zsum = sum(result(folder, i)["final_z"][0] for i in spec.ids)
    assert abs(zsum - 4 * avg) < 1e-12, "the sum of z is kept to round-off across processes"
    check_recording_against_reference(rrd, spec, ref)
    assert "identical" in stdout or "agrees" in stdout
    assert "complete" in stdout


def test_paper_recording_holds_every_step_the_graph_and_the_layout(paper_run):
    controller, folder, rrd, stdout, spec, ref = paper_run
    rows = spec.n_steps + 1
    counts = entity_row_counts(str(rrd))
    for i in spec.ids:
        for base in ("outputs", "abstraction", "error", "tracking_error", "input", "log10_abs_error"):
            assert counts.get(f"/{base}/agent_{i}") == rows, (base, i, counts.get(f"/{base}/agent_{i}"))
        has_v = counts.get(f"/simulation_function/agent_{i}/V")
        assert has_v == (rows if controller == "state" else None)
    assert counts.get("/network/max_abs_error") == rows and counts.get("/network/sum_drift") == rows
    tab = read_trajectories(str(rrd))
    avg = independent_average(spec)
    for i in spec.ids:
        e = tab["e"][tab["agent"] == i]
        y = tab["y"][tab["agent"] == i]
        np.testing.assert_allclose(e, y - avg, rtol=0, atol=1e-12)
        assert abs(e[0]) > 0.1 and abs(e[-1]) < 1e-5, "e_i tends to 0"
    graphs = read_graph_log(str(rrd))
    times = [t for t, _, _ in graphs]
    assert times == [5.0 * k for k in range(7)], times  # t = 0 and every switch of the period-5 schedule
    labels = [label for _, label, _ in graphs]
    assert labels == ["G1", "G2"] * 3 + ["G1"]
    g2_edges = sorted((j, i) for j, i, _ in graphs[1][2])
    assert g2_edges == [(1, 4), (2, 1), (3, 2), (4, 3)], "G2: agent 4 hears 1, 3 hears 4, 2 hears 3, 1 hears 2"
    events = [text for _, _, text in read_events(str(rrd))]
    assert sum("switch at step" in t for t in events) == 6
    assert "switch at step 3000: G2 -> G1" in events, "a switch scheduled at t_final is logged as a switch"
    assert not [e for e in counts if e.startswith("/outputs/target")], "closed membership: the average is the target"
    assert sum("done at step 3000" in t for t in events) == 4
    assert has_blueprint(str(rrd))


@pytest.mark.viewer
def test_paper_recording_opens_in_the_real_viewer(paper_run, tmp_path):
    controller, folder, rrd, stdout, spec, ref = paper_run
    from viewer.screenshot import screenshot

    shot = tmp_path / f"paper-{controller}.png"
    views = screenshot(rrd, shot)  # the `viewer` marker skips it where the viewer cannot render
    assert shot.stat().st_size > 50_000
    assert "outputs y_i and the average (grey)" in views and "run events" in views


def test_clients_of_one_router_started_in_any_order(tmp_path):
    """Every agent is a zenoh client of one router; agents start in reverse order, late, and still exact."""
    scen = paper_variant(tmp_path / "short.toml", t_final="5.0")
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    procs = Procs(tmp_path)
    try:
        procs.start_router(endpoint)
        procs.start("monitor", monitor_cmd(scen, "clients", endpoint, "clients.rrd"))
        order = (4, 3, 2, 1)
        with client(endpoint) as session:
            for n, i in enumerate(order):  # each one once those before it wait at the barrier
                wait_present(session, "clients", order[:n], alive=procs.procs)
                if n == 1:  # agent 4 waits at the barrier, its session open: zenoh runs on one thread of its
                    threads = thread_names(procs.procs["agent-4"].pid)
                procs.start(f"agent-{i}", agent_cmd(scen, i, "clients", endpoint, mode="client"))
        for i in (1, 2, 3, 4):
            assert procs.wait(f"agent-{i}", 120) == 0, procs.log(f"agent-{i}")
        assert procs.wait("monitor", 60) == 0, procs.log("monitor")
    finally:
        procs.kill_all()
    spec, ref = reference(scen)
    for i in spec.ids:
        np.testing.assert_array_equal(np.array(result(tmp_path, i)["final_state"]), ref.states[i][-1])
    summary = json.loads(RunFolder.at(tmp_path).monitor_summary.read_text())
    assert summary["complete"] and all(n == spec.n_steps + 1 for n in summary["rows"].values())
    check_recording_against_reference(tmp_path / "clients.rrd", spec, ref)
    # zenoh's pools handed to one app thread (transport.zenoh_session.AGENT_ZENOH_RUNTIME): none of its own
    assert "app-0" in threads and not [t for t in threads if t.split("-")[0] in ("tx", "rx", "net", "acc")], threads


@pytest.mark.parametrize("mode", ["client", "peer"])
def test_a_run_on_three_sites_of_one_machine_is_exact_each_agent_on_its_own_sites_router(tmp_path, mode):
    """``consensus run --sites 3``: three routers linked into one network, each with its own site's policy; the
    ring's edges 3-4, 6-7 and 9-1 cross sites (as clients their values go through two routers)."""
    scen = paper_ring(tmp_path / "ring.toml", 9, t_final=1.0)
    rrd = tmp_path / "sites.rrd"
    proc = subprocess.run(consensus("run", str(scen), "--sites", "3", "--agent-mode", mode, "--runs-dir", str(tmp_path),
                                    "--run-id", "sites", "--out", str(rrd)),
                          capture_output=True, text=True, timeout=200, cwd=tmp_path)
    assert proc.returncode == 0, proc.stdout + proc.stderr
    assert "3 sites, a router each: site1 agents 1-3, site2 agents 4-6, site3 agents 7-9" in proc.stderr
    spec, ref = reference(scen)
    check_recording_against_reference(rrd, spec, ref)
    folder = tmp_path / "sites"
    for i in spec.ids:
        r = result(folder, i)
        np.testing.assert_array_equal(np.array(r["final_state"]), ref.states[i][-1], err_msg=f"agent {i}")
        assert r["links"]["router"] == [f"router-site{(i - 1) // 3 + 1}"], (i, r["links"])
        if mode == "peer":  # and linked directly to its two ring neighbours, across sites too
            assert r["links"]["direct"] == sorted(f"agent-{j}" for j in ((i - 2) % 9 + 1, i % 9 + 1)), (i, r["links"])
    for k in (1, 2, 3):  # the agents started on a complete router network (no route changed under the run)
        assert "linked to the routers of every other site (2)" in (folder / f"router-site{k}.log").read_text(), k
        assert (folder / f"router-site{k}.linked").read_text() == "2\n", k
    policies = json.loads((folder / "secure" / "manifest.json").read_text())["access_control"]
    assert sorted(policies) == ["router-site1", "router-site2", "router-site3"]
    for k in (1, 2, 3):  # each router's own clients are its site's agents (and the monitor's and launcher's on site1)
        subjects = {s for rule in policies[f"router-site{k}"]["subjects"] for s in rule.get("cert_common_names", ())}
        agents = {s for s in subjects if s.startswith("agent-")}
        assert agents == {f"agent-{i}" for i in range(3 * k - 2, 3 * k + 1)}, (k, sorted(subjects))
        assert ({"monitor", "launcher"} <= subjects) == (k == 1), (k, sorted(subjects))


def test_a_run_started_in_a_folder_holding_another_checkout_runs_this_code_in_every_process(tmp_path):
    """Children start with ``python -P``: a folder with its own ``agent_runtime`` (another checkout, an old
    copy) as the working directory shadows nothing, in the agents, the monitor, the router or the designs."""
    decoy = tmp_path / "agent_runtime"
    (decoy / "cli").mkdir(parents=True)
    (decoy / "__init__.py").write_text('raise ImportError("the decoy agent_runtime in the working directory")\n')
    (decoy / "cli" / "__init__.py").write_text("")
    proc = subprocess.run(consensus("run", str(PAPER), "--t-final", "0.5", "--runs-dir", str(tmp_path / "runs"),
                                    "--run-id", "decoy", "--out", str(tmp_path / "decoy.rrd")),
                          capture_output=True, text=True, timeout=200, cwd=tmp_path)
    logs = "".join(p.read_text(errors="replace") for p in sorted((tmp_path / "runs" / "decoy").glob("*.log")))
    assert "the decoy agent_runtime" not in logs + proc.stderr, logs[-3000:]
    assert proc.returncode == 0, proc.stdout + proc.stderr
    # without -P the same child imports the decoy: the test can fail
    shadowed = subprocess.run([sys.executable, "-m", "agent_runtime.cli", "--version"], capture_output=True,
                              text=True, timeout=60, cwd=tmp_path)
    assert shadowed.returncode != 0 and "the decoy agent_runtime" in shadowed.stderr, shadowed.stderr


def test_a_monitor_whose_barrier_times_out_still_leaves_its_recording_and_says_why(tmp_path):
    """A file-only monitor makes its recording once the agents step (``MonitorConfig.recording_first``); one
    that never gets there still writes the file, readable, with no rows, and names the agents it missed."""
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    procs = Procs(tmp_path)
    try:
        procs.start_router(endpoint)
        procs.start("monitor", monitor_cmd(PAPER, "lonely", endpoint, "lonely.rrd", barrier_timeout=2.0))
        code = procs.wait("monitor", 60)
    finally:
        procs.kill_all()
    assert code != 0, procs.log("monitor")
    summary = json.loads(RunFolder.at(tmp_path).monitor_summary.read_text())
    assert summary["status"] == "failed" and not summary["complete"], summary
    assert "start barrier timed out after 2 s" in summary["error"] and "[1, 2, 3, 4]" in summary["error"], summary
    rrd = tmp_path / "lonely.rrd"
    assert rrd.exists() and entity_row_counts(str(rrd)) == {"/events": 1}, procs.log("monitor")  # no agent's row
    [(_, level, text)] = read_events(str(rrd))
    assert level == "WARN" and text == "recording incomplete: rows per agent {'1': 0, '2': 0, '3': 0, '4': 0}", text
    assert has_blueprint(str(rrd))


def thread_names(pid: int) -> list[str]:
    return sorted(Path(f"/proc/{pid}/task/{t}/comm").read_text().strip() for t in os.listdir(f"/proc/{pid}/task"))


@pytest.mark.parametrize("name", ["mimo.toml", "weighted.toml"])
def test_mimo_and_weighted_runs_are_exact_and_keep_the_weighted_sum(tmp_path, name):
    """Square MIMO agents (m = 2) and rem:weighted across processes: bit-exact, sum w_i z_i kept."""
    path = SCENARIOS / name
    proc = subprocess.run(consensus("run", str(path), "--t-final", "5", "--no-monitor", "--runs-dir", str(tmp_path),
                                    "--run-id", "mw", "--no-check"),
                          capture_output=True, text=True, timeout=200, cwd=tmp_path)
    assert proc.returncode == 0, proc.stdout + proc.stderr
    spec = load_scenario(path, t_final=5.0)
    dyn = {i: d for i, (d, _) in design_network(spec).items()}
    ref = simulate(spec, dyn)
    w = np.ones(len(spec.ids)) if spec.weights is None else np.array(spec.weights)
    zsum = np.zeros(spec.agents[0].plant.m)
    for n, i in enumerate(spec.ids):
        r = result(tmp_path / "mw", i)
        np.testing.assert_array_equal(np.array(r["final_state"]), ref.states[i][-1])
        zsum += w[n] * np.array(r["final_z"])
    zsum0 = sum(w[n] * (np.asarray(a.plant.C) @ np.asarray(a.x0)) for n, a in enumerate(spec.agents))
    assert np.abs(zsum - zsum0).max() < 1e-12


def test_export_and_plot_commands_on_the_real_recording(paper_run, tmp_path):
    import csv

    controller, folder, rrd, stdout, spec, ref = paper_run
    out_csv, out_pq, fig = tmp_path / "run.csv", tmp_path / "run.parquet", tmp_path / "fig.png"
    for cmd in (("export", str(rrd), "--csv", str(out_csv), "--parquet", str(out_pq)),
                ("plot", str(rrd), "-o", str(fig))):
        proc = subprocess.run(consensus(*cmd), capture_output=True, text=True, timeout=120)
        assert proc.returncode == 0, proc.stderr
    with open(out_csv, newline="") as f:
        rows = list(csv.DictReader(f))
    assert len(rows) == len(spec.ids) * (spec.n_steps + 1)
    last = {int(r["agent"]): float(r["y"]) for r in rows if abs(float(r["t"]) - spec.t_final) < 1e-9}
    for n, i in enumerate(spec.ids):
        assert last[i] == ref.y[-1, n, 0]  # exact float round trip through .rrd and CSV
    import pyarrow.parquet as pq

    assert pq.read_table(out_pq).num_rows == len(rows)
    assert fig.stat().st_size > 20_000
