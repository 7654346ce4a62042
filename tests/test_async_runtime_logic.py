"""The asynchronous runtime's logic without processes: the faulty sender, the ledger's own-step rows, the replay check."""
from __future__ import annotations

import math
import threading
import time
from pathlib import Path

import numpy as np
import pytest

from agent_runtime.agent.async_send import FaultySender
from agent_runtime.contract import protocol
from agent_runtime.contract.async_log import AsyncLogWriter, read_async_log
from agent_runtime.contract.async_wire import BROADCAST, FlowPacket, decode_async
from agent_runtime.contract.protocol import AgentResult, AgentStatus, Reject, TelemetryBatch
from agent_runtime.contract.run_folder import RunFolder
from agent_runtime.core.agent_designs import dynamics_of
from agent_runtime.core.async_faults import Fate, FaultSpec, LinkFaults
from agent_runtime.core.async_flows import FlowMessage
from agent_runtime.core.async_network import simulate_async
from agent_runtime.core.errors import WireError
from agent_runtime.core.scenario import load_scenario
from agent_runtime.launch.async_checks import async_checks, async_targets
from agent_runtime.launch.checks import CheckKind
from agent_runtime.monitor.ledger import TelemetryLedger

ROOT = Path(__file__).resolve().parent.parent
SMALL = ROOT / "tests" / "data" / "async-small.toml"
ENV = protocol.Envelope("run-a", "0123456789abcdef")


class Wire:
    """What the sender put, with the time it was put (a fake Zenoh publisher)."""

    def __init__(self) -> None:
        self.lock = threading.Lock()
        self.got: list[tuple[float, bytes]] = []

    def put(self, payload: bytes) -> None:
        with self.lock:
            self.got.append((time.monotonic(), payload))


def _msg(k: int) -> FlowMessage:
    return FlowMessage(sender=2, incarnation=5, seq=k, t=k * 0.01, z=(float(k),), flows=((1, 0, (0.5 * k,)),))


def test_the_sender_drops_the_copies_the_fault_seed_loses_and_delays_the_rest_so_they_reorder():
    f = FaultSpec(loss=0.3, delay_ms=(0.0, 40.0), fault_seed=11)
    wire = Wire()
    sender = FaultySender(2, (1, 3), f, protocol.Writer(ENV, protocol.Origin(2, 5)), wire.put, speed=1.0)
    for k in range(60):
        sender.flow(_msg(k), k * 0.01)
    assert sender.drain(1.0) == 0
    got = [decode_async(p, ENV, key_sender=2, m=1, neighbours=(1, 3), h=0.01) for _, p in wire.got]
    assert all(type(g) is FlowPacket for g in got)
    for j in (1, 3):
        expected = [k for k in range(60) if LinkFaults(f, 2, j).fate(k * 0.01, k)[0] is Fate.SENT]
        seqs = [g.message.seq for g in got if g.to == j]
        assert sorted(seqs) == expected  # each copy the seed delivers arrives once, the lost ones never
        assert seqs != expected  # and the delays reordered them on the wire
        assert sender.per_link[j]["sent"] == 60 and sender.per_link[j]["lost"] == 60 - len(expected)
    assert sender.counts["sent"] == 120 and sender.counts["lost"] + sender.counts["delayed"] == 120


def test_without_faults_one_copy_goes_to_every_neighbour_at_once():
    wire = Wire()
    sender = FaultySender(2, (1, 3), FaultSpec(), protocol.Writer(ENV, protocol.Origin(2, 5)), wire.put, speed=1.0)
    sender.flow(_msg(0), 0.0)
    assert len(wire.got) == 1  # put before flow() returned: no thread in between
    assert decode_async(wire.got[0][1], ENV, key_sender=2, m=1, neighbours=(1, 3)).to == BROADCAST
    sender.flow(_msg(0), 0.0, receivers=[3])  # a flush retransmission is addressed
    assert sender.drain(1.0) == 0
    assert decode_async(wire.got[1][1], ENV, key_sender=2, m=1, neighbours=(1, 3)).to == 3
    assert sender.counts["retransmitted"] == 1 and sender.per_link[3]["resent sent"] == 1


def _rows(spec, j, k0, rows, seq, h=None):
    h = spec.h_of(j) if h is None else h
    y0 = float(spec.initial_outputs()[spec.ids.index(j)][0])
    return TelemetryBatch(j, 1, seq, k0, [(k0 + r) * h for r in range(rows)], [y0] * rows, [y0] * rows,
                          [0.0] * rows, None, None)


def test_the_async_ledger_keys_rows_by_agent_and_own_step():
    spec = load_scenario(SMALL, t_final=0.04)  # agents with h 0.02 (2 steps), 0.01 (4), 0.005 (8)
    led = TelemetryLedger(spec)
    assert {i: led.n_of[i] for i in spec.ids} == {1: 2, 2: 4, 3: 8, 4: 2, 5: 8}
    with pytest.raises(WireError) as info:
        led.add(_rows(spec, 1, 0, 3, 0, h=0.01))  # times of another agent's step
    assert info.value.reason is Reject.FIELD
    with pytest.raises(WireError) as info:
        led.add(_rows(spec, 1, 0, 4, 0))  # beyond its own horizon
    assert info.value.reason is Reject.OUT_OF_RANGE
    for seq, i in enumerate(spec.ids):
        led.add(_rows(spec, i, 0, led.n_of[i] + 1, seq))
    rows = led.complete_rows()
    assert led.complete
    assert {i: list(k) for i, (k, _) in rows.agents.items()} == {i: list(range(led.n_of[i] + 1)) for i in spec.ids}
    np.testing.assert_allclose(rows.t, [0.0, 0.02, 0.04])  # the grid of the largest h
    assert np.all(rows.drift == 0.0)  # every z at its entry value: nothing in flight
    w, y0 = np.array([spec.weight(i) for i in spec.ids]), spec.initial_outputs()[:, 0]
    assert rows.max_abs_error[0] == pytest.approx(np.abs(y0 - (w @ y0) / w.sum()).max(), rel=1e-12)


def test_the_async_ledger_takes_a_resent_batch_after_a_cut_and_refuses_one_with_other_values():
    spec = load_scenario(SMALL, t_final=0.04)
    led = TelemetryLedger(spec)
    led.add(_rows(spec, 3, 0, 3, 0))  # steps 0..2 arrived; 3..5 were lost in a cut
    led.add(_rows(spec, 3, 6, 3, 2))  # steps 6..8 after it
    assert not led.agent_complete(3)
    led.add(_rows(spec, 3, 0, 3, 3))  # resent after the cut: held, identical rows are a retransmission
    led.add(_rows(spec, 3, 3, 3, 4))  # the lost rows, resent
    assert led.agent_complete(3) and led.resent_rows == 3 and not led.conflicts
    changed = _rows(spec, 3, 3, 3, 5)
    changed.z[1] += 1e-9
    with pytest.raises(WireError) as info:
        led.add(changed)  # the same steps with another value: a second writer, named
    assert info.value.reason is Reject.OVERLAP and led.conflicts
    with pytest.raises(WireError) as info:
        led.add(_rows(spec, 3, 0, 3, 4))  # a sequence number that does not increase: still a replay
    assert info.value.reason is Reject.SEQUENCE


def _write_logs(tmp: Path, run, spec, dyn) -> RunFolder:
    folder = RunFolder(tmp, "r")
    folder.path.mkdir()
    for i, ar in run.runs.items():
        d = dyn[i]
        w = AsyncLogWriter(folder.async_log(i), i, 0, d.size, d.m)
        w.initial(ar.states[0])
        for k, used in enumerate(ar.record.steps):
            w.step(used, ar.states[k + 1])
        for used, z in zip(ar.record.settles, ar.settle_z):
            w.settle(used, z)
        w.close()
    return folder


def _results(run, spec, dyn):
    out = {}
    for i, ar in run.runs.items():
        s = ar.states[-1].copy()
        s[dyn[i].z_slice] = ar.final_z
        out[i] = AgentResult(agent=i, status=AgentStatus.DONE, final_state=s.tolist(),
                             final_y=dyn[i].output(s).tolist(), final_z=list(ar.final_z),
                             asynchronous={"flushed": ar.flushed, "unflushed": {}, "counters": {"sent": 1}})
    return out


def test_the_replay_check_finds_one_changed_bit_in_a_step_log(tmp_path):
    spec = load_scenario(SMALL, t_final=2.0)
    dyn = dynamics_of(spec)
    run = simulate_async(spec, dyn, FaultSpec(loss=0.3, delay_ms=(0.0, 30.0), fault_seed=2))
    folder = _write_logs(tmp_path, run, spec, dyn)
    results = _results(run, spec, dyn)
    flows, replay = async_checks(spec, folder, results, async_targets(spec, results))
    assert replay.kind is CheckKind.REPLAY and replay.passed, replay.failures
    assert flows.kind is CheckKind.FLOWS and flows.passed and flows.figures["drift"] <= 1e-12
    assert flows.figures["in_flight"] == 0.0  # flushed: every agent took in every final
    assert flows.figures["max_abs_error"] == pytest.approx(run.largest_error, rel=1e-12)
    # the lowest bit of the last number agent 3 logged (its last z): one ulp
    path = folder.async_log(3)
    data = bytearray(path.read_bytes())
    data[-8] ^= 0x01
    path.write_bytes(bytes(data))
    log3 = read_async_log(path)
    _, replay = async_checks(spec, folder, results, async_targets(spec, results))
    assert not replay.passed
    assert any("agent 3" in f for f in replay.failures), replay.failures
    assert log3.states.shape == run.runs[3].states.shape  # the log still reads: only one number differs


def test_the_flows_check_fails_a_sum_that_drifted(tmp_path):
    spec = load_scenario(SMALL, t_final=2.0)
    dyn = dynamics_of(spec)
    run = simulate_async(spec, dyn, FaultSpec(loss=0.2, fault_seed=4))
    folder = _write_logs(tmp_path, run, spec, dyn)
    results = _results(run, spec, dyn)
    z = results[2].final_z[0]
    results[2].final_z = [math.nextafter(z + 1e-9, math.inf)]  # a mass that appeared from nowhere
    flows, _ = async_checks(spec, folder, results, async_targets(spec, results))
    assert not flows.passed and "drifted" in flows.failures[0]
