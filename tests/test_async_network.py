"""The asynchronous network in one process: the invariant at every instant, the exact average, the replay.

Nothing here trusts the bookkeeping under test: the invariant is recomputed from the raw log (what
each agent published, which message of each neighbour its record says it used, its z at that
moment) with ``math.fsum``; the target comes from the plants and initial states of the scenario
alone; the replay rebuilds every trajectory from the records and compares the bits.
"""
from __future__ import annotations

import dataclasses
import math
from pathlib import Path

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from agent_runtime.core.agent_designs import dynamics_of
from agent_runtime.core.async_faults import FaultSpec, LinkCut
from agent_runtime.core.async_flows import AsyncRecord
from agent_runtime.core.async_network import async_setups, initial_states, simulate_async
from agent_runtime.core.async_replay import ReplayError, published_lookup, replay_agent, replay_network, same_bits
from agent_runtime.core.scenario import load_scenario

HERE = Path(__file__).resolve().parent
SMALL = HERE / "data" / "async-small.toml"
MIMO = HERE.parent / "scenarios" / "mimo.toml"
EPS = 2.0 ** -52
FAULTS = FaultSpec(loss=0.3, delay_ms=(0.0, 50.0), clock_drift=0.01, fault_seed=7)


@pytest.fixture(scope="module")
def small():
    spec = load_scenario(SMALL)
    return spec, dynamics_of(spec)


@pytest.fixture(scope="module")
def run(small):
    spec, dyn = small
    return simulate_async(spec, dyn, FAULTS)


def target_from_the_initial_outputs(spec) -> np.ndarray:
    """sum w_i C_i x_i(0) / sum w_i, from the scenario's plants and initial states alone."""
    w = np.array(spec.weights if spec.weights else [1.0] * len(spec.ids))
    y0 = np.array([np.asarray(a.plant.C) @ np.asarray(a.x0) for a in spec.agents])
    return (w[:, None] * y0).sum(axis=0) / w.sum()


def invariant_at_every_event(spec, res) -> list[tuple[float, float, float]]:
    """(time, |sum w_i z_i + mass in flight - sum w_i z_i(0)|, the round-off bound) after every agent event.

    Each agent's snapshot after an event: its z (from its trajectory), the flows it last published,
    the message of each neighbour its record says it used.  The mass in flight on i -> j is what i
    last published as P_ij minus what the message j used says P_ij was.
    """
    w = {i: spec.weight(i) for i in spec.ids}
    m = len(res.runs[spec.ids[0]].final_z)
    events = []
    for i, r in res.runs.items():
        zs = r.states[:, -m:]
        events.append((r.published_at[0], i, zs[0], 0, ()))
        for k, used in enumerate(r.record.steps):
            events.append((r.published_at[k + 1], i, zs[k + 1], k + 1, used))
        last = r.steps
        for t, z, used in zip(r.settle_times, r.settle_z, r.record.settles):
            events.append((t, i, np.array(z), last, used))
    events.sort(key=lambda e: e[0])
    now = {i: (res.runs[i].states[0, -m:], 0, ()) for i in spec.ids}  # z, own sequence, used
    start = [math.fsum(w[i] * float(res.runs[i].states[0, -m + c]) for i in spec.ids) for c in range(m)]
    out = []
    for t, i, z, seq, used in events:
        now[i] = (z, seq, used)
        for c in range(m):
            terms = [w[j] * float(now[j][0][c]) for j in spec.ids]
            for j in spec.ids:  # receiver j, sender s: + P_sj (what s published last) - P_sj (what j used)
                for s, inc, used_seq in now[j][2]:
                    terms.append(-res.runs[s].published[used_seq].flow_to(j, 0, m)[c])
                mine = res.runs[j].published[now[j][1]]
                terms += [p[c] for k, _, p in mine.flows]
            err = abs(math.fsum(terms) - start[c])
            bound = 3 * EPS * math.fsum(abs(w[j] * float(now[j][0][c])) for j in spec.ids)
            out.append((t, err, bound))
    return out


def test_the_invariant_holds_at_every_instant_whatever_is_lost_delayed_or_reordered(small, run) -> None:
    spec, _ = small
    c = run.counters
    assert c.lost > 1000 and c.superseded > 1000 and c.delayed > 1000  # the faults really happened
    checks = invariant_at_every_event(spec, run)
    assert len(checks) == sum(r.steps + 1 + len(r.settle_times) for r in run.runs.values()) > 9000
    worst = max(checks, key=lambda x: x[1] - x[2])
    assert all(err <= bound for _, err, bound in checks), worst


def test_after_the_flush_the_sum_is_exact_and_nothing_is_in_flight(small, run) -> None:
    spec, _ = small
    assert run.flush_complete and run.in_flight == 0.0
    assert all(r.unflushed == {} for r in run.runs.values())
    assert run.drift <= 1e-12
    w = np.array(spec.weights)
    z_end = math.fsum(wi * float(r.final_z[0]) for wi, r in zip(w, run.runs.values()))
    z_start = math.fsum(wi * float(r.states[0, -1]) for wi, r in zip(w, run.runs.values()))
    assert abs(z_end - z_start) <= 1e-12 * math.fsum(abs(wi * float(r.states[0, -1])) for wi, r in
                                                     zip(w, run.runs.values()))


def test_the_outputs_reach_the_weighted_average_of_the_initial_outputs(small, run) -> None:
    spec, dyn = small
    target = target_from_the_initial_outputs(spec)
    assert np.abs(run.target - target).max() <= 1e-15
    y_end = np.array([dyn[i].output(run.runs[i].states[-1]) for i in spec.ids])
    assert np.abs(y_end - target).max() <= 1e-6
    assert np.abs(np.array([r.final_z for r in run.runs.values()]) - target).max() <= 1e-6
    y0 = np.array([dyn[i].output(run.runs[i].states[0]) for i in spec.ids])
    assert np.ptp(y0) > 0.5  # there was something to agree on
    assert run.largest_error == pytest.approx(float(np.abs(y_end - target).max()), rel=0, abs=0)


def test_every_agent_ran_on_its_own_clock_and_step(small, run) -> None:
    spec, _ = small
    rates = {r.rate for r in run.runs.values()}
    assert len(rates) == len(spec.ids) and all(0.99 <= x <= 1.01 for x in rates)
    for i, r in run.runs.items():
        assert r.h == spec.h_of(i) and r.steps == round(spec.t_final / r.h)
        expect = r.start + np.arange(r.steps) * r.h / r.rate  # step k at local time k h
        assert np.abs(r.published_at[1:] - expect).max() <= 1e-9
    assert {r.h for r in run.runs.values()} == {0.005, 0.01, 0.02}


def test_the_naive_baseline_on_the_same_seeds_agrees_on_a_biased_value(small, run) -> None:
    spec, dyn = small
    naive = simulate_async(spec, dyn, FAULTS, naive=True)
    assert naive.counters.lost == pytest.approx(run.counters.lost, rel=0.02)  # the same fates, minus the flush
    target = target_from_the_initial_outputs(spec)
    y_end = np.array([dyn[i].output(naive.runs[i].states[-1]) for i in spec.ids])
    assert np.ptp(y_end) < 1e-5  # it does reach a consensus
    assert np.abs(y_end - target).min() > 1e-4  # ... on a value that is not the average
    assert naive.drift > 1e-4 and run.drift <= 1e-12


def test_the_naive_baseline_drifts_even_without_faults(small) -> None:
    """Stale copies alone (one step of age) break the antisymmetry of the edges: the sum moves."""
    spec, dyn = small
    res = simulate_async(spec, dyn, FaultSpec(), naive=True, t_final=4.0)
    assert res.drift > 1e-4  # measured 2.3e-3
    exact = simulate_async(spec, dyn, FaultSpec(), t_final=4.0)
    assert exact.drift <= 1e-12 and exact.flush_complete


def test_the_replay_of_the_records_alone_reproduces_every_trajectory_bit_for_bit(small, run) -> None:
    spec, dyn = small
    setups, s0 = async_setups(spec, dyn), initial_states(spec, dyn)
    again = replay_network(setups, s0, {i: r.record for i, r in run.runs.items()})
    for i, r in run.runs.items():
        assert same_bits(again[i].states, r.states), i
        assert again[i].published == r.published and again[i].final_z == r.final_z
        assert again[i].settle_z == r.settle_z


def test_one_agent_replayed_from_its_neighbours_published_values_is_bit_identical(small, run) -> None:
    spec, dyn = small
    setups, s0 = async_setups(spec, dyn), initial_states(spec, dyn)
    lookup = published_lookup({i: r.published for i, r in run.runs.items()})
    for i, r in run.runs.items():
        assert same_bits(replay_agent(setups[i], s0[i], r.record, lookup).states, r.states), i


def test_a_record_that_changed_replays_to_other_numbers_or_is_refused(small, run) -> None:
    spec, dyn = small
    setups, s0 = async_setups(spec, dyn), initial_states(spec, dyn)
    r = run.runs[3]
    lookup = published_lookup({i: x.published for i, x in run.runs.items()})
    steps = list(r.record.steps)
    k = next(k for k, used in enumerate(steps) if used and used[0][2] > 2 and k > 100)
    (j, inc, seq), *rest = steps[k]
    changed = AsyncRecord(3, steps[:k] + [((j, inc, seq - 1), *rest)] + steps[k + 1:], list(r.record.settles))
    with pytest.raises(ReplayError, match=rf"agent 3, step {k}: its record names message {seq - 1} of agent {j}"):
        replay_agent(setups[3], s0[3], changed, lookup)  # a sequence going back: it could not have used it
    later = AsyncRecord(3, steps[:k] + [((j, inc, seq + 1), *rest)] + steps[k + 1:k + 1], [])
    replayed = replay_agent(dataclasses.replace(setups[3], n_steps=k + 2), s0[3], later, lookup)
    assert not same_bits(replayed.states[k + 1], r.states[k + 1])
    nowhere = AsyncRecord(3, steps[:k] + [((j, inc, 10 ** 6), *rest)], [])
    with pytest.raises(ReplayError, match="which was not published"):
        replay_agent(setups[3], s0[3], nowhere, lookup)


def test_the_same_fault_seed_gives_the_same_run_and_another_one_another(small, run) -> None:
    spec, dyn = small
    short = dataclasses.replace(FAULTS)
    a = simulate_async(spec, dyn, short, t_final=2.0)
    b = simulate_async(spec, dyn, short, t_final=2.0)
    c = simulate_async(spec, dyn, dataclasses.replace(FAULTS, fault_seed=8), t_final=2.0)
    assert all(same_bits(a.runs[i].states, b.runs[i].states) for i in spec.ids) and a.counters == b.counters
    assert not all(same_bits(a.runs[i].states, c.runs[i].states) for i in spec.ids)
    assert all(same_bits(a.runs[i].states[0], c.runs[i].states[0]) for i in spec.ids)  # x0: the scenario's seed


def test_a_link_cut_for_seconds_is_ridden_out_and_the_average_is_exact(small) -> None:
    spec, dyn = small
    cut = dataclasses.replace(FAULTS, cuts=(LinkCut(2, 4, 2.0, 7.0), LinkCut(1, 5, 3.0, 6.0)))
    res = simulate_async(spec, dyn, cut)
    assert res.counters.cut > 1000
    assert res.max_age > 4.0  # values five seconds old were used
    assert res.flush_complete and res.drift <= 1e-12
    assert res.largest_error <= 1e-6


def test_what_cannot_be_flushed_is_reported_with_its_size(small) -> None:
    spec, dyn = small
    # the link 2 - 4 goes down for good just before the end: the last flows on it never arrive
    f = dataclasses.replace(FAULTS, cuts=(LinkCut(2, 4, 15.5, 1e9),), flush_timeout=1.0)
    res = simulate_async(spec, dyn, f)
    assert not res.flush_complete and res.in_flight > 0
    assert set(res.runs[2].unflushed) == {4} and set(res.runs[4].unflushed) == {2}
    assert all(not r.unflushed for i, r in res.runs.items() if i not in (2, 4))
    # the mass in flight is exactly what the sum misses: sum w_i z_i + in flight = sum w_i z_i(0)
    w = np.array(spec.weights)
    start = math.fsum(wi * float(r.states[0, -1]) for wi, r in zip(w, res.runs.values()))
    end = [wi * float(r.final_z[0]) for wi, r in zip(w, res.runs.values())]
    own24 = res.runs[2].published[-1].flow_to(4, 0, 1)[0]
    own42 = res.runs[4].published[-1].flow_to(2, 0, 1)[0]
    seen24, seen42 = _held_at_the_end(res, 4, 2), _held_at_the_end(res, 2, 4)
    assert abs(math.fsum(end + [own24, -seen24, own42, -seen42]) - start) <= 3 * EPS * math.fsum(map(abs, end))
    # what each end reports is what its neighbour did not acknowledge: at least what did not arrive
    assert res.runs[2].unflushed[4] >= abs(own24 - seen24) > 0
    assert res.runs[4].unflushed[2] >= abs(own42 - seen42) > 0
    # without the flush the sum misses exactly that mass (small: the flows are small once converged)
    scale = math.fsum(abs(wi * float(r.states[0, -1])) for wi, r in zip(w, res.runs.values()))
    missing = abs(math.fsum([own24, -seen24, own42, -seen42]))
    assert res.drift > 0 and abs(res.drift * scale - missing) <= 4 * EPS * math.fsum(map(abs, end))


def _held_at_the_end(res, receiver: int, sender: int) -> float:
    """What the receiver's last record entry says it used of the sender's flow to it."""
    r = res.runs[receiver]
    last = (r.record.settles or r.record.steps)[-1]
    (seq,) = [s for j, _, s in last if j == sender]
    return res.runs[sender].published[seq].flow_to(receiver, 0, 1)[0]


def test_survivors_of_a_departure_reach_the_average_of_their_own_entry_values(small) -> None:
    spec, dyn = small
    res = simulate_async(spec, dyn, FAULTS, departures={3: 4.0})
    survivors = [1, 2, 4, 5]  # still connected: 1-2, 2-4, 4-5, 5-1
    w = {i: spec.weight(i) for i in spec.ids}
    y0 = {a.id: float((np.asarray(a.plant.C) @ np.asarray(a.x0))[0]) for a in spec.agents}
    value = sum(w[i] * y0[i] for i in survivors) / sum(w[i] for i in survivors)
    assert res.runs[3].departed == 4.0 and res.flush_complete
    total = math.fsum(w[i] * res.runs[i].final_z[0] for i in survivors)
    assert abs(total - math.fsum(w[i] * y0[i] for i in survivors)) <= 1e-12 * sum(w[i] * abs(y0[i]) for i in survivors)
    for i in survivors:
        assert abs(float(dyn[i].output(res.runs[i].states[-1])[0]) - value) <= 1e-6, i
    assert abs(value - target_from_the_initial_outputs(spec)[0]) > 1e-3  # the departure changed the average
    setups, s0 = async_setups(spec, dyn), initial_states(spec, dyn)
    again = replay_network(setups, s0, {i: r.record for i, r in res.runs.items()})
    assert all(same_bits(again[i].states, res.runs[i].states) for i in survivors)


def test_a_scheduled_join_and_leave_on_the_agents_own_clocks_keep_the_finishers_sum_exact(tmp_path) -> None:
    text = SMALL.read_text().replace('timing = "async"', 'timing = "async"\non_departure = "continue"', 1)
    text = text.replace("id = 3\n", "id = 3\nleave_at = 4.0\n", 1).replace("id = 5\n", "id = 5\njoin_at = 2.0\n", 1)
    (tmp_path / "members.toml").write_text(text)
    spec = load_scenario(tmp_path / "members.toml", t_final=20.0)
    dyn = dynamics_of(spec)
    res = simulate_async(spec, dyn, FAULTS)
    h3, h5 = spec.h_of(3), spec.h_of(5)
    joiner, leaver = res.runs[5], res.runs[3]
    # the joiner enters at its step 2 / h_5 from x0, z = y there; the leaver publishes its state at t = 4, then goes
    assert joiner.first == round(2.0 / h5) and joiner.published[0].seq == joiner.first
    assert joiner.published[0].t == 2.0 and joiner.t_local[0] == 2.0
    assert same_bits(joiner.states[0], dyn[5].initial_state(spec.agent(5).x0, spec.agent(5).xi0))
    assert leaver.departed is not None and leaver.steps == round(4.0 / h3) and not leaver.published[-1].final
    for i in (1, 4):  # agent 5's neighbours used nothing of it before it entered
        assert min(seq for used in res.runs[i].record.steps for j, _, seq in used if j == 5) >= joiner.first
    finishers = [1, 2, 4, 5]
    w = {i: spec.weight(i) for i in spec.ids}
    y0 = {a.id: float((np.asarray(a.plant.C) @ np.asarray(a.x0))[0]) for a in spec.agents}
    value = math.fsum(w[i] * y0[i] for i in finishers) / math.fsum(w[i] for i in finishers)
    total = math.fsum(w[i] * res.runs[i].final_z[0] for i in finishers)
    assert abs(total - math.fsum(w[i] * y0[i] for i in finishers)) <= 1e-12 * sum(w[i] * abs(y0[i]) for i in finishers)
    for i in finishers:
        assert abs(float(dyn[i].output(res.runs[i].states[-1])[0]) - value) <= 1e-6, i
    assert res.flush_complete and abs(res.largest_error) <= 1e-6
    again = replay_network(async_setups(spec, dyn), initial_states(spec, dyn),
                           {i: r.record for i, r in res.runs.items()})
    assert all(same_bits(again[i].states, res.runs[i].states) for i in spec.ids)


def test_staggered_starts_and_several_output_channels(small) -> None:
    spec = load_scenario(MIMO, timing="async", t_final=3.0)
    dyn = dynamics_of(spec)
    res = simulate_async(spec, dyn, FAULTS, starts={1: 0.0, 2: 0.4, 3: 1.1, 4: 0.05})
    assert res.flush_complete and res.drift <= 1e-12 and res.z_final.shape == (4, 2)
    checks = invariant_at_every_event(spec, res)
    assert all(err <= bound for _, err, bound in checks)
    again = replay_network(async_setups(spec, dyn), initial_states(spec, dyn),
                           {i: r.record for i, r in res.runs.items()})
    assert all(same_bits(again[i].states, res.runs[i].states) for i in spec.ids)


@settings(max_examples=12, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(loss=st.floats(0.0, 0.8), hi=st.floats(0.0, 200.0), drift=st.floats(0.0, 0.05),
       seed=st.integers(0, 2**32), naive=st.booleans())
def test_any_faults_keep_the_sum_exact_after_the_flush_and_the_replay_bit_identical(small, loss, hi, drift, seed,
                                                                                     naive) -> None:
    spec, dyn = small
    f = FaultSpec(loss=loss, delay_ms=(0.0, hi), clock_drift=drift, fault_seed=seed, flush_timeout=20.0)
    res = simulate_async(spec, dyn, f, t_final=1.0, naive=naive)
    if not naive:
        assert res.flush_complete and res.in_flight == 0.0 and res.drift <= 1e-12
    again = replay_network(async_setups(spec, dyn, naive=naive, t_final=1.0), initial_states(spec, dyn),
                           {i: r.record for i, r in res.runs.items()})
    assert all(same_bits(again[i].states, res.runs[i].states) for i in spec.ids)


def test_the_simulate_command_says_it_is_the_asynchronous_simulation_with_the_faults_given(capsys) -> None:
    import argparse

    from agent_runtime import cli

    args = argparse.Namespace(scenario=str(SMALL), controller=None, t_final=4.0, csv=None, loss=0.2,
                              delay_ms="0:30", clock_drift=0.01, fault_seed=2, naive=False)
    assert cli.simulate.cmd_simulate(args) == 0
    out = capsys.readouterr().out
    assert out.startswith("asynchronous in-process simulation (cumulative flows): async-small, 5 agents on their "
                          "own clocks, own steps h in {0.005, 0.01, 0.02}, t_final = 4")
    assert "  faults: loss 0.2, delay 0-30 ms, clock drift +-0.01, fault seed 2\n" in out
    assert "flush: complete" in out and "replay of every agent's recorded inputs: bit-identical" in out
    drift = float(out.split("relative drift of sum w_i z_i after the flush = ")[1].split()[0])
    assert drift <= 1e-12
    assert cli.simulate.cmd_simulate(argparse.Namespace(**{**vars(args), "naive": True})) == 0
    naive = capsys.readouterr().out
    assert "(the naive baseline (last received z_j used directly, no flows))" in naive
    assert float(naive.split("relative drift of sum w_i z_i after the flush = ")[1].split()[0]) > 1e-6


def test_the_fault_flags_parse_and_bad_ones_are_listed_at_once(capsys) -> None:
    from agent_runtime import cli

    args = cli.build_parser().parse_args(["simulate", str(SMALL), "--loss", "0.25", "--delay-ms", "5:40",
                                          "--clock-drift", "0.02", "--fault-seed", "9"])
    from agent_runtime.cli.common import faults_of

    assert faults_of(args, [1, 2, 3, 4, 5]) == FaultSpec(loss=0.25, delay_ms=(5.0, 40.0), clock_drift=0.02,
                                                         fault_seed=9)
    assert cli.main(["simulate", str(SMALL), "--loss", "1", "--delay-ms", "40:5", "--fault-seed", "-3"]) == 2
    err = capsys.readouterr().err
    assert "3 problem(s) with the injected faults" in err
    assert "--loss: expected a probability in [0, 1)" in err and "--delay-ms: expected LO:HI" in err
    assert "--fault-seed: expected an integer in [0, 2**63), found -3" in err
    lockstep = HERE.parent / "scenarios" / "mimo.toml"
    assert cli.main(["simulate", str(lockstep), "--loss", "0.1"]) == 2
    assert '--loss: for timing = "async" only' in capsys.readouterr().err


def test_bad_simulation_options_are_listed_at_once(small) -> None:
    from agent_runtime.core.errors import ConsensusError

    spec, dyn = small
    with pytest.raises(ConsensusError) as info:
        simulate_async(spec, dyn, starts={9: 1.0, 2: -1.0}, departures={3: math.inf}, detect=math.nan)
    assert info.value.problems == (
        "start of agent 9: expected a finite time >= 0 s of an agent of the scenario, found 1.0",
        "start of agent 2: expected a finite time >= 0 s of an agent of the scenario, found -1.0",
        "departure of agent 3: expected a finite time >= 0 s of an agent of the scenario, found inf",
        "detect: expected a finite delay >= 0 s, found nan")


def test_without_faults_no_value_used_is_older_than_its_senders_step(small) -> None:
    spec, dyn = small
    res = simulate_async(spec, dyn, FaultSpec(clock_drift=0.01, fault_seed=3), t_final=2.0)
    # with nothing lost or delayed, the newest value of j is at most one of j's steps old
    bound = max(r.h / r.rate for r in res.runs.values())
    assert 0.0 < res.max_age <= bound + 1e-12, (res.max_age, bound)
    assert res.counters.lost == res.counters.delayed == res.counters.superseded == 0


def test_the_lockstep_reference_refuses_an_async_scenario_naming_it():
    from agent_runtime.core.agent_designs import dynamics_of
    from agent_runtime.core.errors import ConsensusError
    from agent_runtime.core.network import simulate
    from agent_runtime.core.scenario import load_scenario

    spec = load_scenario(Path(__file__).resolve().parents[1] / "scenarios" / "async.toml")
    with pytest.raises(ConsensusError) as e:
        simulate(spec, dynamics_of(spec))
    assert "timing is 'async', expected 'lockstep'" in str(e.value) and "'async'" in str(e.value)
