"""What crosses a process boundary: accepted exactly, refused with a typed reason, never unbounded."""
from __future__ import annotations

import math
import struct
import tracemalloc

import msgpack
import numpy as np
import pytest

from agent_runtime.contract import keys, protocol
from agent_runtime.contract.protocol import AgentResult, AgentStatus, EventKind, FaultKind, Reject
from agent_runtime.core.control_law import LocalDynamics, consensus_input
from agent_runtime.core.errors import ConsensusError, WireError

ENV = protocol.Envelope("run-1", "0123456789abcdef")


def stage(*, magic=protocol.STAGE_MAGIC, v=protocol.SCHEMA_VERSION, typ=protocol.STAGE_TYPE, run=None, dig=None,
          sender=2, inc=7, seq=3, k=7, s=3, z=(0.25,), m=None, tail=b""):
    """A stage message in the binary layout, any field overridden (m: the count field, if it should lie)."""
    env = protocol.Envelope(run or ENV.run, dig or ENV.digest)
    head = protocol.STAGE_HEADER.pack(magic, v, typ, env.run_hash, env.digest_bytes, sender, inc, seq, k, s,
                                      len(z) if m is None else m)
    return head + struct.pack(f"<{len(z)}d", *z) + tail


def test_a_valid_stage_message_round_trips_exactly():
    z = [0.1 + 0.2, -1e-300, 12345.678901234567]
    w = protocol.Writer(ENV, protocol.Origin(2, 99))
    first = protocol.decode_z(w.stage(11, 2, z), ENV, key_sender=2, m=3)
    second = protocol.decode_z(w.stage(11, 3, z), ENV, key_sender=2, m=3)
    assert (first.sender, first.incarnation, first.step, first.stage) == (2, 99, 11, 2)
    assert first.z == tuple(z)  # float64 bits survive msgpack
    assert (first.seq, second.seq) == (0, 1)


@pytest.mark.parametrize("payload, reason", [
    (b"\xc1\x00", Reject.MALFORMED),
    (msgpack.packb([1, 2, 3]), Reject.MALFORMED),
    (stage(magic=b"XX"), Reject.MALFORMED),
    (b"\x00" * (protocol.MAX_STAGE_BYTES + 1), Reject.TOO_LARGE),
    (stage(v=1), Reject.SCHEMA),
    (stage(run="run-2"), Reject.RUN),
    (stage(dig="ffffffffffffffff"), Reject.DIGEST),
    (stage(sender=4), Reject.SENDER_KEY),
    (stage(typ=max(protocol.MEMBER_TYPES) + 1), Reject.TYPE),
    (stage(z=(math.nan,)), Reject.NON_FINITE),
    (stage(z=(-math.inf,)), Reject.NON_FINITE),
    (stage(z=(1.0, 2.0)), Reject.FIELD),
    (stage(m=3), Reject.FIELD),
    (stage(tail=b"\x00"), Reject.FIELD),
    (stage(s=4), Reject.OUT_OF_RANGE),
    (stage(k=-5), Reject.OUT_OF_RANGE),
])
def test_each_bad_stage_message_gets_its_typed_reason(payload, reason):
    with pytest.raises(WireError) as info:
        protocol.decode_z(payload, ENV, key_sender=2, m=1)
    assert info.value.reason is reason
    assert str(info.value).startswith(str(reason))


def test_hello_and_abort():
    w = protocol.Writer(ENV, protocol.Origin(2, 5))
    hello = protocol.decode_z(w.hello(), ENV, key_sender=2, m=1)
    assert hello.is_hello and hello.z == ()
    abort = protocol.decode_z(w.abort(40, FaultKind.DIED, 3), ENV, key_sender=2, m=1)
    assert isinstance(abort, protocol.AbortMessage)
    assert (abort.step, abort.fault, abort.culprit, abort.seq) == (40, FaultKind.DIED, 3, 1)


def test_a_huge_valid_message_is_refused_before_it_is_unpacked_and_its_text_is_bounded():
    huge = msgpack.packb(list(range(5_000_000)))  # about 25 MB of valid msgpack
    tracemalloc.start()
    with pytest.raises(WireError) as info:
        protocol.decode_z(huge, ENV, key_sender=2, m=1)
    peak = tracemalloc.get_traced_memory()[1]
    tracemalloc.stop()
    assert info.value.reason is Reject.TOO_LARGE
    assert peak < 5_000_000, f"refusing it allocated {peak} bytes"
    assert len(str(info.value)) < 200
    # junk inside an accepted size still renders briefly
    with pytest.raises(WireError) as info:
        protocol.decode_z(b"\x00" * 4000, ENV, key_sender=2, m=1)
    assert len(str(info.value)) < 200


def test_telemetry_round_trip_and_checks():
    w = protocol.Writer(ENV, protocol.Origin(4, 1))
    payload = w.telemetry(50, [0.5, 0.51], [1.0, 2.0, 3.0, 4.0], [0.0] * 4, [1.0] * 4, None, None)
    batch = protocol.decode_telemetry(payload, ENV, key_sender=4, m=2, max_rows=50)
    assert (batch.k0, batch.rows, batch.y, batch.V) == (50, 2, [1.0, 2.0, 3.0, 4.0], None)
    with pytest.raises(WireError) as info:
        protocol.decode_telemetry(payload, ENV, key_sender=4, m=1, max_rows=50)
    assert info.value.reason is Reject.FIELD
    with pytest.raises(WireError) as info:
        protocol.decode_telemetry(payload, ENV, key_sender=4, m=2, max_rows=1)
    assert info.value.reason is Reject.OUT_OF_RANGE
    with pytest.raises(WireError) as info:
        protocol.decode_telemetry(payload, ENV, key_sender=3, m=2, max_rows=50)
    assert info.value.reason is Reject.SENDER_KEY
    assert protocol.decode_telemetry(w.telemetry_hello(), ENV, key_sender=4, m=2, max_rows=50).is_hello


def test_events_are_typed_and_their_sender_is_checked():
    w = protocol.Writer(ENV, protocol.Origin(3, 1))
    ev = protocol.decode_event(w.event(EventKind.FAULT, 12, 0.12, "agent 3: neighbour 2 died", neighbour=2,
                                       fault=FaultKind.DIED), ENV, key_sender=3)
    assert (ev.kind, ev.fault, ev.neighbour, ev.step) == (EventKind.FAULT, FaultKind.DIED, 2, 12)
    with pytest.raises(WireError) as info:
        protocol.decode_event(w.event(EventKind.DONE, 1, 0.01, "done"), ENV, key_sender=2)
    assert info.value.reason is Reject.SENDER_KEY
    bad = msgpack.unpackb(w.event(EventKind.DONE, 1, 0.01, "done"))
    bad["kind"] = "finished"
    with pytest.raises(WireError) as info:
        protocol.decode_event(msgpack.packb(bad), ENV, key_sender=3)
    assert info.value.reason is Reject.FIELD


def test_design_payload_carries_the_digest():
    payload = protocol.pack_design({"a": 1}, "report", ENV.digest)
    assert protocol.unpack_design(payload, ENV.digest) == ({"a": 1}, "report")
    with pytest.raises(WireError) as info:
        protocol.unpack_design(payload, "another")
    assert info.value.reason is Reject.DIGEST


def test_agent_result_round_trip_and_typed_loader(tmp_path):
    path = tmp_path / "agent-3.json"
    res = AgentResult(agent=3, status=AgentStatus.FAULT, fault=FaultKind.DIED, culprit=2, rejected={"malformed": 2})
    res.write(path)
    back = AgentResult.read(path)
    assert back == res and back.status is AgentStatus.FAULT and back.fault is FaultKind.DIED
    with pytest.raises(ConsensusError, match="no agent result"):
        AgentResult.read(tmp_path / "missing.json")
    path.write_text('{"v": 2, "agent": 3}')
    with pytest.raises(ConsensusError) as info:
        AgentResult.read(path)
    assert "'status' is missing" in str(info.value) and "'final_state' is missing" in str(info.value)


@pytest.mark.parametrize("bad", ["a/b", "**", "../../x", "$*", "a#b", "a//b", "*", "x" * 5000, ".hidden", "-x",
                                 "", "a b", "../../escape-dir"])
def test_run_ids_are_one_key_chunk_and_one_file_name(bad):
    with pytest.raises(ValueError) as info:
        keys.check_run_id(bad)
    assert len(str(info.value)) < 300


def test_run_id_from_any_name_is_valid():
    for name in ("paper", "my scenario (v2)", "...x", "-" * 80, "é"):
        assert keys.check_run_id(keys.run_id_from(name))


def test_tokens_are_parsed_strictly():
    assert keys.parse_token(keys.alive_key("r", 12, "abc"), "r") == keys.Token(keys.TokenKind.ALIVE, 12, "abc")
    assert keys.parse_token(keys.ready_key("r", 3), "r") == keys.Token(keys.TokenKind.READY, 3, None)
    assert keys.parse_token(keys.monitor_key("r", "d"), "r") == keys.Token(keys.TokenKind.MONITOR, 0, "d")
    for foreign in (keys.alive_key("other", 1, "d"), "consensus/r/alive/1", "consensus/r/alive/-1/d",
                    "consensus/r/alive/" + "9" * 400 + "/d", "consensus/r/ready/x", "consensus/r/zz/1"):
        assert keys.parse_token(foreign, "r") is None


def test_consensus_input_is_the_laplacian_row():
    """v_i = (1/w_i) sum_j a_ij (z_j - z_i), equal to -(W^-1 L z)_i computed from the matrix."""
    rng = np.random.default_rng(3)
    z = rng.normal(size=4)
    a = np.array([[0, 1.5, 0, 2.0], [0.5, 0, 1, 0], [0, 2, 0, 0.25], [1, 0, 3, 0]])
    L = np.diag(a.sum(axis=1)) - a
    w = np.array([1.0, 2.0, 0.5, 4.0])
    expected = -(L @ z) / w
    for i in range(4):
        terms = [(a[i, j], np.array([z[j]])) for j in range(4) if a[i, j] != 0]
        v = consensus_input(np.array([z[i]]), terms, w[i])
        assert v[0] == pytest.approx(expected[i], rel=1e-14, abs=1e-15)


def test_local_dynamics_survive_the_trip_from_the_design_process():
    from agent_runtime.core.design import DesignOptions, design_agent
    from agent_runtime.core.plant import make_plant

    plant = make_plant("3", [[0, 1, 0], [-1, 0, 1], [2, 0, 1]], [0, 1, 1], [0, 0, 1])
    for controller in ("state", "output"):
        d = LocalDynamics.from_design(3, plant, design_agent(plant, DesignOptions(controller=controller)))
        dyn, _ = protocol.unpack_design(protocol.pack_design(d.to_dict(), "r", ENV.digest), ENV.digest)
        back = LocalDynamics.from_dict(dyn)
        for name in ("M", "N", "C", "Cu", "Du", "X", "P"):
            np.testing.assert_array_equal(getattr(back, name), getattr(d, name))
        assert (back.c_hat, back.gamma, back.controller) == (d.c_hat, d.gamma, controller)
