"""The distributed runtime, for real: agent processes, Zenoh sessions on loopback, the .rrd read back.

Every number checked here crossed process boundaries over Zenoh.  The
in-process reference (itself checked against the matrix exponential in
``test_network.py``) is the oracle for bit-exactness; the average of the
initial outputs, computed here from the scenario's matrices, is the oracle
for convergence.
"""
from __future__ import annotations

import json
import subprocess
import time
from pathlib import Path

import numpy as np
import pytest

from agent_runtime.design_worker import design_network
from agent_runtime.network import simulate
from agent_runtime.scenario import load_scenario
from tests.procs import SCENARIOS, Procs, agent_cmd, consensus, free_port, monitor_cmd, paper_variant, result
from viewer.readback import read_trajectories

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


@pytest.mark.parametrize("controller", ["state", "output"])
def test_paper_run_matches_reference_and_reaches_average(tmp_path, controller):
    rrd = tmp_path / f"paper-{controller}.rrd"
    proc = subprocess.run(consensus("run", str(PAPER), "--controller", controller, "--runs-dir", str(tmp_path),
                                    "--run-id", f"t-{controller}", "--out", str(rrd)),
                          capture_output=True, text=True, timeout=200, cwd=tmp_path)
    assert proc.returncode == 0, proc.stdout + proc.stderr
    spec, ref = reference(PAPER, controller)
    avg = independent_average(spec)
    assert spec.schedule.switch_steps(spec.h, spec.n_steps + 1)[1] == (500, 1), "G1/G2 switching is exercised"
    for i in spec.ids:
        r = result(tmp_path / f"t-{controller}", i)
        assert r["status"] == "done"
        assert abs(r["final_y"][0] - avg) < 1e-5, f"agent {i}: y(T) = {r['final_y']} vs Ave(y(0)) = {avg}"
        np.testing.assert_array_equal(np.array(r["final_state"]), ref.states[i][-1])
        assert sum(r["rejected"].values()) == 0
    zsum = sum(result(tmp_path / f"t-{controller}", i)["final_z"][0] for i in spec.ids)
    assert abs(zsum - 4 * avg) < 1e-12, "the sum of z is kept to round-off across processes"
    check_recording_against_reference(rrd, spec, ref)
    assert "identical" in proc.stdout or "agrees" in proc.stdout
    assert "complete" in proc.stdout


def test_clients_of_one_router_started_in_any_order(tmp_path):
    """Every agent is a zenoh client of one router; agents start in reverse order, late, and still exact."""
    scen = paper_variant(tmp_path / "short.toml", t_final="5.0")
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    procs = Procs(tmp_path)
    try:
        procs.start("router", consensus("router", "--listen", endpoint))
        time.sleep(1.0)
        procs.start("monitor", monitor_cmd(scen, "clients", endpoint, "clients.rrd"))
        for i in (4, 3, 2, 1):
            procs.start(f"agent-{i}", agent_cmd(scen, i, "clients", endpoint, mode="client"))
            time.sleep(0.7)
        for i in (1, 2, 3, 4):
            assert procs.wait(f"agent-{i}", 120) == 0, procs.log(f"agent-{i}")
        assert procs.wait("monitor", 60) == 0, procs.log("monitor")
    finally:
        procs.kill_all()
    spec, ref = reference(scen)
    for i in spec.ids:
        np.testing.assert_array_equal(np.array(result(tmp_path, i)["final_state"]), ref.states[i][-1])
    summary = json.loads((tmp_path / "monitor.json").read_text())
    assert summary["complete"] and all(n == spec.n_steps + 1 for n in summary["rows"].values())
    check_recording_against_reference(tmp_path / "clients.rrd", spec, ref)
