"""The runtime's bookkeeping, pure: stage slots, presence, the monitor's ledger, shared options, the kernel."""
from __future__ import annotations

import argparse
import queue
import threading

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from agent_runtime.agent.slots import Offer, StageSlots
from agent_runtime.agent.streams import KeyStreams, Seen
from agent_runtime.contract import keys, protocol
from agent_runtime.contract.presence import Change, Presence
from agent_runtime.contract.protocol import Reject, StageMessage, TelemetryBatch
from agent_runtime.contract.run_options import (AGENT_OPTIONS, CLI_MODULE, MONITOR_OPTIONS, RunOptions,
                                                add_run_arguments, agent_argv, from_args, module_argv, monitor_argv)
from agent_runtime.contract.zenoh_options import ZenohOptions, add_zenoh_arguments, options_from_args
from agent_runtime.core import lockstep, network
from agent_runtime.core.agent_designs import dynamics_of
from agent_runtime.core.errors import WireError
from agent_runtime.core.scenario import load_scenario
from agent_runtime.monitor.ledger import TelemetryLedger
from tests.procs import SCENARIOS


def msg(j=2, inc=1, seq=0, k=0, s=0, z=(0.5,)):
    return StageMessage(j, inc, seq, k, s, tuple(z))


class Path:
    """The receive path's order for a stage value: its key's stream first (incarnation, number), then its slot."""

    def __init__(self, slots: StageSlots) -> None:
        self.slots = slots
        self.streams = KeyStreams()

    def offer(self, m: StageMessage, step: int) -> Offer | Seen:
        seen = self.streams.see(m)
        if seen in (Seen.OTHER, Seen.EARLIER):
            return seen
        return self.slots.offer(m, step, seen is not Seen.AGAIN, self.streams.last_seq(m.sender))


# --------------------------------------------------------------------------- stage slots


def test_a_slot_is_taken_once_and_an_identical_duplicate_is_ignored():
    slots = StageSlots([2, 4], window=6)
    path = Path(slots)
    assert path.offer(msg(seq=0), 0) == Offer.ACCEPTED
    assert slots.get(2, 0, 0) == (0.5,)
    assert path.offer(msg(seq=0), 0) == Offer.DUPLICATE
    assert path.offer(msg(seq=5), 0) == Offer.DUPLICATE  # a replay with a new number, same value
    assert slots.conflict is None


def test_with_open_membership_a_sender_may_repeat_its_value_but_not_replay_it():
    slots = StageSlots([2], window=3, repeats=True)
    path = Path(slots)
    assert path.offer(msg(seq=0), 0) == Offer.ACCEPTED
    assert path.offer(msg(seq=5), 0) == Offer.ACCEPTED  # its repeat while it waits: same value, newer number
    assert path.offer(msg(seq=5), 0) == Offer.DUPLICATE  # that message again: a replay
    assert path.offer(msg(seq=6, z=(0.75,)), 0) == Offer.CONFLICT  # a different value is still a conflict


def test_a_different_value_for_a_filled_slot_is_a_conflict_naming_the_sender():
    slots = StageSlots([2], window=6)
    path = Path(slots)
    path.offer(msg(seq=0, z=(0.5,)), 0)
    assert path.offer(msg(seq=1, z=(0.75,)), 0) == Offer.CONFLICT
    assert "conflicting values for agent 2 at step 0 stage 0" in slots.conflict
    assert "two processes claim id 2" in slots.conflict


def test_a_second_incarnation_of_an_id_is_a_conflict():
    slots = StageSlots([2], window=6)
    path = Path(slots)
    path.offer(msg(inc=1, seq=0, k=protocol.HELLO_STEP, z=()), 0)
    assert path.offer(msg(inc=2, seq=0, k=protocol.HELLO_STEP, z=()), 0) is Seen.OTHER  # receive.py: a conflict


def test_an_older_sequence_number_for_a_new_slot_is_a_second_writer():
    slots = StageSlots([2], window=6)
    path = Path(slots)
    path.offer(msg(seq=10, k=0, s=0), 0)
    assert path.offer(msg(seq=4, k=0, s=1), 0) == Offer.CONFLICT


def test_steps_outside_the_window_are_refused_and_memory_is_bounded():
    slots = StageSlots([2], window=3)
    path = Path(slots)
    assert path.offer(msg(seq=0, k=4), 0) == Offer.AHEAD
    assert path.offer(msg(seq=1, k=3), 0) == Offer.ACCEPTED
    assert path.offer(msg(seq=2, k=2), 10) == Offer.STALE
    for k in range(100):
        path.offer(msg(seq=10 + k, k=k), k)
        slots.forget_before(k)
    assert len(slots.values[2]) <= 4


def stop(j=2, inc=1, seq=0, k=5):
    return protocol.AbortMessage(j, inc, seq, k, protocol.FaultKind.LEFT, None)


def test_one_counter_per_key_whatever_the_type_and_a_gap_then_older_numbers_is_not_a_replay():
    streams = KeyStreams()
    assert streams.see(msg(seq=0)) is Seen.FIRST
    assert streams.see(stop(seq=3)) is Seen.NEXT  # a gap: a full ring drops the oldest, never reorders
    assert streams.see(stop(seq=3)) is Seen.AGAIN and streams.replayed(stop(seq=3))  # the same abort again
    assert streams.see(stop(seq=2)) is Seen.AGAIN and not streams.replayed(stop(seq=2))  # older, never seen
    assert streams.see(stop(seq=3, k=9)) is Seen.AGAIN and not streams.replayed(stop(seq=3, k=9))  # another text
    assert streams.last_seq(2) == 3 and streams.incarnation(2) == 1


def test_another_incarnation_is_other_until_taken_as_a_new_life_then_the_old_one_is_earlier():
    streams = KeyStreams()
    streams.see(msg(inc=1, seq=7))
    assert streams.see(msg(inc=9, seq=0)) is Seen.OTHER
    assert streams.last_seq(2) == 7  # a refused message moves nothing
    streams.new_life(msg(inc=9, seq=0))
    assert streams.incarnation(2) == 9 and streams.last_seq(2) == 0
    assert streams.see(msg(inc=1, seq=8)) is Seen.EARLIER
    assert streams.see(msg(inc=9, seq=1)) is Seen.NEXT
    assert streams.see(msg(inc=5, seq=2)) is Seen.OTHER


def test_the_memory_of_non_stage_messages_is_bounded():
    streams = KeyStreams(memory=4)
    for n in range(10):
        streams.see(stop(seq=n))
    assert len(streams.streams[2].recent) == 4 and not streams.replayed(stop(seq=0)) and streams.replayed(stop(seq=9))


# --------------------------------------------------------------------------- presence


def tok(kind, agent, digest=None):
    return keys.Token(kind, agent, digest)


def test_ids_outside_the_scenario_and_other_digests_do_not_count():
    p = Presence([1, 2, 3], "d")
    assert p.update(tok(keys.TokenKind.ALIVE, 9, "d"), True) is None
    assert p.update(tok(keys.TokenKind.ALIVE, 2, "other"), True) is Change.FOREIGN
    assert p.alive == set() and p.foreign == {2: "other"}
    assert p.update(tok(keys.TokenKind.MONITOR, 0, "other"), True) is None and not p.monitor
    p.update(tok(keys.TokenKind.MONITOR, 0, "d"), True)
    assert p.monitor


def test_a_disappearance_counts_only_for_a_token_seen_appearing():
    p = Presence([1, 2], "d")
    assert p.update(tok(keys.TokenKind.ALIVE, 1, "d"), False) is None  # never seen: ignored
    assert p.gone == set()
    p.update(tok(keys.TokenKind.ALIVE, 1, "d"), True)
    assert p.update(tok(keys.TokenKind.ALIVE, 1, "d"), False) is Change.GONE
    assert p.gone == {1}
    assert p.update(tok(keys.TokenKind.MONITOR, 0, "d"), False) is None  # never seen
    p.update(tok(keys.TokenKind.MONITOR, 0, "d"), True)
    assert p.update(tok(keys.TokenKind.MONITOR, 0, "d"), False) is Change.MONITOR_LOST


def test_a_done_token_that_vanished_still_says_the_agent_finished():
    """The monitor asks ``finished`` when an agent's alive token goes: a done agent's end is no departure."""
    p = Presence([1, 2], "d")
    for kind in (keys.TokenKind.ALIVE, keys.TokenKind.READY, keys.TokenKind.DONE):
        p.update(tok(kind, 1, "d" if kind == keys.TokenKind.ALIVE else None), True)
    assert p.ready == {1} and p.done == {1} and p.finished == {1}
    p.update(tok(keys.TokenKind.DONE, 1), False)
    assert p.update(tok(keys.TokenKind.ALIVE, 1, "d"), False) is Change.GONE
    assert p.done == set() and p.finished == {1} and p.alive == set() and p.gone == {1}
    p.update(tok(keys.TokenKind.DONE, 2), False)  # a done token never seen appearing: nothing
    assert p.finished == {1}


# --------------------------------------------------------------------------- the monitor's ledger


def batch(spec, j, k0, rows, *, seq, inc=1, shift=0.0):
    t = [(k0 + r) * spec.h for r in range(rows)]
    y0 = float(spec.initial_outputs()[spec.ids.index(j)][0])
    vals = [y0 + shift + 0.0 * r for r in range(rows)]
    return TelemetryBatch(j, inc, seq, k0, t, vals, vals, [0.0] * rows, None, None)


def test_the_ledger_keeps_every_step_exactly_once():
    spec = load_scenario(SCENARIOS / "weighted.toml", t_final=0.05)  # 6 step points
    led = TelemetryLedger(spec)
    for j in spec.ids:
        led.add(batch(spec, j, 0, 3, seq=0))
    with pytest.raises(WireError) as info:  # the same batch again: its sequence number does not increase
        led.add(batch(spec, 1, 0, 3, seq=0))
    assert info.value.reason is Reject.SEQUENCE
    led.add(batch(spec, 1, 0, 3, seq=1))  # the same rows under a new number: the agent's resend, counted, kept once
    assert led.resent_rows == 3 and led.rows_per_agent()[1] == 3 and not led.conflicts
    with pytest.raises(WireError) as info:
        led.add(batch(spec, 1, 2, 2, seq=2, shift=1.0))  # overlaps step 2 with other values
    assert info.value.reason is Reject.OVERLAP and led.conflicts
    with pytest.raises(WireError) as info:
        led.add(batch(spec, 2, 3, 3, seq=0))  # a replayed sequence number
    assert info.value.reason is Reject.SEQUENCE
    with pytest.raises(WireError) as info:
        led.add(batch(spec, 2, 3, 3, seq=5, inc=9))
    assert info.value.reason is Reject.INCARNATION
    for j in spec.ids:
        led.add(batch(spec, j, 3, 3, seq=7))
    assert led.complete and led.rows_per_agent() == {i: 6 for i in spec.ids}
    rows = led.complete_rows()
    assert len(rows.t) == 6 and rows.drift.max() == 0.0


@pytest.mark.parametrize("scenario", ["weighted.toml", "paper.toml", "mimo.toml"])
def test_the_ledgers_rows_of_a_fixed_network_are_the_loops_figures(scenario):
    """The array path of a fixed network against the general per-row loop (the same ledger fed the same rows,
    batch by batch, with agents out of step): the same steps, errors and targets, drifts to round-off."""
    spec = load_scenario(SCENARIOS / scenario, t_final=0.3)
    rng = np.random.default_rng(7)
    ledgers = [TelemetryLedger(spec), TelemetryLedger(spec)]
    ledgers[1]._fixed_network = lambda: False  # the general loop
    n = spec.n_steps + 1
    sizes = {j: rng.integers(1, 7, size=n) for j in spec.ids}  # each agent's own batch sizes
    next_row = {j: 0 for j in spec.ids}
    seq = {j: 0 for j in spec.ids}
    out: list[list] = [[], []]
    while any(next_row[j] < n for j in spec.ids):
        j = spec.ids[int(rng.integers(len(spec.ids)))]
        k0 = next_row[j]
        if k0 >= n:
            continue
        rows = int(min(sizes[j][k0], n - k0))
        m = ledgers[0].m
        vals = rng.standard_normal(rows * m).tolist()
        zs = rng.standard_normal(rows * m).tolist()
        b = TelemetryBatch(j, 1, seq[j], k0, [(k0 + r) * spec.h for r in range(rows)], vals, zs, [0.0] * rows * m,
                           None, None)
        seq[j] += 1
        next_row[j] += rows
        for led, got in zip(ledgers, out):
            led.add(b)
            got.append(led.complete_rows())
    assert ledgers[0]._fixed_network() and all(led.complete for led in ledgers)
    handed = 0
    for fast, loop in zip(*out):
        assert (fast is None) == (loop is None)
        if fast is None:
            continue
        handed += len(fast.t)
        assert np.array_equal(fast.t, loop.t) and np.array_equal(fast.max_abs_error, loop.max_abs_error)
        np.testing.assert_allclose(fast.drift, loop.drift, rtol=1e-12, atol=1e-15)
        assert fast.agents.keys() == loop.agents.keys()
        for i in fast.agents:
            assert np.array_equal(fast.agents[i][0], loop.agents[i][0])
            assert np.array_equal(fast.agents[i][1], loop.agents[i][1])
    assert handed == n


def event(j=1, inc=1, seq=0, kind=protocol.EventKind.WARNING, text="w"):
    return protocol.Event(j, inc, seq, kind, 0, 0.0, text)


def test_the_ledger_takes_each_agents_events_in_order_and_names_a_second_writer():
    spec = load_scenario(SCENARIOS / "weighted.toml", t_final=0.05)
    led = TelemetryLedger(spec)
    led.pin(1, 1)
    led.check_event(event(seq=0))
    led.check_event(event(seq=4))  # a gap is fine
    with pytest.raises(WireError) as info:
        led.check_event(event(seq=4))
    assert info.value.reason is Reject.DUPLICATE and not led.conflicts
    with pytest.raises(WireError) as info:  # a forged "done" with a higher number came first: the genuine 5 ...
        led.check_event(event(seq=9, kind=protocol.EventKind.DONE, text="done at step 2000"))
        led.check_event(event(seq=5))
    assert info.value.reason is Reject.SEQUENCE  # ... is out of order: a conflict, named with both events
    assert "number 5" in led.conflicts[-1] and "done at step 2000" in led.conflicts[-1]
    with pytest.raises(WireError) as info:
        led.check_event(event(inc=77, seq=100))
    assert info.value.reason is Reject.INCARNATION and "two incarnations of agent 1" in led.conflicts[-1]


def test_the_ledger_refuses_times_that_are_not_k_h_and_rows_beyond_the_horizon():
    spec = load_scenario(SCENARIOS / "weighted.toml", t_final=0.05)
    led = TelemetryLedger(spec)
    bad = batch(spec, 1, 0, 2, seq=0)
    bad = TelemetryBatch(1, 1, 0, 0, [0.0, 0.5], bad.y, bad.z, bad.u, None, None)
    with pytest.raises(WireError) as info:
        led.add(bad)
    assert info.value.reason is Reject.FIELD
    with pytest.raises(WireError) as info:
        led.add(batch(spec, 1, 5, 3, seq=1))
    assert info.value.reason is Reject.OUT_OF_RANGE


def test_the_ledger_target_is_the_invariant_average_computed_here():
    spec = load_scenario(SCENARIOS / "weighted.toml", t_final=0.05)
    w = np.array(spec.weights)
    y0 = np.array([a.plant.C @ a.x0 for a in spec.agents])[:, 0]
    assert TelemetryLedger(spec).target[0] == pytest.approx(np.dot(w, y0) / w.sum(), rel=1e-15)


# --------------------------------------------------------------------------- shared options


def parser_for(command_options):
    ap = argparse.ArgumentParser()
    ap.add_argument("command")
    ap.add_argument("scenario")
    ap.add_argument("--id", type=int)
    ap.add_argument("--run-id")
    ap.add_argument("--result")
    ap.add_argument("--summary")
    add_run_arguments(ap, command_options)
    add_zenoh_arguments(ap)
    return ap


CLI_HEAD = module_argv(CLI_MODULE)  # how a child's command line starts, before its command


@settings(max_examples=60, deadline=None)
@given(stage=st.floats(0.01, 100), barrier=st.floats(0.01, 1000), realtime=st.none() | st.floats(0.1, 10),
       telemetry=st.booleans(), monitor=st.booleans(), express=st.booleans(),
       controller=st.none() | st.sampled_from(["state", "output", "static"]),
       t_final=st.none() | st.floats(0.1, 100), secure=st.none() | st.just("/tmp/bundle"),
       connect=st.none() | st.just(("tls/127.0.0.1:7447",)), cfg=st.lists(st.just(("a/b", "1")), max_size=2))
def test_options_survive_the_trip_to_a_child_argv(stage, barrier, realtime, telemetry, monitor, express, controller,
                                                   t_final, secure, connect, cfg):
    z = ZenohOptions(mode="client", connect=connect, settings=tuple(cfg))
    opts = RunOptions(scenario="s.toml", run_id="r1", controller=controller, t_final=t_final, stage_timeout=stage,
                      barrier_timeout=barrier, realtime=realtime, telemetry=telemetry, monitor=monitor,
                      express=express, secure=secure, zenoh=z)
    argv = agent_argv(opts, 3, result="r.json")[len(CLI_HEAD):]  # drop python -P -m agent_runtime.cli
    args = parser_for(AGENT_OPTIONS).parse_args(argv)
    assert args.id == 3 and args.result == "r.json"
    assert from_args(args, scenario=args.scenario, run_id=args.run_id, zenoh=options_from_args(args)) == opts
    margv = monitor_argv(opts, summary="m.json")[len(CLI_HEAD):]
    margs = parser_for(MONITOR_OPTIONS).parse_args(margv)
    back = from_args(margs, scenario=margs.scenario, run_id=margs.run_id, zenoh=options_from_args(margs))
    for name in MONITOR_OPTIONS:
        assert getattr(back, name) == getattr(opts, name)


def test_realtime_without_a_value_never_swallows_the_scenario_path():
    args = parser_for(AGENT_OPTIONS).parse_args(["run", "--realtime", "scenarios/paper.toml"])
    assert args.scenario == "scenarios/paper.toml" and args.realtime == 1.0


# --------------------------------------------------------------------------- one kernel


class ThreadedExchange:
    """Each agent in its own thread with its own single-member kernel, values through queues."""

    def __init__(self, i, inboxes, hears):
        self.i, self.inboxes, self.hears = i, inboxes, hears
        self.held = {}

    def exchange(self, step, stage, own):
        for j, box in self.inboxes.items():
            if self.i in self.hears[j]:
                box.put((self.i, step, stage, own[self.i].copy()))
        out = {}
        while len(out) < len(self.hears[self.i]):
            key = next(((j, step, stage) for j in self.hears[self.i] if (j, step, stage) in self.held), None)
            if key is not None:
                out[key[0]] = self.held.pop(key)
                continue
            j, k, s, val = self.inboxes[self.i].get(timeout=10)
            self.held[(j, k, s)] = val
        return out


@pytest.mark.parametrize("name", ["paper.toml", "weighted.toml", "mimo.toml"])
def test_single_member_kernels_exchanging_values_reproduce_the_reference_bit_for_bit(name):
    """The agents' path (one member per kernel, values from elsewhere) equals the all-in-one reference."""
    spec = load_scenario(SCENARIOS / name, t_final=1.0)
    dyn = dynamics_of(spec)
    ref = network.simulate(spec, dyn)
    union = spec.schedule.union()
    hears = {i: [j for j, _ in union.in_neighbours(i)] for i in spec.ids}
    inboxes = {i: queue.SimpleQueue() for i in spec.ids}
    finals = {}

    def agent(i):
        mem = network.member(spec, i, dyn[i])
        finals[i] = lockstep.run_lockstep([mem], {i: network.initial_state(spec, i, dyn[i])}, h=spec.h,
                                          n_steps=spec.n_steps,
                                          switches=dict(spec.schedule.switch_steps(spec.h, spec.n_steps + 1)),
                                          exchange=ThreadedExchange(i, inboxes, hears))[i]

    threads = [threading.Thread(target=agent, args=(i,)) for i in spec.ids]
    for t in threads:
        t.start()
    for t in threads:
        t.join(60)
    for i in spec.ids:
        np.testing.assert_array_equal(finals[i], ref.states[i][-1])


def test_the_reference_and_the_agent_step_with_the_same_kernel(monkeypatch):
    """One home for the stage loop: both callers reach lockstep.step_once, nothing else steps."""
    import agent_runtime.agent.agent as agent_module

    assert agent_module.run_lockstep is lockstep.run_lockstep
    assert network.run_lockstep is lockstep.run_lockstep
    calls = []
    real = lockstep.step_once
    monkeypatch.setattr(lockstep, "step_once", lambda *a, **kw: calls.append(kw["last"]) or real(*a, **kw))
    spec = load_scenario(SCENARIOS / "paper.toml", t_final=0.1)
    network.simulate(spec, dynamics_of(spec))
    assert calls == [False] * spec.n_steps + [True]
