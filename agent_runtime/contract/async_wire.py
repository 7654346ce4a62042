"""The asynchronous mode's messages on ``z/<i>``: flow messages and acknowledgements, in binary.

They share the lockstep's binary header (``protocol.STAGE_HEADER``: magic, version, type, run
hash, digest, sender, incarnation, header sequence, then a step field, a stage byte and m), with
type codes of their own, fixed on the wire::

    flow (8):  header (step = the flow sequence k, stage byte = flags: bit 0 final, m)
               | t f64 | z m x f64 | attempt u32 | to u32 | n u16 | n x (neighbour u32 | its incarnation u64 | m x f64)
    ack  (9):  header (step = the sequence acknowledged, stage byte 0, m 0) | to u32 | to's incarnation u64

The header's sequence counts every message the process put on its key (hellos, flows, acks,
aborts alike), so a receiver sees a gap when a message never reached it; the flow sequence k is
the sender's step count (a retransmission repeats it, with ``attempt`` 1, 2, ...: the injected
faults draw a retransmission's fate from it, ``core/async_faults.py``).  ``to`` is the neighbour the
copy is for (``BROADCAST``: every neighbour): with injected faults each neighbour's copy meets its
own fate at the sender (lost, or put after its own delay), and a receiver ignores the copies meant
for others.  A flow message states,
for each neighbour j of the sender, the cumulative mass P_sender,j it has sent to that life of j.

``decode_async`` checks everything once, here, and raises ``WireError`` with a ``Reject`` reason:
sizes, the header, finite numbers, flows naming only neighbours of the sender (each once), t equal
to k h of the sender, acks naming a neighbour of the sender.  It also takes what the asynchronous
agent hears besides: barrier hellos and aborts (``protocol.decode_z``'s stage layout).
"""
from __future__ import annotations

import math
import struct
from collections.abc import Collection
from dataclasses import dataclass

from agent_runtime.contract import protocol
from agent_runtime.contract.protocol import (ABORT_TYPE, SCHEMA_VERSION, STAGE_HEADER, STAGE_HEADER_SIZE, STAGE_MAGIC,
                                             STAGE_TYPE, AbortMessage, Envelope, Reject, StageMessage, Writer, brief)
from agent_runtime.core.async_flows import Ack, FlowMessage
from agent_runtime.core.errors import WireError

FLOW_TYPE, ACK_TYPE = 8, 9
FINAL_FLAG = 1
BROADCAST = 0xFFFFFFFF  # a flow copy for every neighbour (no injected faults: one put per step)
MAX_FLOW_BYTES = 64 * 1024  # a flow message of a sender with about 2 700 neighbours (m = 1): nothing larger is read
_ATTEMPT_COUNT = struct.Struct("<IIH")  # attempt, to, number of flows
_PEER = struct.Struct("<IQ")
_T = struct.Struct("<d")


@dataclass(frozen=True, slots=True)
class FlowPacket:
    """A decoded flow message and what the wire adds: the header sequence, the attempt, the addressee."""

    message: FlowMessage
    header_seq: int
    attempt: int
    to: int = BROADCAST

    def is_for(self, agent: int) -> bool:
        return self.to == BROADCAST or self.to == agent


@dataclass(frozen=True, slots=True)
class AckPacket:
    ack: Ack
    header_seq: int


def _head(writer: Writer, typ: int, step: int, stage: int, m: int) -> bytes:
    seq = writer.seq
    writer.seq += 1
    env = writer.env
    return STAGE_HEADER.pack(STAGE_MAGIC, SCHEMA_VERSION, typ, env.run_hash, env.digest_bytes, writer.origin.sender,
                             writer.origin.incarnation, seq, step, stage, m)


def encode_flow(writer: Writer, msg: FlowMessage, attempt: int = 0, to: int = BROADCAST) -> bytes:
    """``msg`` in the flow layout, the copy for ``to``; the writer's origin must be the message's sender and life."""
    if (msg.sender, msg.incarnation) != (writer.origin.sender, writer.origin.incarnation):
        raise ValueError(f"agent {writer.origin.sender} cannot write the message of agent {msg.sender}")
    m = len(msg.z)
    floats = struct.Struct(f"<{m}d")
    parts = [_head(writer, FLOW_TYPE, msg.seq, FINAL_FLAG if msg.final else 0, m), _T.pack(msg.t), floats.pack(*msg.z),
             _ATTEMPT_COUNT.pack(attempt, to, len(msg.flows))]
    for j, inc, p in msg.flows:
        parts += [_PEER.pack(j, inc), floats.pack(*p)]
    return b"".join(parts)


def encode_ack(writer: Writer, ack: Ack) -> bytes:
    return _head(writer, ACK_TYPE, ack.seq, 0, 0) + _PEER.pack(ack.to, ack.to_incarnation)


def addressee(payload: bytes, m: int) -> int | None:
    """The ``to`` of a flow copy, read without decoding it (None: not a flow message of m channels).

    Only to skip the copies meant for other neighbours; whatever is used is decoded in full."""
    at = STAGE_HEADER_SIZE + 8 + 8 * m + 4
    if len(payload) < at + 4 or payload[:2] != STAGE_MAGIC or payload[3] != FLOW_TYPE:
        return None
    return int.from_bytes(payload[at:at + 4], "little")


def flow_size(m: int, n_flows: int) -> int:
    """The bytes of a flow message with m channels and ``n_flows`` neighbours."""
    return STAGE_HEADER_SIZE + 8 + 8 * m + _ATTEMPT_COUNT.size + n_flows * (_PEER.size + 8 * m)


def _fail(reason: Reject, text: str) -> WireError:
    return WireError(reason, f"{reason}: {text}")


def decode_async(payload: bytes, env: Envelope, *, key_sender: int, m: int, neighbours: Collection[int],
                 h: float | None = None) -> StageMessage | AbortMessage | FlowPacket | AckPacket:
    """A message from ``z/<key_sender>`` in an asynchronous run: a flow, an ack, a hello or an abort.

    ``neighbours``: the sender's neighbours by the scenario (the only ids its flows and acks may
    name); ``h``: the sender's step (its flow messages must say t = k h).
    """
    if len(payload) > MAX_FLOW_BYTES:
        raise _fail(Reject.TOO_LARGE, f"{len(payload)} bytes, at most {MAX_FLOW_BYTES} expected")
    if len(payload) < STAGE_HEADER_SIZE or payload[:2] != STAGE_MAGIC:
        raise _fail(Reject.MALFORMED, f"{len(payload)} bytes that are not a message of this runtime "
                    f"(starting {brief(bytes(payload[:8]))})")
    typ = payload[3]
    if typ in (STAGE_TYPE, ABORT_TYPE):
        msg = protocol.decode_z(payload, env, key_sender=key_sender, m=m)
        if type(msg) is StageMessage and not msg.is_hello:
            raise _fail(Reject.TYPE, f"a lockstep stage value (step {msg.step} stage {msg.stage}) in an "
                        "asynchronous run")
        return msg
    magic, ver, typ, run, dig, sender, inc, seq, k, flags, mm = protocol.checked_header(payload, env, key_sender)
    if typ == ACK_TYPE:
        return _ack(payload, key_sender, inc, seq, k, flags, mm, neighbours)
    if typ != FLOW_TYPE:
        raise _fail(Reject.TYPE, f"{typ} on this key, expected {FLOW_TYPE} (flow), {ACK_TYPE} (ack), "
                    f"{STAGE_TYPE} (hello) or {ABORT_TYPE} (abort)")
    if mm != m:
        raise _fail(Reject.FIELD, f"a flow message with {mm} channel(s), expected {m}")
    if k < 0:
        raise _fail(Reject.OUT_OF_RANGE, f"flow sequence {k}")
    if flags & ~FINAL_FLAG:
        raise _fail(Reject.FIELD, f"flow flags {flags:#x}, only bit 0 (final) is defined")
    fixed = STAGE_HEADER_SIZE + 8 + 8 * m + _ATTEMPT_COUNT.size
    if len(payload) < fixed:
        raise _fail(Reject.FIELD, f"a flow message of {len(payload)} bytes, at least {fixed} expected")
    floats = struct.Struct(f"<{m}d")
    at = STAGE_HEADER_SIZE
    (t,) = _T.unpack_from(payload, at)
    z = floats.unpack_from(payload, at + 8)
    attempt, to, n = _ATTEMPT_COUNT.unpack_from(payload, at + 8 + 8 * m)
    if len(payload) != flow_size(m, n):
        raise _fail(Reject.FIELD, f"a flow message of {len(payload)} bytes with {n} flows, expected "
                    f"{flow_size(m, n)} bytes")
    at = fixed
    flows = []
    for _ in range(n):
        j, jinc = _PEER.unpack_from(payload, at)
        flows.append((j, jinc, floats.unpack_from(payload, at + _PEER.size)))
        at += _PEER.size + 8 * m
    bad = [x for x in (t, *z, *(x for _, _, p in flows for x in p)) if not math.isfinite(x)]
    if bad:
        raise _fail(Reject.NON_FINITE, f"a flow message of agent {key_sender} holds {bad[0]}")
    named = [j for j, _, _ in flows]
    strangers = sorted(set(named) - set(neighbours))
    if strangers:
        raise _fail(Reject.NOT_NEIGHBOUR, f"agent {key_sender} states flows to {brief(strangers)}, which are not its "
                    "neighbours")
    if len(set(named)) != len(named):
        raise _fail(Reject.FIELD, f"agent {key_sender} names a neighbour twice in its flows {brief(named)}")
    if to != BROADCAST and to not in neighbours:
        raise _fail(Reject.NOT_NEIGHBOUR, f"agent {key_sender} addresses a copy to agent {to}, not its neighbour")
    if h is not None and t != k * h:
        raise _fail(Reject.FIELD, f"agent {key_sender}'s message {k} says t = {t!r}, expected k h = {k * h!r}")
    msg = FlowMessage(sender=key_sender, incarnation=inc, seq=k, t=t, z=z, flows=tuple(flows),
                      final=bool(flags & FINAL_FLAG))
    return FlowPacket(msg, seq, attempt, to)


def _ack(payload: bytes, key_sender: int, inc: int, seq: int, k: int, stage: int, mm: int,
         neighbours: Collection[int]) -> AckPacket:
    if len(payload) != STAGE_HEADER_SIZE + _PEER.size or stage != 0 or mm != 0:
        raise _fail(Reject.FIELD, f"an ack of {len(payload)} bytes, stage byte {stage}, m {mm}")
    to, to_inc = _PEER.unpack_from(payload, STAGE_HEADER_SIZE)
    if k < 0:
        raise _fail(Reject.OUT_OF_RANGE, f"an ack of sequence {k}")
    if to not in neighbours:
        raise _fail(Reject.NOT_NEIGHBOUR, f"agent {key_sender} acknowledges a message of agent {to}, not its neighbour")
    return AckPacket(Ack(sender=key_sender, to=to, to_incarnation=to_inc, seq=k), seq)


__all__ = ["ACK_TYPE", "BROADCAST", "FLOW_TYPE", "MAX_FLOW_BYTES", "AckPacket", "FlowPacket", "addressee", "decode_async",
           "encode_ack", "encode_flow", "flow_size"]
