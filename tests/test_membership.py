"""Open membership, pure: the survivors' flow bookkeeping, checked against quantities computed here."""
from __future__ import annotations

import numpy as np
import pytest

from agent_runtime.contract.protocol import Reject
from agent_runtime.core import lockstep, network
from agent_runtime.core.agent_designs import dynamics_of
from agent_runtime.core.errors import ScenarioError, WireError
from agent_runtime.core.membership import EdgeBook, EdgeLife, plan_from_scenario
from agent_runtime.core.scenario import load_scenario, scenario_from_dict
from tests.procs import SCENARIOS

MEMBERSHIP = SCENARIOS / "membership.toml"


def y0_of(spec, i):
    a = spec.agent(i)
    return float((np.asarray(a.plant.C) @ np.asarray(a.x0))[0])


def test_survivors_reach_the_average_of_their_own_entry_values_per_component():
    spec = load_scenario(MEMBERSHIP)
    res = network.simulate(spec, dynamics_of(spec))
    # computed here: 6 enters at t = 4 with its own output (its plant started at x0 then), 3 leaves at 12
    left = np.mean([y0_of(spec, 1), y0_of(spec, 2)])
    right = np.mean([y0_of(spec, 4), y0_of(spec, 5), y0_of(spec, 6)])
    final = res.y[-1, :, 0]
    for i, target in ((1, left), (2, left), (4, right), (5, right), (6, right)):
        assert abs(final[spec.ids.index(i)] - target) < 1e-6, (i, final, left, right)
    assert np.isnan(final[spec.ids.index(3)]), "agent 3 is gone at the end"
    assert np.isnan(res.y[: 400, spec.ids.index(6), 0]).all() and not np.isnan(res.y[400, spec.ids.index(6), 0])


def test_the_survivors_sum_equals_their_entry_values_after_every_change():
    spec = load_scenario(MEMBERSHIP)
    res = network.simulate(spec, dynamics_of(spec))
    z = res.z[:, :, 0]
    k_join, k_leave = 400, 1200
    members_before = [1, 2, 3, 4, 5]
    idx = [spec.ids.index(i) for i in members_before]
    assert abs(z[k_join - 1, idx].sum() - sum(y0_of(spec, i) for i in members_before)) < 1e-12
    all_six = [spec.ids.index(i) for i in spec.ids]
    assert abs(z[k_leave - 1, all_six].sum() - sum(y0_of(spec, i) for i in spec.ids)) < 1e-12
    for part in ([1, 2], [4, 5, 6]):
        cols = [spec.ids.index(i) for i in part]
        drift = np.abs(z[k_leave + 1:, cols].sum(axis=1) - sum(y0_of(spec, i) for i in part)).max()
        assert drift < 1e-12, (part, drift)


def test_flows_are_exact_negatives_on_both_ends_of_an_edge():
    spec = load_scenario(MEMBERSHIP, t_final=10.0)
    dyn = dynamics_of(spec)
    plan = plan_from_scenario(spec)
    flows: dict = {}
    members = [network.member(spec, i, dyn[i]) for i in spec.ids]
    lockstep.run_lockstep(members, {i: network.initial_state(spec, i, dyn[i]) for i in spec.ids}, h=spec.h,
                          n_steps=spec.n_steps, switches={0: 0}, exchange=lockstep.InMemoryExchange(),
                          links=plan.links(), flows=flows, windows=plan.windows)
    pairs = [(i, j) for i in flows for j in flows[i]]
    assert pairs, flows
    for i, j in pairs:
        assert flows[j][i] == -flows[i][j], (i, j)  # bit for bit
        assert flows[i][j] != 0.0


def test_an_edge_book_lives_and_ends_by_stage():
    book = EdgeBook(1)
    book.start(2, 0)
    assert book.live(1, 2, 5, 3)
    book.end(2, 7, 2)
    assert book.live(1, 2, 7, 1) and not book.live(1, 2, 7, 2) and not book.live(1, 2, 8, 0)
    assert book.ended(1, 7) == [2] and book.ended(1, 6) == []
    book.start(2, 20)
    assert book.live(1, 2, 20, 0) and not book.live(1, 2, 19, 3)
    back = EdgeBook.from_records(1, book.records())
    assert back.records() == book.records()


def test_a_scheduled_end_keeps_the_edge_open_until_it_comes_and_an_earlier_departure_moves_it():
    book = EdgeBook(1)
    book.lives[2] = [EdgeLife((0, 0), (1200, 0))]  # a leave_at of agent 2
    assert book.is_open(2, 0) and book.is_open(2, 1199) and not book.is_open(2, 1200)
    assert book.end(2, 500, 2)  # it crashed before its scheduled leave
    assert book.lives[2][-1].end == (500, 2) and not book.is_open(2, 501)
    assert not book.end(2, 900, 0)  # a later notice changes nothing
    assert book.lives[2][-1].end == (500, 2)


def test_continue_is_refused_on_directed_graphs_and_timed_changes_need_it():
    raw = {"h": 0.01, "t_final": 2.0, "on_departure": "continue",
           "agents": [{"id": i, "A": [[-1.0]], "B": [[1.0]], "C": [[1.0]], "x0": [float(i)]} for i in (1, 2, 3)],
           "topology": {"graphs": {"ring": {"preset": "directed_ring"}}}}
    with pytest.raises(ScenarioError) as info:
        scenario_from_dict(raw)
    assert '"continue" needs undirected graphs' in str(info.value) and "one-way" in str(info.value)
    raw["on_departure"] = "stop"
    raw["topology"] = {"graphs": {"p": {"undirected": [[1, 2], [2, 3]]}}}
    raw["agents"][1]["leave_at"] = 1.0
    with pytest.raises(ScenarioError, match='needs on_departure = "continue"'):
        scenario_from_dict(raw)
    raw["on_departure"] = "continue"
    raw["agents"][1]["leave_at"] = 1.005
    with pytest.raises(ScenarioError, match="whole number of steps"):
        scenario_from_dict(raw)
    raw["agents"][1]["leave_at"] = 1.0
    raw["agents"][1]["join_at"] = 1.5
    with pytest.raises(ScenarioError, match="must come before leave_at"):
        scenario_from_dict(raw)


# --------------------------------------------------------------------------- the monitor follows membership


def rows(spec, res, i, k0, k1, seq, inc=1):
    from agent_runtime.contract.protocol import TelemetryBatch

    n = spec.ids.index(i)
    ks = range(k0, k1)
    return TelemetryBatch(i, inc, seq, k0, [k * spec.h for k in ks], [float(res.y[k, n, 0]) for k in ks],
                          [float(res.z[k, n, 0]) for k in ks], [float(res.u[k, n, 0]) for k in ks], None, None)


def test_the_ledger_expects_each_agent_only_while_it_is_a_member_and_targets_its_component():
    from agent_runtime.monitor.ledger import TelemetryLedger

    spec = load_scenario(MEMBERSHIP)
    res = network.simulate(spec, dynamics_of(spec))
    led = TelemetryLedger(spec)
    assert led.lives[6][0].first == 400 and led.lives[3][0].last == 1199
    for i in spec.ids:
        first, last = spec.window(i)
        led.add(rows(spec, res, i, first, last + 1, seq=0))
    assert led.complete
    out = led.complete_rows()
    assert out is not None and len(out.t) == spec.n_steps + 1
    left = np.mean([y0_of(spec, 1), y0_of(spec, 2)])
    k_end = spec.n_steps
    targets = led.targets_at(k_end)
    assert targets[1][0] == pytest.approx(left, rel=1e-15) and targets[4][0] == targets[6][0]
    assert led.components_at(k_end) == [[1, 2], [4, 5, 6]] and led.components_at(1000) == [[1, 2, 3, 4, 5, 6]]
    assert out.max_abs_error[-1] < 1e-6  # e_i against its own component's average
    assert np.abs(out.drift[1201:]).max() < 1e-12


def test_a_departure_reported_by_a_neighbour_ends_what_is_expected_of_the_departed():
    from agent_runtime.monitor.ledger import TelemetryLedger

    spec = load_scenario(SCENARIOS / "membership-ring.toml", t_final=2.0)
    res = network.simulate(spec, dynamics_of(spec))
    for rejoin in (True, False):
        led = TelemetryLedger(spec, rejoin=rejoin)
        for i in spec.ids:
            led.add(rows(spec, res, i, 0, 101 if i == 4 else 201, seq=0))  # agent 4's telemetry stops at step 100
        assert not led.complete and led.complete_rows().t[-1] == pytest.approx(1.0)
        led.departed(4, 130, "reported by agent 3")
        assert led.complete and "agent 4 left" in led.membership_log[0]
        assert led.complete_rows().t[-1] == pytest.approx(2.0)
        restart = rows(spec, res, 4, 150, 201, seq=0, inc=99)  # a new incarnation after its departure
        if rejoin:  # secure mode (or --allow-insecure-rejoin): a restart, a new life
            led.add(restart)
            assert len(led.lives[4]) == 2 and led.lives[4][1].first == 150
        else:  # plain TCP: nothing proves it is agent 4
            with pytest.raises(WireError) as err:
                led.add(restart)
            assert err.value.reason is Reject.REJOIN and "nothing proves that it is agent 4" in str(err.value)
            assert len(led.lives[4]) == 1 and not led.conflicts


def test_simulate_prints_each_final_component_against_its_own_average(capsys):
    import argparse

    from agent_runtime import cli

    args = argparse.Namespace(scenario=str(MEMBERSHIP), controller=None, t_final=None, csv=None)
    assert cli.simulate.cmd_simulate(args) == 0
    out = capsys.readouterr().out
    assert "agent   6: y(T)" in out and "joins at t = 4" in out and "leaves at t = 12" in out, out
    assert "component [1, 2]: the average of its own entry values [0.5]" in out, out
    assert "component [4, 5, 6]" in out and "nan" not in out, out


def test_a_life_that_left_no_record_is_inferred_from_the_neighbours_books_and_replayed():
    """Agent 1 left at step 100 (its record); a process on its key then had edges with 2 and 6 for steps
    150-199 and wrote no record (a fake let in with --allow-insecure-rejoin, or a restart killed): the plan
    has that life too, the reference replays it from agent 1's initial state, and no id is missing."""
    from agent_runtime.core.membership import plan_from_records

    spec = load_scenario(SCENARIOS / "membership-ring.toml", t_final=3.0)
    n = spec.n_steps
    ring = {1: (2, 6), 2: (1, 3), 3: (2, 4), 4: (3, 5), 5: (4, 6), 6: (5, 1)}
    records = {i: {"first": 0, "last": n, "joined": False, "edges": {str(j): [[0, 0, None, None]] for j in ring[i]}}
               for i in (3, 4, 5)}
    for i in (2, 6):
        other = 3 if i == 2 else 5
        records[i] = {"first": 0, "last": n, "joined": False,
                      "edges": {"1": [[0, 0, 100, 0], [150, 0, 200, 0]], str(other): [[0, 0, None, None]]}}
    records[1] = {"first": 0, "last": 99, "joined": False, "edges": {"2": [[0, 0, 100, 0]], "6": [[0, 0, 100, 0]]}}
    plan = plan_from_records(spec, records)
    assert plan.spans(1) == [(0, 99), (150, 199)] and plan.unrecorded == {1: [(150, 199)]}
    assert [(life.start, life.end) for life in plan.books[1].lives[2]] == [((0, 0), (100, 0)), ((150, 0), (200, 0))]
    assert plan.members_at(120) == [2, 3, 4, 5, 6] and 1 in plan.members_at(150)
    res = network.simulate(spec, dynamics_of(spec), plan=plan)
    one = spec.ids.index(1)
    assert np.isnan(res.z[100:150, one, 0]).all() and not np.isnan(res.z[150:200, one, 0]).any()
    assert res.z[150, one, 0] == y0_of(spec, 1)  # the second life enters afresh from agent 1's initial state
    survivors = [2, 3, 4, 5, 6]  # every flow of both lives of agent 1 left their z: their own sum, exact
    total = sum(res.z[-1, spec.ids.index(i), 0] for i in survivors)
    assert abs(total - sum(y0_of(spec, i) for i in survivors)) < 1e-12
    plain = plan_from_records(spec, {**records, 1: None})  # no record of agent 1 at all: both lives inferred
    assert plain.spans(1) == [(0, 99), (150, 199)]
