"""One writer, one counter: who may speak on an in-neighbour's key ``z/<j>``, checked before anything else.

Pure (no I/O).  Everything on ``z/<j>`` (stage values, hellos, aborts and the
open-membership messages) comes from one ``protocol.Writer`` of one process:
one incarnation, one sequence counter.  The receive path hands every checked
message here first, whatever its type, and acts on what :meth:`KeyStreams.see`
says:

* ``FIRST``: the first message heard on the key; its incarnation is pinned;
* ``NEXT``: the pinned incarnation with a number above every one before (a gap
  is fine: a full ring drops the oldest messages, it never reorders them);
* ``AGAIN``: the pinned incarnation with a number not above the last one: the
  same message again (a replay, or a repeat the caller recognises) or else a
  second writer: a gap that older numbers fill later is never the sender's own
  counter (Zenoh keeps one publisher's messages in order);
* ``EARLIER``: an incarnation whose life on this key ended here (a restart
  began since);
* ``OTHER``: an incarnation never seen while another is pinned: a conflict,
  unless the caller accepts it as a new life (docs/membership.md says when)
  and calls :meth:`KeyStreams.new_life`.

The messages that are not stage values (aborts, membership messages, rare) are
remembered by number for a while, so that a replay of one is told from a
second writer (:meth:`KeyStreams.replayed`); stage values are remembered in
their slots (``slots.py``).
"""
from __future__ import annotations

import enum
from collections import OrderedDict
from dataclasses import dataclass, field

from agent_runtime.contract.protocol import AbortMessage, MemberMessage, StageMessage

Message = StageMessage | AbortMessage | MemberMessage
MEMORY = 256  # non-stage messages remembered per key, by number


class Seen(enum.Enum):
    """What a message's incarnation and number say, before its type is looked at."""

    FIRST = "first"
    NEXT = "next"
    AGAIN = "again"
    EARLIER = "earlier"
    OTHER = "other"


# Read per message: an enum member looked up through its class costs 100-180 ns on Python 3.11, a module
# global about 20 ns.
FIRST, NEXT, AGAIN, EARLIER, OTHER = Seen.FIRST, Seen.NEXT, Seen.AGAIN, Seen.EARLIER, Seen.OTHER


@dataclass
class Stream:
    """One life of one key: its incarnation, its highest number so far, its recent non-stage messages."""

    incarnation: int
    last_seq: int
    recent: OrderedDict[int, Message] = field(default_factory=OrderedDict)


class KeyStreams:
    """The stream of each in-neighbour's key, and the incarnations of its lives that ended here."""

    def __init__(self, memory: int = MEMORY) -> None:
        self.memory = memory
        self.streams: dict[int, Stream] = {}
        self.earlier: dict[int, set[int]] = {}

    def see(self, msg: Message) -> Seen:
        j = msg.sender
        s = self.streams.get(j)
        if s is None:
            self.streams[j] = s = Stream(msg.incarnation, msg.seq)
            self._remember(s, msg)
            return FIRST
        if msg.incarnation != s.incarnation:
            return EARLIER if msg.incarnation in self.earlier.get(j, ()) else OTHER
        if msg.seq > s.last_seq:
            s.last_seq = msg.seq
            if type(msg) is not StageMessage:  # stage values are not kept: the common case makes no call
                self._remember(s, msg)
            return NEXT
        return AGAIN

    def _remember(self, s: Stream, msg: Message) -> None:
        if type(msg) is not StageMessage:
            s.recent[msg.seq] = msg
            if len(s.recent) > self.memory:
                s.recent.popitem(last=False)

    def replayed(self, msg: Message) -> bool:
        """Is this (an ``AGAIN``) exactly a message already taken with that number?"""
        s = self.streams.get(msg.sender)
        return s is not None and s.recent.get(msg.seq) == msg

    def new_life(self, msg: Message) -> None:
        """The sender's key begins a new life with ``msg``: its incarnation pinned afresh, its counter from there."""
        j = msg.sender
        old = self.streams.get(j)
        if old is not None:
            self.earlier.setdefault(j, set()).add(old.incarnation)
        self.streams[j] = s = Stream(msg.incarnation, msg.seq)
        self._remember(s, msg)

    def incarnation(self, j: int) -> int | None:
        s = self.streams.get(j)
        return None if s is None else s.incarnation

    def last_seq(self, j: int) -> int:
        s = self.streams.get(j)
        return -1 if s is None else s.last_seq
