"""The verdict of a run (launch/verdict.py): every check computed once, each one able to fail.

The run's files are written as agents and a monitor would leave them, from the real in-process
reference (the oracle the launcher uses too); each test breaks one thing and checks that exactly
the check that should fail fails, with its figures, and that the summary says FAILED and exit 1.
"""
from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from agent_runtime.contract.exit_codes import ExitCode
from agent_runtime.contract.protocol import AgentResult, AgentStatus, FaultKind, MonitorStatus, MonitorSummary
from agent_runtime.contract.run_folder import RunFolder
from agent_runtime.core.scenario import load_scenario
from agent_runtime.launch.verdict import Check, CheckKind, Verdict, component_check, judge, read_run
from tests.procs import SCENARIOS, paper_variant

K = CheckKind


@pytest.fixture(scope="module")
def paper(tmp_path_factory):
    """The paper scenario over 0.5 s and its reference: (spec, dynamics, reference)."""
    from agent_runtime.core.agent_designs import dynamics_of
    from agent_runtime.core.network import simulate

    spec = load_scenario(paper_variant(tmp_path_factory.mktemp("scen") / "v.toml", t_final="0.5"))
    dyn = dynamics_of(spec)
    return spec, dyn, simulate(spec, dyn)


def write_run(tmp_path: Path, paper, *, perturb: float = 0.0, drift: float = 0.0, rejected=None, conflicts=(),
              monitor: MonitorSummary | None | str = "complete", skip=(), status=None) -> RunFolder:
    """A run's folder: every agent done with the reference's final state, unless told otherwise."""
    spec, dyn, ref = paper
    folder = RunFolder(tmp_path / "runs", "v")
    folder.path.mkdir(parents=True)
    for i in spec.ids:
        if i in skip:
            continue
        s = ref.states[i][-1].copy()
        s[0] += perturb if i == 1 else 0.0
        s[-1] += drift if i == 1 else 0.0
        res = AgentResult(agent=i, status=AgentStatus.DONE, step=spec.n_steps, final_state=s.tolist(),
                          final_y=dyn[i].output(s).tolist(), final_z=dyn[i].abstraction(s).tolist(),
                          rejected=(rejected or {}) if i == 2 else {}, conflicts=list(conflicts) if i == 3 else [])
        if status is not None and i == 4:
            res.status, res.error, res.fault, res.culprit = status, "agent 4: in-neighbour 3 died", FaultKind.DIED, 3
        res.write(folder.agent_result(i))
    if monitor == "complete":
        monitor = MonitorSummary(run="v", complete=True, expected_rows=spec.n_steps + 1, status=MonitorStatus.COMPLETE,
                                 rows={str(i): spec.n_steps + 1 for i in spec.ids})
    if isinstance(monitor, MonitorSummary):
        monitor.write(folder.monitor_summary)
    return folder


def verdict_of(folder: RunFolder, paper, *, exit_codes=None, live_viewer=False) -> Verdict:
    spec = paper[0]
    return judge(spec, folder, read_run(folder, spec, monitor=True, exit_codes=exit_codes), wall=1.0,
                 recording="v.rrd", live_viewer=live_viewer)


def failed(v: Verdict) -> list[tuple[CheckKind, str]]:
    return [(c.kind, c.name) for c in v.checks if not c.passed]


def assert_fails(v: Verdict, *expected: tuple[CheckKind, str]) -> str:
    """Exactly ``expected`` failed; the summary says FAILED and lists each failure; the exit code is 1."""
    assert failed(v) == list(expected), failed(v)
    text = v.render()
    assert not v.ok and v.exit_code == ExitCode.FAILED == 1
    assert "\nFAILED:\n" in text and all(f"  {f}" in text for f in v.failures) and v.failures
    return text


def test_a_run_equal_to_the_reference_passes_every_check_in_order(tmp_path, paper):
    v = verdict_of(write_run(tmp_path, paper), paper)
    assert v.ok and v.exit_code == ExitCode.OK and v.failures == []
    assert [c.kind for c in v.checks] == [K.AGENT, K.MESSAGES] * 4 + [K.INVARIANT, K.RECORDING, K.REFERENCE]
    (ref,) = v.of(K.REFERENCE)
    assert ref.figures["deviation"] == 0.0 and ref.figures["agents"] == [1, 2, 3, 4]
    text = v.render()
    assert "FAILED" not in text and "(identical)" in text and text.startswith("run v (paper")
    assert text.count("\n  agent ") == 4 and "recording v.rrd: complete" in text
    # the largest error is the one each agent check measured, against the same target
    target = paper[0].target()
    errs = [float(np.abs(np.array(paper[1][i].output(paper[2].states[i][-1])) - target).max()) for i in paper[0].ids]
    assert v.of(K.INVARIANT)[0].figures["max_abs_error"] == max(errs)


def test_a_verdict_with_one_failed_check_renders_failed_and_exit_1():
    v = Verdict(header=("run x",), checks=(Check(K.AGENT, "agent 1", shown=("agent 1: fine",)),
                                           Check(K.VIEWER, "viewer", failures=("viewer: gone",))))
    assert v.render() == "run x\n  agent 1: fine\nFAILED:\n  viewer: gone" and v.exit_code == 1
    assert Verdict(header=("run x",), checks=(Check(K.AGENT, "agent 1"),)).exit_code == 0


def test_the_reference_check_fails_when_a_state_differs(tmp_path, paper):
    v = verdict_of(write_run(tmp_path, paper, perturb=1e-9), paper)
    text = assert_fails(v, (K.REFERENCE, "in-process reference"))
    assert v.of(K.REFERENCE)[0].figures["deviation"] == pytest.approx(1e-9, rel=1e-3) and "DIFFERS" in text
    assert "differ from the in-process reference" in text


def test_the_invariant_check_fails_when_the_sum_drifts(tmp_path, paper):
    v = verdict_of(write_run(tmp_path, paper, drift=1e-3), paper)
    text = assert_fails(v, (K.INVARIANT, "invariant sum q_i z_i"), (K.REFERENCE, "in-process reference"))
    assert v.of(K.INVARIANT)[0].figures["drift"] == pytest.approx(1e-3, rel=1e-6)
    assert "drifted by 1.000e-03" in text


def test_the_messages_check_fails_on_rejections_and_conflicts(tmp_path, paper):
    v = verdict_of(write_run(tmp_path, paper, rejected={"malformed": 3}, conflicts=["two values for (4, 1)"]), paper)
    text = assert_fails(v, (K.MESSAGES, "agent 2: messages"), (K.MESSAGES, "agent 3: messages"))
    assert "agent 2 rejected 3 messages (3 malformed)" in text and "agent 3: two values for (4, 1)" in text


def test_the_agent_check_fails_without_a_result_with_a_fault_and_with_a_bad_exit_code(tmp_path, paper):
    folder = write_run(tmp_path, paper, skip=(3,), status=AgentStatus.FAULT)
    folder.agent_log(4).write_text("starting\nstepping\nerror: agent 4: in-neighbour 3 died\n")
    v = verdict_of(folder, paper, exit_codes={1: 0, 2: 3, 3: None, 4: 3})
    text = assert_fails(v, (K.AGENT, "agent 2"), (K.AGENT, "agent 3"), (K.AGENT, "agent 4"))
    assert f"agent 3: {folder.agent_result(3)}: no agent result" in text and str(folder.agent_log(3)) in text
    assert "agent 4: fault: agent 4: in-neighbour 3 died\n      log: " in text and "      stepping" in text
    assert "agent 2: its process exited with status 3" in text
    assert v.of(K.AGENT)[3].figures["fault"] == FaultKind.DIED and v.of(K.AGENT)[3].figures["culprit"] == 3
    assert not v.of(K.INVARIANT) and not v.of(K.REFERENCE)  # not every agent finished: nothing to compare


def test_the_recording_check_fails_when_incomplete_when_it_refused_and_without_a_summary(tmp_path, paper):
    short = MonitorSummary(run="v", complete=False, expected_rows=51, rows={"1": 51, "2": 20, "3": 51, "4": 51},
                           rejected={"run id": 2}, status=MonitorStatus.INCOMPLETE)
    text = assert_fails(verdict_of(write_run(tmp_path / "a", paper, monitor=short), paper),
                        (K.RECORDING, "recording v.rrd"))
    assert "recording v.rrd is incomplete: rows per agent {'2': 20} of 51" in text
    assert "the monitor rejected 2 messages (2 run id)" in text and "recording v.rrd: INCOMPLETE" in text
    stopped = MonitorSummary(run="v", complete=False, expected_rows=51, status=MonitorStatus.FAILED,
                             error="monitor: start barrier timed out after 60 s: no telemetry hello from agents [3]")
    text = assert_fails(verdict_of(write_run(tmp_path / "c", paper, monitor=stopped), paper),
                        (K.RECORDING, "recording v.rrd"))
    assert "the monitor stopped: monitor: start barrier timed out after 60 s" in text
    folder = write_run(tmp_path / "b", paper, monitor=None)
    text = assert_fails(verdict_of(folder, paper), (K.RECORDING, "recording v.rrd"))
    assert f"the monitor left no summary ({folder.monitor_summary}: no monitor summary" in text


def test_the_viewer_check_fails_on_the_monitor_s_viewer_error(tmp_path, paper):
    spec = paper[0]
    mon = MonitorSummary(run="v", complete=True, expected_rows=spec.n_steps + 1, status=MonitorStatus.COMPLETE,
                         rows={str(i): spec.n_steps + 1 for i in spec.ids}, viewer_error="the viewer at X went away")
    v = verdict_of(write_run(tmp_path, paper, monitor=mon), paper)
    assert "viewer: the viewer at X went away" in assert_fails(v, (K.VIEWER, "viewer"))
    passing = verdict_of(write_run(tmp_path / "ok", paper), paper, live_viewer=True)
    assert passing.ok and passing.of(K.VIEWER)[0].figures == {"error": None}


# --------------------------------------------------------------------------- one component (open membership)


@pytest.fixture(scope="module")
def membership():
    """The membership scenario's scheduled joins and leaves, in process: (spec, comps, final y, final z)."""
    from agent_runtime.core.agent_designs import dynamics_of
    from agent_runtime.core.membership import final_components, plan_from_scenario
    from agent_runtime.core.network import simulate

    spec = load_scenario(SCENARIOS / "membership.toml")
    res = simulate(spec, dynamics_of(spec))
    comps = final_components(spec, plan_from_scenario(spec))
    members = [i for c in comps for i in c]
    return (spec, comps, {i: res.y[-1, spec.ids.index(i)] for i in members},
            {i: res.z[-1, spec.ids.index(i)] for i in members})


def test_a_component_check_passes_on_the_reference_and_fails_on_a_drift_or_a_missing_member(membership):
    from agent_runtime.core.membership import component_targets

    spec, comps, y, z = membership
    targets = component_targets(spec, comps)
    comp = comps[0]
    good = component_check(spec, comp, targets[comp[0]], y, z)
    assert good.passed and good.kind is K.COMPONENT and good.figures["drift"] <= good.figures["tolerance"]
    assert good.shown[0].startswith(f"component {sorted(comp)}: the average of its own entry values")
    moved = {**z, comp[0]: z[comp[0]] + 1e-3}
    drifted = component_check(spec, comp, targets[comp[0]], y, moved)
    assert not drifted.passed and "its sum drifted by" in drifted.failures[0]
    missing = component_check(spec, comp, targets[comp[0]], {i: v for i, v in y.items() if i != comp[-1]}, z)
    assert missing.failures == (f"component {sorted(comp)}: agents {[comp[-1]]} did not finish",)


def test_rows_per_agent_of_a_large_run_are_named_up_to_eight_then_counted():
    from agent_runtime.contract.protocol import MonitorSummary, rows_text

    rows = {str(i): (51 if i % 2 else 0) for i in range(1, 257)}
    text = rows_text(rows)
    assert text.startswith("{'1': 51, '2': 0,") and "'8': 0, ..." in text and "'9'" not in text
    assert "124 more with 0" in text and "124 more with 51" in text  # 248 not named, by their count
    assert len(MonitorSummary(run="r", rows=rows, expected_rows=51).verdict()) < 200
    assert rows_text({"2": 20}) == "{'2': 20}"  # a small run: as it always read


def test_agent_ids_of_a_large_run_are_named_up_to_twelve_then_counted():
    from agent_runtime.contract.protocol import ids_text

    assert ids_text(range(256, 0, -1)) == "[1, 2, 3, 4, 5, 6, 7, 8, 9, 10, 11, 12, ... 244 more]"
    assert ids_text({3, 1}) == "[1, 3]"  # a small run: as it always read


def test_a_barrier_asks_for_the_few_ready_tokens_it_lacks_and_for_every_token_only_when_stalled():
    from agent_runtime.agent.barrier import REFRESH_FEW, refresh_keys
    from agent_runtime.contract import keys

    assert refresh_keys("r", {5, 3}, False, "dg", progressed=True) == [
        keys.ready_key("r", 3), keys.ready_key("r", 5), keys.monitor_key("r", "dg")]
    assert refresh_keys("r", {5}, True, "dg", progressed=False) == [keys.ready_key("r", 5)]
    many = set(range(1, REFRESH_FEW + 2))
    assert refresh_keys("r", many, True, "dg", progressed=True) == []  # tokens still come: no query of all 3N
    assert refresh_keys("r", many, True, "dg", progressed=False) == [keys.tokens_all("r")]


class _FakeClock:
    """``time.monotonic`` of the barrier, moved only by the fake waits."""

    def __init__(self) -> None:
        self.now = 1000.0

    def monotonic(self) -> float:
        return self.now


def _barrier_fakes(p, sent: list, wait_any):
    from types import SimpleNamespace

    link = SimpleNamespace(env=SimpleNamespace(run="r", digest="dg"), z_writer=SimpleNamespace(hello=lambda: "z"),
                           tel_writer=SimpleNamespace(telemetry_hello=lambda: "tel"), put_z=sent.append,
                           put_telemetry=sent.append, declare_token=lambda key: sent.append(f"token {key}"),
                           refresh_tokens=lambda keys: None, watch=None)
    receiver = SimpleNamespace(presence=p, slots=SimpleNamespace(hello={4}), aborted={}, wait_any=wait_any)
    return link, receiver


def test_a_barrier_stops_its_hellos_once_its_out_neighbours_are_ready_and_the_monitor_is_there(monkeypatch):
    """Each wait of the loop lasts its whole timeout and is one tick of a script: out-neighbour 2 is ready
    after tick 2, the monitor after tick 3, the whole run after tick 6.  A hello is sent only while someone
    still needs it."""
    from types import SimpleNamespace

    from agent_runtime.agent import barrier

    clock = _FakeClock()
    monkeypatch.setattr(barrier, "time", clock)
    sent = []
    p = SimpleNamespace(ready=set(), alive=set(), monitor=False)
    script = {2: lambda: p.ready.add(2), 3: lambda: setattr(p, "monitor", True), 6: lambda: p.ready.update({1, 3, 4})}
    ticks = iter(range(1, 100))

    def wait_any(timeout):
        clock.now += timeout
        script.get(next(ticks), lambda: None)()

    link, receiver = _barrier_fakes(p, sent, wait_any)
    barrier.start_barrier(agent_id=1, ids=[1, 2, 3, 4], need={1, 2, 3, 4}, in_neighbours=[4], out_neighbours=[2],
                          link=link, receiver=receiver, timeout=60.0, want_monitor=True)
    hellos = [s for s in sent if not s.startswith("token")]
    # loop 1: both; loop 2 (2 not yet ready): both; loop 3 (2 ready, no monitor): telemetry only; then none
    assert hellos == ["z", "tel", "z", "tel", "tel"], sent
    assert sum(s.startswith("token") for s in sent) == 1  # its own ready token, once


def test_a_barrier_sends_its_hellos_by_the_clock_however_many_tokens_wake_it(monkeypatch):
    """A large start: a token of another agent wakes the barrier every millisecond for 2 s (2000 wake-ups).
    The hellos still go out on their own schedule (every 0.02 s, growing by half up to HELLO_MAX), not once
    per wake-up: 2000 telemetry hellos per agent were what loaded the router at 256 agents."""
    from types import SimpleNamespace

    from agent_runtime.agent import barrier

    clock = _FakeClock()
    monkeypatch.setattr(barrier, "time", clock)
    sent = []
    p = SimpleNamespace(ready=set(), alive=set(), monitor=False)
    wakes = []

    def wait_any(timeout):
        wakes.append(timeout)
        clock.now += min(timeout, 0.001)  # a token arrived before the timeout
        if len(wakes) == 2000:
            p.ready.update({1, 2, 3, 4})
            p.monitor = True

    link, receiver = _barrier_fakes(p, sent, wait_any)
    barrier.start_barrier(agent_id=1, ids=[1, 2, 3, 4], need={1, 2, 3, 4}, in_neighbours=[4], out_neighbours=[2],
                          link=link, receiver=receiver, timeout=60.0, want_monitor=True)
    assert len(wakes) == 2000
    due, period, t = [], barrier.HELLO_PERIOD, 0.0  # the schedule, computed here: 0, 0.02, 0.05, 0.095, ...
    while t < 2.0:
        due.append(t)
        t += period
        period = min(1.5 * period, barrier.HELLO_MAX)
    telemetry = [s for s in sent if s == "tel"]
    assert abs(len(telemetry) - len(due)) <= 1, (len(telemetry), len(due))
    assert len(due) < 20  # against 2000 wake-ups
    assert all(0.0 <= w <= barrier.HELLO_MAX for w in wakes)  # never a wait past the next hello


def test_a_barrier_that_watched_its_neighbours_names_the_missing_agents_of_the_whole_run():
    """Agent 1 watched agents 1, 2 and 4 only; the one query at its timeout found 3 alive but not ready, 5
    absent, 6 on another scenario digest and a token of agent 99, no agent of the scenario (ignored)."""
    from types import SimpleNamespace

    from agent_runtime.agent.barrier import missing
    from agent_runtime.contract import keys
    from agent_runtime.contract.presence import Presence

    p = Presence([1, 2, 3, 4, 5, 6], "dg")
    for j in (1, 2, 4):
        p.update(keys.Token(keys.TokenKind.ALIVE, j, "dg"), True)
        p.update(keys.Token(keys.TokenKind.READY, j, None), True)
    receiver = SimpleNamespace(presence=p, env=SimpleNamespace(digest="dg"), slots=SimpleNamespace(hello={2, 4}))
    everyone = [keys.Token(keys.TokenKind.ALIVE, 3, "dg"), keys.Token(keys.TokenKind.ALIVE, 6, "other"),
                keys.Token(keys.TokenKind.ALIVE, 99, "other"), keys.Token(keys.TokenKind.READY, 99, None)]
    text = missing(1, [1, 2, 3, 4, 5, 6], [2, 4], receiver, True, everyone)
    assert "agents [5, 6] are not present" in text
    assert "agents [3] are not ready" in text
    assert "agent 6 runs scenario digest other, this agent has dg" in text
    assert "99" not in text and "the monitor is not present" in text
    # without the query, what its own tokens show: everyone beyond its neighbours looks absent
    assert "agents [3, 5, 6] are not present" in missing(1, [1, 2, 3, 4, 5, 6], [2, 4], receiver, True)
