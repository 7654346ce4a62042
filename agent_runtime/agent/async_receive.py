"""The asynchronous agent's receive path: flow messages, acks, hellos and aborts, checked once.

The lockstep ``Receiver`` with another decoder (``async_wire.decode_async``: sizes, the header,
finite numbers, flows naming only neighbours of the sender, t = k h of the sender) and two more
destinations: a flow message goes to ``AsyncAgent.receive`` and an ack to ``receive_ack``, through
the loop's callbacks.  Hellos count only at the start barrier (a restarted neighbour's hello later
is no conflict: its flow messages carry its new life).  Refusals are counted by ``Reject`` reason
as in the lockstep; a copy meant for another neighbour is not a refusal, only counted.
"""
from __future__ import annotations

from collections import Counter
from collections.abc import Callable, Mapping

from agent_runtime.agent.receive import Receiver
from agent_runtime.agent.state import Phase
from agent_runtime.contract.async_wire import BROADCAST, AckPacket, FlowPacket, addressee, decode_async
from agent_runtime.contract.protocol import StageMessage
from agent_runtime.core.errors import WireError


class AsyncReceiver(Receiver):
    """``Receiver`` for a run with timing async; ``on_flow``/``on_ack`` are set by the loop."""

    def __init__(self, *, neighbours_of: Mapping[int, tuple[int, ...]], h_of: Mapping[int, float], **kw) -> None:
        super().__init__(**kw)
        self.neighbours_of = neighbours_of
        self.h_of = h_of
        self.on_flow: Callable[[int, FlowPacket], None] = lambda j, p: None
        self.on_ack: Callable[[int, AckPacket], None] = lambda j, p: None
        self.counts: Counter[str] = Counter()  # "others" (copies for another neighbour), "hellos late"

    def take(self, j: int, sample) -> None:
        payload = sample.payload.to_bytes()
        if payload == self.link.wake:
            return
        if addressee(payload, self.m) not in (BROADCAST, self.i, None):
            self.counts["others"] += 1  # a copy for another neighbour: not ours to use, so not decoded
            return
        try:
            msg = decode_async(payload, self.env, key_sender=j, m=self.m, neighbours=self.neighbours_of[j],
                               h=self.h_of[j])
        except WireError as err:
            self.rejections.count(j, err.reason, str(err))
            return
        kind = type(msg)
        if kind is FlowPacket:
            if msg.is_for(self.i):
                self.on_flow(j, msg)
            else:
                self.counts["others"] += 1
        elif kind is AckPacket:
            if msg.ack.to == self.i:
                self.on_ack(j, msg)
            else:
                self.counts["others"] += 1
        elif kind is StageMessage and self.position.phase is not Phase.BARRIER:
            self.counts["hellos late"] += 1  # a neighbour still at its barrier, or a restart: its flows say
        else:
            self.take_msg(j, msg)
