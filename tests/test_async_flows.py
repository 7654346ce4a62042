"""The asynchronous mode's pure core: message rules, the flow bookkeeping, the step, the injected faults.

Numbers are checked against quantities computed here: the RK4 step stage by stage with the
kernel's own pieces, the flow formula in exact rational arithmetic (``fractions.Fraction``).
"""
from __future__ import annotations

import math
from fractions import Fraction
from pathlib import Path

import numpy as np
import pytest

from agent_runtime.core.agent_designs import dynamics_of
from agent_runtime.core.async_faults import (Fate, FaultSpec, LinkCut, LinkFaults, check_faults, clock_rate,
                                             fault_problems, message_uniforms, parse_delay_ms)
from agent_runtime.core.async_flows import Ack, AsyncAgent, AsyncRecord, AsyncSetup, FlowMessage, Receipt, StepMap
from agent_runtime.core.async_network import async_setups, initial_states
from agent_runtime.core.control_law import edge_terms, sum_terms
from agent_runtime.core.errors import ConsensusError
from agent_runtime.core.rk4 import combine, stage_point
from agent_runtime.core.scenario import load_scenario

HERE = Path(__file__).resolve().parent
SMALL = HERE / "data" / "async-small.toml"
MIMO = HERE.parent / "scenarios" / "mimo.toml"
EPS = 2.0 ** -52


@pytest.fixture(scope="module")
def small():
    spec = load_scenario(SMALL)
    dyn = dynamics_of(spec)
    return spec, dyn, async_setups(spec, dyn), initial_states(spec, dyn)


def msg(sender: int, seq: int, z: float, to: int = 2, p: float = 0.0, final: bool = False,
        inc: int = 0, to_inc: int = 0) -> FlowMessage:
    return FlowMessage(sender=sender, incarnation=inc, seq=seq, t=seq * 0.01, z=(z,), flows=((to, to_inc, (p,)),),
                       final=final)


def agent_2(small) -> AsyncAgent:
    _, _, setups, s0 = small
    return AsyncAgent(setups[2], s0[2])  # agent 2 hears 1, 3 and 4


# --- the message rules -------------------------------------------------------------------------


def test_a_sequence_that_goes_back_is_ignored(small) -> None:
    a = agent_2(small)
    assert a.receive(msg(1, 3, 0.5, p=0.25)) is Receipt.NEW
    assert a.receive(msg(1, 2, 0.9, p=0.75)) is Receipt.SUPERSEDED
    a.step()
    assert a.record.steps[-1] == ((1, 0, 3),)
    assert a.held[1].z == (0.5,) and a._heard[1] == (0.25,)


def test_the_same_sequence_with_another_value_is_a_conflict_naming_the_sender(small) -> None:
    a = agent_2(small)
    a.receive(msg(3, 4, 0.5))
    other = msg(3, 4, 0.5000001)
    assert a.receive(other) is Receipt.CONFLICT
    assert a.conflict_text(other) == ("agent 2: agent 3 sent two different values with sequence 4 (incarnation 0): "
                                      "z = [0.5] and z = [0.5000001]")
    assert a.inbox[3].z == (0.5,)  # the first value stays


def test_the_same_message_again_is_a_duplicate_and_a_value_after_a_final_is_a_conflict(small) -> None:
    a = agent_2(small)
    assert a.receive(msg(4, 7, 0.1, final=True)) is Receipt.NEW
    assert a.receive(msg(4, 7, 0.1, final=True)) is Receipt.DUPLICATE
    late = msg(4, 8, 0.2)
    assert a.receive(late) is Receipt.CONFLICT
    assert a.conflict_text(late) == "agent 2: agent 4 sent sequence 8 after its final message 7 (incarnation 0)"


def test_foreign_senders_and_old_lives_are_ignored(small) -> None:
    a = agent_2(small)
    assert a.receive(msg(5, 0, 0.3)) is Receipt.FOREIGN  # 5 is not a neighbour of 2
    assert a.receive(msg(1, 5, 0.3, inc=2)) is Receipt.NEW
    assert a.receive(msg(1, 9, 0.3, inc=1)) is Receipt.OLD_LIFE
    a.drop(1)
    assert a.receive(msg(1, 10, 0.3, inc=2)) is Receipt.OLD_LIFE  # the dropped life stays out
    assert a.receive(msg(1, 0, 0.3, inc=3)) is Receipt.NEW  # a new life (a restart) comes in


def test_a_new_life_restarts_the_edge_with_zero_flows(small) -> None:
    a = agent_2(small)
    a.receive(msg(1, 0, 0.9, p=0.0))
    for _ in range(5):
        a.step()
    old = a.flows[1][1][0]
    a.receive(msg(1, 0, 0.9, p=0.0, inc=1))  # agent 1 restarted: a new life, sequences from 0 again
    a.step()
    inc, (new,) = a.flows[1]
    # one step's worth from zero: |dP| <= h g |z_2 - zhat_1|, not the old life's five steps and more
    bound = 1.01 * a.setup.h * 0.5 * a.setup.gain(1) * (abs(a.published[-2].z[0]) + 0.9 + 0.1)
    assert inc == 1 and 0 < abs(new) <= bound < abs(old)
    assert a.record.steps[-1] == ((1, 1, 0),)


def test_a_message_for_another_life_of_the_receiver_reads_zero(small) -> None:
    a = agent_2(small)
    a.receive(msg(1, 3, 0.4, p=0.5, to_inc=7))
    a.step()
    assert a._heard[1] == (0.0,)


# --- the numbers -------------------------------------------------------------------------------


def stagewise_rk4(d, weight: float, h: float, s: np.ndarray, pairs) -> tuple[np.ndarray, list]:
    """One RK4 step with the kernel's own pieces, stage by stage; also each edge's RK4 flow increment."""
    slopes, terms = [], []
    for stage in range(4):
        point = stage_point(s, slopes[-1] if stage else None, stage, h)
        z = d.abstraction(point)
        g = edge_terms(z, pairs)
        slopes.append(d.rhs(point, sum_terms(g, z, weight)))
        terms.append(g)
    inc = [(h / 6.0) * (np.asarray(g0) + 2 * np.asarray(g1) + 2 * np.asarray(g2) + np.asarray(g3))
           for g0, g1, g2, g3 in zip(*terms)]
    return combine(s, slopes, h), inc


@pytest.mark.parametrize("path", [SMALL, MIMO], ids=["siso", "mimo"])
def test_the_step_map_is_rk4_stage_by_stage(path: Path) -> None:
    spec = load_scenario(path, timing="async")
    dyn = dynamics_of(spec)
    rng = np.random.default_rng(3)
    for i in spec.ids:
        d = dyn[i]
        s = rng.uniform(-1, 1, d.size)
        zhat = [rng.uniform(-1, 1, d.m) for _ in range(3)]
        gains = [0.75, 0.5, 1.25]
        w, h = 1.7, 0.02
        expect, increments = stagewise_rk4(d, w, h, s, list(zip(gains, zhat)))
        step = StepMap.build(d, w, h, sum(gains))
        u = sum(g * z for g, z in zip(gains, zhat))
        got, zsum = step.apply(s, u)
        assert np.abs(got - expect).max() <= 1e-14 * max(1.0, np.abs(expect).max())
        for g, z, inc in zip(gains, zhat, increments):  # the flow P_ij grows by -(RK4 combination of the term)
            mine = (h / 6.0) * g * (zsum - 6.0 * z)
            assert np.abs(mine + inc).max() <= 1e-15 * 6 * max(1.0, np.abs(inc).max() / h)
        if d.m == 1:
            got1, zsum1 = step.apply1(s, float(u[0]))
            assert np.abs(got1 - got).max() <= 4 * EPS * max(1.0, np.abs(got).max())
            assert abs(zsum1 - zsum[0]) <= 4 * EPS * max(1.0, abs(zsum1))


def test_z_is_the_flow_formula_correctly_rounded(small) -> None:
    spec, _, setups, s0 = small
    a = AsyncAgent(setups[2], s0[2])
    rng = np.random.default_rng(11)
    for k in range(40):
        for j in (1, 3, 4):
            if rng.random() < 0.6:
                a.receive(msg(j, k, float(rng.uniform(-1, 1)), p=float(rng.uniform(-3, 3))))
        a.step()
        w = Fraction(spec.weight(2))
        exact = (Fraction(a.wz0[0]) - sum(Fraction(p[0]) for _, p in a.flows.values())
                 + sum(Fraction(m.flow_to(2, 0, 1)[0]) for m in a.held.values())) / w
        # a correctly rounded sum, then one division: two roundings of at most half an ulp each
        assert abs(Fraction(a.z[0]) - exact) <= 2 * Fraction(EPS) * abs(exact) + Fraction(2.0 ** -1074)
        assert a.published[-1].z == a.z and a.published[-1].seq == a.k == k + 1


def test_two_agents_keep_their_weighted_sum_exactly_once_the_last_values_are_delivered(small) -> None:
    spec, _, setups, s0 = small
    one, two = (AsyncAgent(AsyncSetup(id=i, dynamics=setups[i].dynamics, weight=setups[i].weight, h=setups[i].h,
                                      n_steps=30, neighbours=((3 - i, 1.5),)), s0[i]) for i in (1, 2))
    start = math.fsum([one.wz0[0], two.wz0[0]])
    rng = np.random.default_rng(5)
    for k in range(30):  # lossy, each side on its own schedule
        if rng.random() < 0.7:
            two.receive(one.message)
        if rng.random() < 0.7:
            one.receive(two.message)
        one.step()
        if rng.random() < 0.5 or k == 29:
            two.step() if not two.stopped else None
    while not two.stopped:
        two.step()
    one.receive(two.message)
    two.receive(one.message)
    one.settle()
    two.settle()
    assert one.held[2].final and two.held[1].final
    total = math.fsum([one.setup.weight * one.z[0], two.setup.weight * two.z[0]])
    scale = one.setup.weight * abs(one.z[0]) + two.setup.weight * abs(two.z[0])
    assert abs(total - start) <= 3 * EPS * scale
    assert one.flows[2][1] != (0.0,)  # mass did flow


def test_a_departure_drops_both_terms_of_the_edge(small) -> None:
    a = agent_2(small)
    for k in range(6):
        for j in (1, 3):
            a.receive(msg(j, k, 0.3 * j, p=0.1 * k * j))
        a.step()
    a.drop(3)
    assert 3 not in a.flows and 3 not in a.held
    expect = math.fsum([a.wz0[0], -a.flows[1][1][0], a.held[1].flow_to(2, 0, 1)[0]]) / small[0].weight(2)
    assert a.z == (expect,)
    a.step()
    assert a.record.steps[-1] == ((1, 0, 5),)


def test_the_naive_baseline_publishes_no_flows_and_integrates_z(small) -> None:
    _, _, setups, s0 = small
    naive = AsyncAgent(AsyncSetup(**{**setups[2].__dict__, "naive": True}), s0[2])
    naive.receive(msg(1, 0, 1.0))
    naive.step()
    assert naive.message.flows == () and naive.flows == {}
    assert naive.z[0] > s0[2][-1]  # pulled towards its neighbour's 1.0 by the whole gain


def test_flush_bookkeeping_and_what_is_not_flushed(small) -> None:
    _, _, setups, s0 = small
    a = AsyncAgent(AsyncSetup(**{**setups[2].__dict__, "n_steps": 3}), s0[2])
    for j in (1, 3, 4):
        a.receive(msg(j, 0, 0.2 * j))
    for _ in range(3):
        a.step()
    assert a.stopped and a.message.final and not a.flushed()
    with pytest.raises(RuntimeError, match="step 3 is past its last step 3"):
        a.step()
    for j in (1, 3, 4):
        a.receive(msg(j, 9, 0.2 * j, final=True))
    a.settle()
    assert set(a.unflushed()) == {1, 3, 4}
    assert a.receive_ack(Ack(sender=1, to=2, to_incarnation=0, seq=3))
    assert a.receive_ack(Ack(sender=3, to=2, to_incarnation=0, seq=3))
    assert not a.receive_ack(Ack(sender=4, to=2, to_incarnation=5, seq=3))  # for another life of agent 2
    assert set(a.unflushed()) == {4} and not a.flushed()
    assert a.unflushed()[4] == abs(a.flows[4][1][0])
    assert a.receive_ack(Ack(sender=4, to=2, to_incarnation=0, seq=3))
    assert a.flushed() and a.unflushed() == {}


def test_a_record_survives_a_round_trip(small) -> None:
    a = agent_2(small)
    a.receive(msg(1, 0, 0.5))
    a.step()
    a.receive(msg(3, 2, 0.5))
    a.step()
    back = AsyncRecord.from_dict(a.record.to_dict())
    assert back == a.record and back.steps == [((1, 0, 0),), ((1, 0, 0), (3, 0, 2))]


def test_the_decoder_check_names_every_problem() -> None:
    bad = FlowMessage(sender=1, incarnation=0, seq=-1, t=math.inf, z=(0.1, 0.2), flows=((2, 0, (math.nan,)),
                                                                                   (2, 0, (0.0,))))
    assert bad.problems(1) == ["sequence -1 and incarnation 0 must be >= 0", "z: expected 1 number(s), found 2",
                               "flow to 2: expected finite numbers, found [nan]", "t: expected a finite number, found inf",
                               "flows: a neighbour named twice"]
    assert msg(1, 0, 0.5).problems(1) == []


# --- the injected faults ------------------------------------------------------------------------


def test_bad_faults_are_listed_at_once() -> None:
    f = FaultSpec(loss=1.0, delay_ms=(30.0, 10.0), clock_drift=0.7, fault_seed=-1, flush_timeout=0.0,
                  cuts=(LinkCut(1, 9, 5.0, 2.0),))
    problems = fault_problems(f, ids=[1, 2, 3])
    assert problems == [
        "loss: expected a probability in [0, 1) (1 would lose every message), found 1.0",
        "delay-ms: expected 0 <= LO <= HI <= 1e6 milliseconds, found 30.0:10.0",
        "clock-drift: expected a fraction in [0, 0.5], found 0.7",
        "fault-seed: expected an integer in [0, 2**63), found -1",
        "flush timeout: expected a finite number of seconds > 0, found 0.0",
        "cut 1-9: expected 0 <= start < end, found 5.0 to 2.0",
        "cut 1-9: names agent(s) [9] not in the scenario"]
    with pytest.raises(ConsensusError, match="7 problem"):
        check_faults(f, ids=[1, 2, 3])


@pytest.mark.parametrize("text, expected", [("0:20", (0.0, 20.0)), ("5", (5.0, 5.0)), ("2.5:2.5", (2.5, 2.5))])
def test_delay_ms_parses(text: str, expected) -> None:
    assert parse_delay_ms(text) == expected


@pytest.mark.parametrize("text", ["20:0", "a:b", "-1:3", "1:2:3", "", "inf:inf"])
def test_delay_ms_refuses_with_the_form_expected(text: str) -> None:
    with pytest.raises(ConsensusError, match=r"--delay-ms: expected LO:HI with 0 <= LO <= HI <= 1e6 milliseconds"):
        parse_delay_ms(text)


def test_a_message_fate_is_a_function_of_the_message_and_the_loss_rate_is_the_one_asked_for() -> None:
    f = FaultSpec(loss=0.3, delay_ms=(10.0, 20.0), fault_seed=4)
    a, b, back = LinkFaults(f, 1, 2), LinkFaults(f, 1, 2), LinkFaults(f, 2, 1)
    fa = [a.fate(0.0, seq) for seq in range(3000)]
    # in any order, on any instance: the fate of message seq is the same (a receiver can compute it too)
    assert [b.fate(0.0, seq) for seq in reversed(range(3000))][::-1] == fa
    assert fa != [back.fate(0.0, seq) for seq in range(3000)]
    assert fa != [LinkFaults(FaultSpec(loss=0.3, delay_ms=(10.0, 20.0), fault_seed=5), 1, 2).fate(0.0, seq)
                  for seq in range(3000)]
    for seq in (0, 17, 1023, 1024, 2999):  # the block-wise draws are the one-by-one draws, bit for bit
        u_loss, u_delay = message_uniforms(4, 1, 2, seq)
        assert fa[seq] == ((Fate.LOST, 0.0) if u_loss < 0.3 else (Fate.SENT, 0.010 + (0.020 - 0.010) * u_delay))
    lost = sum(fate is Fate.LOST for fate, _ in fa)
    n, p = len(fa), 0.3
    assert abs(lost - n * p) < 5 * math.sqrt(n * p * (1 - p))  # binomial, 5 standard deviations
    delays = [d for fate, d in fa if fate is Fate.SENT]
    assert 0.010 <= min(delays) and max(delays) <= 0.020 and max(delays) - min(delays) > 0.009
    us = [message_uniforms(4, 1, 2, seq)[1] for seq in range(4000)]
    assert all(0.0 <= u < 1.0 for u in us) and abs(sum(us) / len(us) - 0.5) < 5 * math.sqrt(1 / 12 / len(us))
    # retransmissions and acknowledgements draw apart from the first sending
    assert [a.fate(0.0, 7, attempt) for attempt in range(1, 40)] != [fa[7]] * 39
    assert message_uniforms(4, 1, 2, 7, 1) != message_uniforms(4, 1, 2, 7, 1, ack=True) != message_uniforms(4, 1, 2, 7)


def test_a_cut_drops_whatever_is_sent_while_it_lasts_both_ways() -> None:
    f = FaultSpec(fault_seed=1, cuts=(LinkCut(2, 1, 1.0, 2.0),))
    ab, ba, other = LinkFaults(f, 1, 2), LinkFaults(f, 2, 1), LinkFaults(f, 1, 3)
    assert ab.fate(0.99, 0)[0] is Fate.SENT and ab.fate(1.0, 1)[0] is Fate.CUT and ba.fate(1.99, 2)[0] is Fate.CUT
    assert ab.fate(2.0, 3)[0] is Fate.SENT and other.fate(1.5, 4)[0] is Fate.SENT


def test_clock_rates_stay_within_the_drift_and_depend_on_the_fault_seed_only() -> None:
    rates = [clock_rate(FaultSpec(clock_drift=0.01, fault_seed=9), i) for i in range(1, 50)]
    assert all(0.99 <= r <= 1.01 for r in rates) and len(set(rates)) == len(rates)
    assert rates == [clock_rate(FaultSpec(clock_drift=0.01, fault_seed=9, loss=0.5), i) for i in range(1, 50)]
    assert clock_rate(FaultSpec(), 3) == 1.0
