"""The agent's receive path: what comes from the wire and the inbox, checked once and put where it belongs.

Every sample on an in-neighbour's ``z/<j>`` ring is decoded here
(``protocol.decode_z``: run, digest, sender, size and finiteness checked);
then its incarnation and sequence number are checked, whatever its type
(``streams.py``: one writer, one counter per key; a second incarnation, or an
older number that is not a replay, is a ``CONFLICT`` fault naming the
sender; a new life of a departed sender is accepted only where
docs/membership.md says so); then it is taken: a stage value into its slot
(:class:`StageSlots`: each taken once, an identical duplicate ignored, a
different value a conflict), an abort noted, an open-membership message
handed to the join handshake.  Anything refused is counted by its ``Reject``
reason; the first of each reason is reported.  Inbox items (token changes,
stop and leave requests) are applied here too.

It also offers the three ways the stepping thread waits: :meth:`wait_on`
(one neighbour's ring), :meth:`wait_any` (the inbox, then every ring) and
:meth:`pump` (what is already there, without blocking).
"""
from __future__ import annotations

import logging
import time
from collections import Counter
from typing import TYPE_CHECKING, Protocol

from agent_runtime.agent.slots import ACCEPTED, CONFLICT, Offer, StageSlots
from agent_runtime.agent.state import Position
from agent_runtime.agent.streams import AGAIN, EARLIER, NEXT, OTHER, KeyStreams, Message
from agent_runtime.agent.telemetry import Events
from agent_runtime.contract import keys, protocol
from agent_runtime.contract.presence import Change, Presence
from agent_runtime.contract.protocol import AbortMessage, EventKind, FaultKind, MemberMessage, Reject, StageMessage
from agent_runtime.core.errors import AgentFault, WireError
from agent_runtime.transport.inbox import Empty, Inbox, InboxKind

if TYPE_CHECKING:
    from agent_runtime.agent.link import Link
    from agent_runtime.core.membership import EdgeBook

log = logging.getLogger("consensus.agent")

_REASON_OF = {Offer.STALE: Reject.STALE, Offer.AHEAD: Reject.AHEAD, Offer.DUPLICATE: Reject.DUPLICATE}


def _what(msg: Message) -> str:
    """A message that is not a stage value, in words: ``a drop message for agent 1 at step 12``."""
    if type(msg) is AbortMessage:
        return f"an abort ({msg.fault}) at step {msg.step}"
    return f"a {msg.kind} message for agent {msg.target} at step {msg.step}"


class OpenMembership(Protocol):
    """What the receive path asks of the open-membership bookkeeping (``joining.Membership``)."""

    book: EdgeBook
    leave_requested: bool

    def expects(self, j: int, msg: StageMessage) -> bool: ...
    def on_message(self, j: int, msg: MemberMessage) -> None: ...
    def depart(self, j: int, step: int, stage: int, why: str) -> None: ...


class Rejections:
    """Refused messages counted by (the key's agent, reason); the first of each reason is reported."""

    def __init__(self, agent_id: int, run: str, position: Position, events: Events) -> None:
        self.i = agent_id
        self.run = run
        self.position = position
        self.events = events
        self.counts: Counter[tuple[int, Reject]] = Counter()
        self._reasons_seen: set[Reject] = set()

    def count(self, j: int, reason: Reject, text: str) -> None:
        self.counts[(j, reason)] += 1
        if reason not in self._reasons_seen:
            self._reasons_seen.add(reason)
            msg = (f"agent {self.i}: rejected a message on {keys.z_key(self.run, j)} at step {self.position.step}: "
                   f"{text} (further rejections for this reason are only counted)")
            log.warning("%s", msg)
            self.events.send(EventKind.REJECTED, self.position.step, msg, neighbour=j)

    def on(self, j: int) -> int:
        """How many messages on j's key were refused."""
        return sum(n for (key, _), n in self.counts.items() if key == j)

    def reasons_on(self, j: int) -> str:
        """``"12 malformed, 3 run id"``: what was refused on j's key."""
        return ", ".join(f"{n} {r}" for (key, r), n in sorted(self.counts.items(), key=str) if key == j)

    def by_reason(self) -> dict[str, int]:
        out: Counter[str] = Counter()
        for (_, reason), n in self.counts.items():
            out[str(reason)] += n
        return dict(out)


class Receiver:
    """Takes samples and inbox items; holds what they established (slots, presence, aborts, departures)."""

    def __init__(self, *, agent_id: int, env: protocol.Envelope, m: int, secure: bool, scenario: str,
                 monitor_wanted: bool, link: Link, inbox: Inbox, slots: StageSlots, presence: Presence,
                 position: Position, events: Events, rejections: Rejections, rejoin: bool = False) -> None:
        self.i = agent_id
        self.env = env
        self.m = m
        self.secure = secure
        self.scenario = scenario
        self.monitor_wanted = monitor_wanted
        self.link = link
        self.inbox = inbox
        self.slots = slots
        self.presence = presence
        self.position = position
        self.events = events
        self.rejections = rejections
        self.rings = link.rings
        self.wake = link.wake  # the watchdog's poke: not a message
        self.streams = KeyStreams()
        #: open membership: may a new process on a departed neighbour's key rejoin? (secure, or --allow-insecure-rejoin)
        self.rejoin = rejoin
        self.aborted: dict[int, AbortMessage] = {}  # in-neighbour -> the abort it sent
        self.left_at: dict[int, int] = {}  # in-neighbour -> the step it said it leaves at (its "left" abort)
        self.gone_at: dict[int, float] = {}  # in-neighbour -> when its token disappeared
        #: in-neighbours whose token vanished and on whose key another process spoke since (rejoin allowed):
        #: their old life is over, whatever a liveliness query says now (the new process holds the token)
        self.successor: set[int] = set()
        self.membership: OpenMembership | None = None  # open membership: the join handshake (joining.py)
        self.conflicts: list[str] = []  # every conflict found, named (for the result)

    # --- samples ---------------------------------------------------------------------
    def take(self, j: int, sample) -> None:
        """One sample from j's ring: decoded and checked here, then applied (or counted as refused)."""
        payload = sample.payload.to_bytes()
        if payload == self.wake:
            return
        try:
            msg = protocol.decode_z(payload, self.env, key_sender=j, m=self.m)
        except WireError as err:
            self.rejections.count(j, err.reason, str(err))
            return
        self.take_msg(j, msg)

    def take_msg(self, j: int, msg: Message) -> None:
        """A checked message from j's key: its incarnation and number first, then by type."""
        seen = self.streams.see(msg)
        if seen is OTHER:
            if not self._new_life(j, msg):
                return
        elif seen is EARLIER:
            self.rejections.count(j, Reject.INCARNATION, f"a message of an earlier life of agent {j} (incarnation "
                                  f"{msg.incarnation:x}) after a new one began")
            return
        elif seen is NEXT and j in self.successor:
            self._conflict(j, self._two_incarnations(j, msg) + " (its token vanished and came back)")
        typ = type(msg)
        if typ is StageMessage:
            self._stage(j, msg, seen is not AGAIN)
        elif seen is AGAIN:
            if self.streams.replayed(msg):
                self.rejections.count(j, Reject.DUPLICATE, f"{Reject.DUPLICATE}: {_what(msg)} number {msg.seq} again")
                return
            self._conflict(j, f"agent {j} sent {_what(msg)} with sequence number {msg.seq} after "
                           f"{self.streams.last_seq(j)}: two processes claim id {j}, or an injector")
        elif typ is AbortMessage:
            self._abort(j, msg)
        elif self.membership is None:
            self.rejections.count(j, Reject.TYPE, f"{msg.kind} message without open membership")
        else:
            self.membership.on_message(j, msg)

    def _stage(self, j: int, msg: StageMessage, newer: bool) -> None:
        membership = self.membership
        if newer:
            left = self.left_at.get(j)
            if left is not None and not msg.is_hello and msg.step >= left:
                self._conflict(j, f"agent {j} sent step {msg.step} stage {msg.stage} after it said it leaves at step "
                               f"{left}: two processes claim id {j}, or an injector")
            if membership is not None and not membership.expects(j, msg):
                return  # a neighbour outside its edge's life: expected around leaves and joins, not junk
        # a newer message just became its key's last number
        verdict = self.slots.offer(msg, self.position.step, newer, msg.seq if newer else self.streams.last_seq(j))
        if verdict is ACCEPTED:
            return
        if verdict is CONFLICT:
            self._conflict(j, self.slots.conflict)
        reason = _REASON_OF[verdict]
        self.rejections.count(j, reason, f"{reason}: step {msg.step} stage {msg.stage} while at step "
                              f"{self.position.step}")

    def _abort(self, j: int, msg: AbortMessage) -> None:
        if msg.fault == FaultKind.LEFT:
            self.left_at[j] = msg.step
            if self.membership is not None:
                self.membership.depart(j, msg.step, 0, "left as it announced")
                return
        self.presence.gone.add(j)
        self.aborted[j] = msg

    def _conflict(self, j: int, text: str) -> None:
        self.conflicts.append(text)
        raise AgentFault(f"agent {self.i}: {text}", FaultKind.CONFLICT, j)

    def _two_incarnations(self, j: int, msg: Message) -> str:
        return (f"messages from two incarnations of agent {j} ({self.streams.incarnation(j):x} and "
                f"{msg.incarnation:x}): two processes claim id {j}, or an injector")

    def _new_life(self, j: int, msg: Message) -> bool:
        """Another incarnation on j's key: a new life of j (True), or refused, or a conflict (docs/membership.md).

        A new life only with open membership, once j's life here is over (its edge ended: it left, crashed,
        stopped or was dropped) and only if a rejoin is allowed: in secure mode the policies (the router's, a
        direct session's) let only j's own certificate put on j's key; on plain TCP nothing proves who it is,
        so it is refused unless ``--allow-insecure-rejoin``.  Another incarnation while j's life goes on is a
        conflict, except while j's token has vanished and its departure is not yet taken (then the message
        waits: a joiner repeats).
        """
        ms = self.membership
        if ms is None:
            self._conflict(j, self._two_incarnations(j, msg))
        if not ms.book.is_open(j, self.position.step):
            if not self.rejoin:
                self.rejections.count(j, Reject.REJOIN, f"a new process on agent {j}'s key (incarnation "
                                      f"{msg.incarnation:x}) after agent {j} left: refused: on plain TCP nothing "
                                      f"proves that it is agent {j} (a rejoin needs --secure; --allow-insecure-rejoin "
                                      "accepts one at that risk)")
                return False
            old = self.streams.incarnation(j)
            self.streams.new_life(msg)
            self.slots.forget(j)
            for gone in (self.aborted, self.left_at, self.gone_at):
                gone.pop(j, None)
            self.presence.gone.discard(j)
            self.successor.discard(j)
            log.info("agent %d: a new life of agent %d (incarnation %x, after %x) at step %d", self.i, j,
                     msg.incarnation, old, self.position.step)
            return True
        if j in self.gone_at:
            if self.rejoin:
                self.successor.add(j)
            return False
        self._conflict(j, self._two_incarnations(j, msg))
        return False  # pragma: no cover - _conflict raises

    # --- inbox -----------------------------------------------------------------------
    def handle(self, item: tuple) -> None:
        """Apply one inbox item to the agent's bookkeeping; raise the fault it implies."""
        kind = item[0]
        if kind is InboxKind.TOKEN:
            self._token(item[1], item[2])
        elif kind is InboxKind.STOP:
            raise item[1]
        elif kind is InboxKind.LEAVE and self.membership is not None:
            self.membership.leave_requested = True

    def _token(self, tok: keys.Token, appeared: bool) -> None:
        change = self.presence.update(tok, appeared)
        if change is Change.GONE:
            if self.membership is None or self.membership.book.is_open(tok.agent, self.position.step):
                self.gone_at.setdefault(tok.agent, time.monotonic())
        elif change is Change.FOREIGN:
            text = (f"agent {self.i}: agent {tok.agent} announces scenario digest {tok.digest} in run "
                    f"{self.env.run!r}, this agent has {self.env.digest} ({self.scenario})")
            if self.secure:  # an authenticated token: a real misconfiguration, refuse at once
                raise AgentFault(f"{text}: refused; start every agent with the same scenario file and the "
                                 "same options", FaultKind.DIGEST, tok.agent)
            # without authentication the token may be forged: it never counts, and a run may still start
            text += ": it does not count until every agent runs the same scenario file with the same options"
            log.warning("%s", text)
            self.events.send(EventKind.WARNING, self.position.step, text, neighbour=tok.agent)
        elif change is Change.MONITOR_LOST and self.monitor_wanted:
            log.warning("agent %d: the monitor left at step %d (t = %g): carrying on; the recording will "
                        "be incomplete", self.i, self.position.step, self.position.t())

    def still_gone(self, j: int) -> bool:
        """Ask again before blaming j: a forged token that came and went must not kill a live neighbour."""
        if j in self.successor:
            return True  # another process spoke on its key after its token vanished: the old one is gone
        # its token came back (pushed: a link that dropped and came back), or a query finds it now
        if j in self.presence.alive or self.link.is_alive(j):
            self.gone_at.pop(j, None)
            self.presence.back(j)
            return False
        return True

    # --- waiting ---------------------------------------------------------------------
    def pump(self) -> None:
        """Everything already waiting, without blocking: events first, then every neighbour's ring."""
        while not self.inbox.empty():
            self.handle(self.inbox.get(0.0))
        for j, ring in self.rings.items():
            while (sample := ring.try_recv()) is not None:
                self.take(j, sample)

    def wait_any(self, timeout: float) -> None:
        """Handle what is waiting, then block for an event at most ``timeout`` s (rings drained after)."""
        self.pump()
        try:
            self.handle(self.inbox.get(timeout))
        except Empty:
            pass
        self.pump()

    def wait_on(self, j: int, timeout: float) -> None:
        """Block on j's ring until a message, an event or ``timeout`` s; then handle what came."""
        sample = self.rings[j].try_recv()
        if sample is None:
            sample = self.link.block_on(j, timeout)
        if sample is not None:
            self.take(j, sample)
        while not self.inbox.empty():
            self.handle(self.inbox.get(0.0))

    def read_idle(self, j: int) -> None:
        """Take what waits on j's ring without blocking (a key nobody blocks on)."""
        ring = self.rings[j]
        while (sample := ring.try_recv()) is not None:
            self.take(j, sample)
