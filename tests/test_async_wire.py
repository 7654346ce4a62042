"""The asynchronous mode's wire (contract/async_wire.py): flows and acks round-trip exactly, bad ones get a reason."""
from __future__ import annotations

import math
import struct

import pytest

from agent_runtime.contract import async_wire, protocol
from agent_runtime.contract.async_wire import (ACK_TYPE, BROADCAST, FLOW_TYPE, AckPacket, FlowPacket, decode_async,
                                               encode_ack, encode_flow, flow_size)
from agent_runtime.contract.protocol import Reject
from agent_runtime.core.async_flows import Ack, FlowMessage
from agent_runtime.core.errors import WireError

ENV = protocol.Envelope("run-async", "0123456789abcdef")
H = 0.01
NEIGHBOURS_OF_2 = (1, 3, 5)


def writer(sender=2, inc=77):
    return protocol.Writer(ENV, protocol.Origin(sender, inc))


def flow(k=7, z=(0.1 + 0.2,), flows=((1, 5, (-1e-300,)), (3, 9, (12345.678901234567,))), final=False, inc=77,
         t=None):
    return FlowMessage(sender=2, incarnation=inc, seq=k, t=k * H if t is None else t, z=z, flows=flows, final=final)


def decode(payload, m=1, h=H, key_sender=2):
    return decode_async(payload, ENV, key_sender=key_sender, m=m, neighbours=NEIGHBOURS_OF_2, h=h)


def test_a_flow_message_round_trips_to_the_last_bit():
    w = writer()
    msg = flow(final=True)
    first = decode(encode_flow(w, msg, attempt=3, to=5))
    second = decode(encode_flow(w, msg))
    assert type(first) is FlowPacket
    assert first.message == msg  # every float's bits, the incarnations of the flows, the final flag
    assert first.message.same_value(msg) and first.message.final
    assert (first.attempt, second.attempt) == (3, 0)
    assert (first.header_seq, second.header_seq) == (0, 1)  # the header counts every message on the key
    assert (first.to, second.to) == (5, BROADCAST)
    assert first.is_for(5) and not first.is_for(3) and second.is_for(3)
    assert len(encode_flow(w, msg)) == flow_size(1, 2)


def test_a_flow_message_with_several_channels_and_no_flows_round_trips():
    msg = FlowMessage(sender=2, incarnation=77, seq=0, t=0.0, z=(1.5, -2.25, 3e100), flows=(), final=False)
    assert decode(encode_flow(writer(), msg), m=3).message == msg
    msg2 = FlowMessage(sender=2, incarnation=77, seq=4, t=4 * H, z=(1.0, 2.0), flows=((5, 1, (0.5, -0.5)),))
    assert decode(encode_flow(writer(), msg2), m=2).message == msg2


def test_an_ack_round_trips():
    w = writer()
    w.seq = 41
    got = decode(encode_ack(w, Ack(sender=2, to=3, to_incarnation=2**60 + 1, seq=2000)))
    assert type(got) is AckPacket
    assert got.ack == Ack(sender=2, to=3, to_incarnation=2**60 + 1, seq=2000)
    assert got.header_seq == 41


def test_a_writer_cannot_write_another_agents_message():
    with pytest.raises(ValueError, match="agent 2 cannot write the message of agent 2"):
        encode_flow(writer(inc=1), flow(inc=2))
    with pytest.raises(ValueError, match="agent 3 cannot write"):
        encode_flow(writer(sender=3), flow())


def test_hellos_and_aborts_pass_and_a_lockstep_stage_value_is_refused():
    w = writer()
    hello = decode(w.hello())
    assert type(hello) is protocol.StageMessage and hello.is_hello
    abort = decode(w.abort(12, protocol.FaultKind.STOPPED, None))
    assert type(abort) is protocol.AbortMessage and abort.fault is protocol.FaultKind.STOPPED
    with pytest.raises(WireError) as info:
        decode(w.stage(3, 0, (1.0,)))
    assert info.value.reason is Reject.TYPE
    assert "lockstep stage value" in str(info.value)


def _fields(payload: bytes, **override) -> bytes:
    """``payload`` with header fields replaced (by name)."""
    names = ("magic", "v", "typ", "run", "dig", "sender", "inc", "seq", "k", "flags", "m")
    values = dict(zip(names, protocol.STAGE_HEADER.unpack_from(payload)))
    values.update(override)
    return protocol.STAGE_HEADER.pack(*(values[n] for n in names)) + payload[protocol.STAGE_HEADER_SIZE:]


def _at(payload: bytes, offset: int, fmt: str, *values) -> bytes:
    b = bytearray(payload)
    struct.pack_into(fmt, b, offset, *values)
    return bytes(b)


GOOD = encode_flow(writer(), flow())
H0 = protocol.STAGE_HEADER_SIZE
FIRST_FLOW = H0 + 8 + 8 + 10  # t, z, attempt, to, count
OTHER_RUN = protocol.Envelope("run-other", ENV.digest)
OTHER_DIGEST = protocol.Envelope(ENV.run, "ffffffffffffffff")


@pytest.mark.parametrize("payload, reason, words", [
    (b"\x00" * (async_wire.MAX_FLOW_BYTES + 1), Reject.TOO_LARGE, "at most"),
    (b"XY" + GOOD[2:], Reject.MALFORMED, "not a message"),
    (GOOD[:10], Reject.MALFORMED, "10 bytes"),
    (_fields(GOOD, v=protocol.SCHEMA_VERSION + 1), Reject.SCHEMA, "expected"),
    (_fields(GOOD, run=OTHER_RUN.run_hash), Reject.RUN, "another run"),
    (_fields(GOOD, dig=OTHER_DIGEST.digest_bytes), Reject.DIGEST, "different scenario"),
    (_fields(GOOD, sender=3), Reject.SENDER_KEY, "sender 3 on the key of agent 2"),
    (_fields(GOOD, typ=10), Reject.TYPE, "expected 8 (flow)"),
    (_fields(GOOD, m=2), Reject.FIELD, "2 channel(s), expected 1"),
    (_fields(GOOD, k=-1), Reject.OUT_OF_RANGE, "flow sequence -1"),
    (_fields(GOOD, flags=2), Reject.FIELD, "flags"),
    (GOOD[:H0 + 8], Reject.FIELD, "at least"),
    (GOOD + b"\x00", Reject.FIELD, "with 2 flows"),
    (GOOD[:-1], Reject.FIELD, "with 2 flows"),
    (_at(GOOD, H0 + 16, "<IIH", 0, BROADCAST, 3), Reject.FIELD, "with 3 flows"),
    (_at(GOOD, H0 + 20, "<I", 4), Reject.NOT_NEIGHBOUR, "a copy to agent 4"),
    (_at(GOOD, H0, "<d", math.nan), Reject.NON_FINITE, "nan"),
    (_at(GOOD, H0 + 8, "<d", math.inf), Reject.NON_FINITE, "inf"),
    (_at(GOOD, FIRST_FLOW + 12, "<d", -math.inf), Reject.NON_FINITE, "-inf"),
    (_at(GOOD, FIRST_FLOW, "<I", 4), Reject.NOT_NEIGHBOUR, "flows to [4]"),
    (_at(GOOD, FIRST_FLOW, "<I", 3), Reject.FIELD, "names a neighbour twice"),
    (_at(GOOD, H0, "<d", 7 * H + 1e-12), Reject.FIELD, "expected k h"),
])
def test_each_bad_flow_message_gets_its_typed_reason(payload, reason, words):
    with pytest.raises(WireError) as info:
        decode(payload)
    assert info.value.reason is reason
    assert words in str(info.value)


ACK = encode_ack(writer(), Ack(sender=2, to=3, to_incarnation=9, seq=5))


@pytest.mark.parametrize("payload, reason, words", [
    (ACK + b"\x00", Reject.FIELD, "an ack of"),
    (_fields(ACK, flags=1), Reject.FIELD, "stage byte 1"),
    (_fields(ACK, m=1), Reject.FIELD, "m 1"),
    (_fields(ACK, k=-3), Reject.OUT_OF_RANGE, "sequence -3"),
    (_at(ACK, H0, "<I", 4), Reject.NOT_NEIGHBOUR, "agent 4, not its neighbour"),
])
def test_each_bad_ack_gets_its_typed_reason(payload, reason, words):
    with pytest.raises(WireError) as info:
        decode(payload)
    assert info.value.reason is reason
    assert words in str(info.value)


def test_the_type_codes_are_fixed_and_distinct_from_the_lockstep_ones():
    lockstep = {protocol.STAGE_TYPE, protocol.ABORT_TYPE, *protocol.MEMBER_TYPES}
    assert (FLOW_TYPE, ACK_TYPE) == (8, 9)
    assert not {FLOW_TYPE, ACK_TYPE} & lockstep


def test_without_h_the_time_is_not_checked_but_everything_else_is():
    odd = encode_flow(writer(), flow(t=0.123))
    assert decode(odd, h=None).message.t == 0.123
    with pytest.raises(WireError):
        decode(odd)


def test_the_addressee_is_read_without_decoding_and_only_from_a_flow_message():
    assert async_wire.addressee(encode_flow(writer(), flow(), to=3), 1) == 3
    assert async_wire.addressee(encode_flow(writer(), flow()), 1) == BROADCAST
    assert async_wire.addressee(ACK, 1) is None  # an ack names its addressee in its own field
    assert async_wire.addressee(writer().hello(), 1) is None
    assert async_wire.addressee(GOOD[:H0 + 20], 1) is None  # too short to hold one
