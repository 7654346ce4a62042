"""The design cache (design_cache.py): identical designs computed once, checked before use, at most K at once.

The oracle for a shared design is the agent's own design computed in this
process (``agent_designs.design_one``): a design taken from the cache must equal
it exactly, report included.  A hit is decided by the key, never by a report's
text.  Races are real: several processes started together on one directory.
"""
from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from agent_runtime.agent import design_cache as dc
from agent_runtime.contract.design_file import DesignFile
from agent_runtime.contract.run_folder import RunFolder
from agent_runtime.core.agent_designs import design_one, design_one_body
from agent_runtime.core.design_options import DesignOptions, GainSpec
from agent_runtime.core.errors import ConsensusError
from agent_runtime.core.plant import make_plant
from agent_runtime.core.scenario import load_scenario
from tests.procs import ROOT, consensus

OSCILLATOR = {"A": [[0.0, 1.0], [-1.0, 0.0]], "B": [[0.0], [1.0]], "C": [[1.0, 0.0]]}


def identical_ring(path: Path, n: int, t_final: float = 1.0) -> Path:
    """A ring of n agents with the same plant (the paper's agent 2) and the same design options."""
    rows = ["name = \"identical-ring\"", "h = 0.01", f"t_final = {t_final!r}", "controller = \"state\"",
            "telemetry_every = 50", "", "[defaults.k]", "method = \"lqr\"", "q = 1.0", "r = 1.0"]
    for i in range(1, n + 1):
        rows += ["", "[[agents]]", f"id = {i}"] + [f"{k} = {v}" for k, v in OSCILLATOR.items()]
        rows.append(f"x0 = [{np.sin(i):.6f}, {np.cos(3 * i):.6f}]")
    rows += ["", "[topology]", "schedule = \"fixed\"", "", "[topology.graphs.G]", "preset = \"ring\""]
    path.write_text("\n".join(rows) + "\n")
    return path


def env() -> dict[str, str]:
    return {**os.environ, "PYTHONPATH": str(ROOT)}


@pytest.fixture(scope="module")
def ring(tmp_path_factory) -> Path:
    return identical_ring(tmp_path_factory.mktemp("scen") / "ring.toml", 6)


def plant(name="1", **change):
    mats = {k: np.array(v, dtype=float) for k, v in OSCILLATOR.items()}
    mats.update({k: np.asarray(v, dtype=float) for k, v in change.items()})
    return make_plant(name, mats["A"], mats["B"], mats["C"])


# --------------------------------------------------------------------------- the key


def test_the_key_is_the_same_in_another_process_and_ignores_the_agent_name():
    opts = DesignOptions(k=GainSpec(q=1.0, r=1.0))
    here = dc.design_key(plant("1"), opts)
    code = ("import sys, numpy as np; from agent_runtime.agent import design_cache as dc; "
            "from agent_runtime.core.design_options import DesignOptions, GainSpec; from agent_runtime.core.plant import make_plant; "
            "p = make_plant('7', [[0.0, 1.0], [-1.0, 0.0]], [[0.0], [1.0]], [[1.0, 0.0]]); "
            "print(dc.design_key(p, DesignOptions(k=GainSpec(q=1, r=1))))")  # ints: the same numbers
    there = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True, env=env())
    assert there.stdout.strip() == here
    assert dc.design_key(plant("agent 9"), opts) == here


def test_the_key_changes_with_every_matrix_entry_option_and_controller():
    base_opts = DesignOptions(controller="output", k=GainSpec(q=1.0, r=1.0), l=GainSpec(method="place",
                                                                                     poles=(-2.0, -3.0)))
    base = dc.design_key(plant(), base_opts)
    keys = set()
    for name in ("A", "B", "C"):
        M = np.array(OSCILLATOR[name], dtype=float)
        for idx in np.ndindex(M.shape):
            bumped = M.copy()
            bumped[idx] = np.nextafter(bumped[idx], np.inf)  # one ulp up
            keys.add(dc.design_key(plant(**{name: bumped}), base_opts))
    variants = [
        DesignOptions(controller="state", k=base_opts.k, l=base_opts.l),
        DesignOptions(controller="static", k=base_opts.k, l=base_opts.l),
        DesignOptions(controller="output", k=GainSpec(q=2.0, r=1.0), l=base_opts.l),
        DesignOptions(controller="output", k=GainSpec(q=1.0, r=1.5), l=base_opts.l),
        DesignOptions(controller="output", k=GainSpec(method="place", poles=(-1.0, -2.0)), l=base_opts.l),
        DesignOptions(controller="output", k=base_opts.k, l=GainSpec(method="place", poles=(-2.0, -3.5))),
        DesignOptions(controller="output", k=base_opts.k, l=GainSpec(method="place", poles=(-2 + 1j, -2 - 1j))),
        DesignOptions(controller="output", k=base_opts.k, l=base_opts.l, R=np.array([[2.0]])),
        DesignOptions(controller="output", k=base_opts.k, l=base_opts.l, static_lambda=3.0),
        DesignOptions(controller="output", k=GainSpec(method="given", value=np.array([[-1.0, -1.0]])),
                      l=base_opts.l),
    ]
    keys |= {dc.design_key(plant(), o) for o in variants}
    assert base not in keys
    assert len(keys) == 2 * 2 + 2 * 1 + 1 * 2 + len(variants)  # every change is a key of its own


def test_the_key_changes_with_the_design_code(monkeypatch):
    opts = DesignOptions()
    before = dc.design_key(plant(), opts)
    monkeypatch.setattr(dc, "_code_digest", "0" * 64)
    assert dc.design_key(plant(), opts) != before


# --------------------------------------------------------------------------- one process


def computing(agent, calls: list):
    """What an agent's design process returns: its closed loop and its report's body."""
    def compute():
        calls.append(agent.id)
        dyn, body = design_one_body(agent)
        return dyn.to_dict(), body
    return compute


def test_an_agent_with_the_same_plant_gets_exactly_its_own_design_without_computing(tmp_path, ring):
    spec = load_scenario(ring)
    calls: list[int] = []
    first = dc.cached_design(tmp_path, 1, spec.agent(1).plant, spec.agent(1).options,
                             computing(spec.agent(1), calls), timeout=30)
    second = dc.cached_design(tmp_path, 4, spec.agent(4).plant, spec.agent(4).options,
                              computing(spec.agent(4), calls), timeout=30)
    assert calls == [1] and first.computed and not second.computed and second.origin == "agent 1"
    own_dyn, own_report = design_one(spec.agent(4))
    assert second.report == own_report and "agent 4: state feedback" in second.report
    assert second.dynamics == own_dyn.to_dict()  # exact floats, agent id included


@pytest.mark.parametrize("damage", ["flip a byte of the body", "truncate", "not msgpack", "another plant",
                                    "another key", "other options", "no report"])
def test_a_damaged_or_foreign_cache_file_is_refused_and_recomputed(tmp_path, ring, caplog, damage):
    import dataclasses

    spec = load_scenario(ring)
    a1, a2 = spec.agent(1), spec.agent(2)
    calls: list[int] = []
    dc.cached_design(tmp_path, 1, a1.plant, a1.options, computing(a1, calls), timeout=30)
    key = dc.design_key(a1.plant, a1.options)
    path = tmp_path / f"{key}.design"
    data = path.read_bytes()
    stored = DesignFile.from_bytes(data)
    other = plant("1", A=[[0.0, 1.0], [-2.0, 0.0]])
    if damage == "flip a byte of the body":
        at = len(data) // 2  # inside the body, which is most of the file
        data = data[:at] + bytes([data[at] ^ 0x01]) + data[at + 1:]
    elif damage == "truncate":
        data = data[: len(data) // 2]
    elif damage == "not msgpack":
        data = b"\xc1" * 40
    elif damage == "another plant":  # a well-formed file under this key, made for other matrices
        data = DesignFile.made(key, other, a1.options, "agent 1", dynamics=stored.dynamics,
                               report_body=stored.report_body).to_bytes()
    elif damage == "another key":  # the file of another (plant, options), renamed
        data = dataclasses.replace(stored, key=dc.design_key(other, a1.options)).to_bytes()
    elif damage == "other options":
        data = DesignFile.made(key, a1.plant, dataclasses.replace(a1.options, static_lambda=3.0), "agent 1",
                               dynamics=stored.dynamics, report_body=stored.report_body).to_bytes()
    else:  # a design without its report
        data = dataclasses.replace(stored, report_body=None).to_bytes()
    path.write_bytes(data)
    with caplog.at_level("WARNING", logger="consensus.design_cache"):
        got = dc.cached_design(tmp_path, 2, a2.plant, a2.options, computing(a2, calls), timeout=30)
    assert calls == [1, 2] and got.computed
    assert any("refused the cached design" in r.getMessage() for r in caplog.records)
    own_dyn, own_report = design_one(a2)
    assert got.dynamics == own_dyn.to_dict() and got.report == own_report
    assert dc.read_entry(path, key, a2.plant, a2.options)[1] is None  # rewritten whole and valid


def test_a_hit_is_decided_by_the_key_and_the_exact_plant_and_options_never_by_a_report_s_text(tmp_path, ring):
    """A valid file under the key, made for exactly this plant and these options, is used whatever its report
    says and whoever made it: the agent titles the stored body with its own name."""
    import dataclasses

    spec = load_scenario(ring)
    a1, a5 = spec.agent(1), spec.agent(5)
    calls: list[int] = []
    dc.cached_design(tmp_path, 1, a1.plant, a1.options, computing(a1, calls), timeout=30)
    key = dc.design_key(a5.plant, a5.options)
    assert key == dc.design_key(a1.plant, a1.options)  # the same matrices and options: one key
    path = tmp_path / f"{key}.design"
    stored = DesignFile.from_bytes(path.read_bytes())
    strange = "  a body that names agent 99: state feedback (ctr:state), and no design at all"
    dataclasses.replace(stored, origin="someone", report_body=strange).write(path)
    got = dc.cached_design(tmp_path, 5, a5.plant, a5.options, computing(a5, calls), timeout=30)
    assert calls == [1] and not got.computed and got.origin == "someone"
    assert got.report == f"agent 5: state feedback (ctr:state)\n{strange}"
    assert got.dynamics == {**stored.dynamics, "agent_id": 5}
    # and the true body, stored under this key, gives agent 5 exactly its own report
    dataclasses.replace(stored, origin="agent 1").write(path)
    again = dc.cached_design(tmp_path, 5, a5.plant, a5.options, computing(a5, calls), timeout=30)
    assert calls == [1] and again.report == design_one(a5)[1] and again.origin == "agent 1"


def test_a_refused_design_is_kept_and_named_for_the_next_agent_with_the_same_plant(tmp_path):
    p1, p2 = plant("1"), plant("2")
    opts = DesignOptions()
    calls = []

    def refuse():
        calls.append(1)
        raise dc.DesignRefused("agent 1: design failed:\nagent 1: no good", "agent 1: no good")

    with pytest.raises(dc.DesignRefused):
        dc.cached_design(tmp_path, 1, p1, opts, refuse, timeout=10)
    with pytest.raises(dc.DesignRefused) as err:
        dc.cached_design(tmp_path, 2, p2, opts, refuse, timeout=10)
    assert calls == [1]
    assert str(err.value).startswith("agent 2: design failed") and "as agent 1" in str(err.value)
    assert "agent 1: no good" in str(err.value)


def test_the_designs_ahead_make_each_distinct_design_once_and_every_agent_gets_exactly_its_own(tmp_path, ring):
    from agent_runtime.agent.design_process import designs_ahead

    def never():
        raise AssertionError("the agent computed a design the designs ahead had made")
    for scen, distinct in ((ROOT / "scenarios" / "paper.toml", 4), (ring, 1)):
        spec = load_scenario(scen)
        folder = tmp_path / spec.name
        assert designs_ahead(spec, str(folder)) == {"computed": distinct, "there": len(spec.agents) - distinct,
                                                    "refused": 0}
        assert len(list(folder.glob("*.design"))) == distinct
        for a in spec.agents:
            got = dc.cached_design(folder, a.id, a.plant, a.options, never, timeout=10)
            own_dyn, own_report = design_one(a)  # independently, in this process
            assert not got.computed and got.dynamics == own_dyn.to_dict() and got.report == own_report
        assert designs_ahead(spec, str(folder)) == {"computed": 0, "there": len(spec.agents), "refused": 0}


def test_a_design_the_designs_ahead_refused_is_said_to_its_agent_as_its_own_design_process_would(tmp_path,
                                                                                                monkeypatch):
    from agent_runtime.agent.design_process import designs_ahead
    from agent_runtime.core import agent_designs

    spec = load_scenario(ROOT / "scenarios" / "paper.toml")
    real = agent_designs.design_one_body

    def failing(agent):
        if agent.id == 2:
            raise ConsensusError("agent 2: the plant is not what the design needs")
        return real(agent)
    monkeypatch.setattr(agent_designs, "design_one_body", failing)
    assert designs_ahead(spec, str(tmp_path)) == {"computed": 3, "there": 0, "refused": 1}
    a2 = spec.agent(2)
    with pytest.raises(dc.DesignRefused) as err:
        dc.cached_design(tmp_path, 2, a2.plant, a2.options, lambda: pytest.fail("recomputed"), timeout=10)
    assert str(err.value) == "agent 2: design failed:\nagent 2: the plant is not what the design needs"


def test_an_unusable_cache_directory_is_one_error_naming_it(tmp_path):
    blocker = tmp_path / "file"
    blocker.write_text("")
    with pytest.raises(ConsensusError, match="agent 1: the design cache .*file.* is not usable"):
        dc.cached_design(blocker, 1, plant("1"), DesignOptions(), lambda: ({}, ""), timeout=1)


# --------------------------------------------------------------------------- races between processes

# Both scripts note each time the cache module pauses because a lock it wants is held (its ``_pause``, called
# only then): what the racers wait for is the race itself, observed, not a time.
SPY = """
import os, sys
from pathlib import Path
import agent_runtime.agent.design_cache as dc
from tests.procs import wait_for

def spy_on_pauses(folder, name):
    real = dc._pause

    def pause(delay, deadline):  # a lock this process wants is held by another
        Path(folder, name).touch()
        return real(delay, deadline)
    dc._pause = pause
"""

RACER = SPY + """
import json
from agent_runtime.agent.design_cache import cached_design
from agent_runtime.core.agent_designs import design_one_body
from agent_runtime.core.scenario import load_scenario

scenario, agent_id, cache, counter, go, waiting, n = sys.argv[1:]
agent = load_scenario(scenario).agent(int(agent_id))
spy_on_pauses(waiting, agent_id)

def compute():
    with open(counter, "a") as f:
        f.write(agent_id + "\\n")
    # the race under test: every other racer found this key's lock held and waits for this design
    wait_for(lambda: len(set(os.listdir(waiting)) - {agent_id}) >= int(n) - 1, "the others waiting", 120)
    dyn, body = design_one_body(agent)
    return dyn.to_dict(), body

wait_for(Path(go).exists, "the start", 120, period=0.002)
got = cached_design(cache, agent.id, agent.plant, agent.options, compute, timeout=120)
print(json.dumps({"computed": got.computed, "origin": got.origin, "dynamics": got.dynamics, "report": got.report}))
"""


def test_racing_agents_with_the_same_key_compute_it_once(tmp_path, ring):
    spec = load_scenario(ring)
    counter, go, waiting = tmp_path / "computed", tmp_path / "go", tmp_path / "waiting"
    waiting.mkdir()
    procs = [subprocess.Popen([sys.executable, "-c", RACER, str(ring), str(i), str(tmp_path / "cache"), str(counter),
                               str(go), str(waiting), str(len(spec.ids))],
                              stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, env=env())
             for i in spec.ids]
    try:
        go.write_text("")
        outs = {i: p.communicate(timeout=120) for i, p in zip(spec.ids, procs)}
    finally:
        for p in procs:
            if p.poll() is None:
                p.kill()
                p.wait()
    assert all(p.returncode == 0 for p in procs), {i: e for i, (_, e) in outs.items()}
    assert len(counter.read_text().split()) == 1
    got = {i: json.loads(o) for i, (o, _) in outs.items()}
    assert sum(g["computed"] for g in got.values()) == 1
    for i, g in got.items():
        dyn, report = design_one(spec.agent(i))
        assert g["dynamics"] == json.loads(json.dumps(dyn.to_dict())) and g["report"] == report


HOLDER = SPY + """
import fcntl
from agent_runtime.agent.design_cache import design_slot

cache, slots, tally, go, refused, n = sys.argv[1:]
spy_on_pauses(refused, str(os.getpid()))  # it found every slot held
wait_for(Path(go).exists, "the start", 120, period=0.002)

def bump(by):
    with open(tally + ".lock", "w") as lk:
        fcntl.flock(lk, fcntl.LOCK_EX)
        now = int(Path(tally).read_text() or 0) + by
        Path(tally).write_text(str(now))
        return now

with design_slot(cache, int(slots), timeout=120):
    inside = bump(+1)
    # the race under test: keep the slot until as many processes as find no free slot have been refused one
    wait_for(lambda: len(os.listdir(refused)) >= int(n) - int(slots), "the others refused a slot", 120)
    bump(-1)
print(inside)
"""


def test_the_slot_semaphore_never_admits_more_than_k_processes(tmp_path):
    k, n = 2, 7
    tally, go, refused = tmp_path / "tally", tmp_path / "go", tmp_path / "refused"
    tally.write_text("0")
    refused.mkdir()
    procs = [subprocess.Popen([sys.executable, "-c", HOLDER, str(tmp_path / "cache"), str(k), str(tally), str(go),
                               str(refused), str(n)],
                              stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, env=env()) for _ in range(n)]
    try:
        go.write_text("")
        outs = [p.communicate(timeout=120) for p in procs]
    finally:
        for p in procs:
            if p.poll() is None:
                p.kill()
                p.wait()
    assert all(p.returncode == 0 for p in procs), [e for _, e in outs]
    seen = [int(o) for o, _ in outs]
    assert len(seen) == n and max(seen) <= k and tally.read_text() == "0"
    assert max(seen) == k  # the first k held their slots together while the others were refused


def test_a_full_semaphore_admits_no_one_until_a_slot_is_free(tmp_path):
    with dc.design_slot(tmp_path, 2, timeout=1) as a, dc.design_slot(tmp_path, 2, timeout=1) as b:
        assert {a, b} == {0, 1}
        with pytest.raises(ConsensusError, match="no design slot became free within 0 s"):
            with dc.design_slot(tmp_path, 2, timeout=0):
                pass
    with dc.design_slot(tmp_path, 2, timeout=0) as c:  # both released
        assert c in (0, 1)


def test_the_cache_directory_reaches_the_agent_and_not_the_design_process():
    import argparse

    from agent_runtime.contract.run_options import (AGENT_OPTIONS, CLI_MODULE, RunOptions, add_run_arguments,
                                                    agent_argv, design_argv, from_args, module_argv)
    from agent_runtime.contract.zenoh_options import ZenohOptions, add_zenoh_arguments, options_from_args

    opts = RunOptions(scenario="s.toml", run_id="r1", design_cache="/tmp/run/designs", zenoh=ZenohOptions())
    ap = argparse.ArgumentParser()
    for name in ("command", "scenario"):
        ap.add_argument(name)
    ap.add_argument("--id", type=int)
    ap.add_argument("--run-id")
    add_run_arguments(ap, AGENT_OPTIONS)
    add_zenoh_arguments(ap)
    args = ap.parse_args(agent_argv(opts, 2)[len(module_argv(CLI_MODULE)):])  # after python -P -m agent_runtime.cli
    back = from_args(args, scenario=args.scenario, run_id=args.run_id, zenoh=options_from_args(args))
    assert back.design_cache == "/tmp/run/designs"
    assert "--design-cache" not in design_argv(opts, 2)  # the worker designs; the agent shares


# --------------------------------------------------------------------------- a real run


@pytest.mark.processes
@pytest.mark.timeout(240)
def test_a_run_of_16_identical_agents_designs_once_and_is_identical_to_the_reference(tmp_path):
    from agent_runtime.core.agent_designs import design_network
    from viewer.readback import read_agents

    scen = identical_ring(tmp_path / "ring16.toml", 16)
    proc = subprocess.run(consensus("run", str(scen), "--runs-dir", str(tmp_path), "--run-id", "same16",
                                    "--out", str(tmp_path / "same16.rrd")),
                          capture_output=True, text=True, timeout=220, cwd=tmp_path, env=env())
    assert proc.returncode == 0, proc.stdout + proc.stderr
    assert "(identical)" in proc.stdout
    run = RunFolder(tmp_path, "same16")
    logs = [run.agent_log(i).read_text() for i in range(1, 17)]
    ahead = (run.path / "designs-ahead.log").read_text()
    # computed once in all: by the launcher's designs ahead (agent 1's, made for it), or by an agent that came first
    by_ahead = "designs: 1 computed, 15 already there, 0 refused" in ahead
    assert by_ahead or "designs: 0 computed, 16 already there, 0 refused" in ahead, ahead
    assert sum("design computed" in t for t in logs) == (0 if by_ahead else 1)
    assert sum("design made ahead for it" in t for t in logs) == (1 if by_ahead else 0)
    assert sum("design shared by agent" in t for t in logs) == 15
    assert len(list(run.designs.glob("*.design"))) == 1
    own = design_network(load_scenario(scen))
    recorded = {a["id"]: a["report"] for a in read_agents(tmp_path / "same16.rrd")}
    assert recorded == {i: report for i, (_, report) in own.items()}  # each under its own name
    results = [json.loads(run.agent_result(i).read_text()) for i in range(1, 17)]
    assert all(r["status"] == "done" and r["launch_to_first_step"] is not None for r in results)
