"""Stage values by (sender, step, stage): each taken once, duplicates ignored, conflicts named.

Pure (no I/O, no threads): the receive path offers every checked stage
message here and acts on the verdict.
"""
from __future__ import annotations

import enum
from collections.abc import Iterable

from agent_runtime.contract.protocol import StageMessage


class Offer(enum.Enum):
    """What :meth:`StageSlots.offer` made of a message."""

    ACCEPTED = "accepted"
    DUPLICATE = "duplicate"
    CONFLICT = "conflict"
    STALE = "stale"
    AHEAD = "ahead"


class StageSlots:
    """Stage values by (sender, step, stage): each taken once; duplicates ignored; conflicts named.

    ``window`` bounds how far ahead of the receiver's own step a value is
    kept, and how long a used value is remembered to recognise a later
    duplicate or conflict.  With ``repeats`` (open membership) a sender may
    repeat its value while it waits: an identical value with a newer sequence
    number is accepted as a repeat, not refused as a replay.
    """

    def __init__(self, senders: Iterable[int], window: int, *, repeats: bool = False) -> None:
        self.window = window
        self.repeats = repeats
        self.values: dict[int, dict[tuple[int, int], tuple[float, ...]]] = {j: {} for j in senders}
        self.incarnation: dict[int, int] = {}
        self.last_seq: dict[int, int] = {}
        self.hello: set[int] = set()
        self.conflict: str | None = None  # the first conflict, named

    def offer(self, msg: StageMessage, current_step: int) -> Offer:
        j = msg.sender
        pinned = self.incarnation.setdefault(j, msg.incarnation)
        if pinned != msg.incarnation:
            self.conflict = (f"messages from two incarnations of agent {j} ({pinned:x} and {msg.incarnation:x}): "
                             f"two processes claim id {j}, or an injector")
            return Offer.CONFLICT
        newer = msg.seq > self.last_seq.get(j, -1)
        if msg.is_hello:
            self.hello.add(j)
            if newer:
                self.last_seq[j] = msg.seq
            return Offer.ACCEPTED if newer else Offer.DUPLICATE
        slot = (msg.step, msg.stage)
        held = self.values[j].get(slot)
        if held is not None:
            if held == msg.z:
                if newer and self.repeats:  # its sender repeating itself while it waits: harmless
                    self.last_seq[j] = msg.seq
                    return Offer.ACCEPTED
                return Offer.DUPLICATE  # the same message again, or a replay
            self.conflict = (f"conflicting values for agent {j} at step {msg.step} stage {msg.stage}: "
                             f"two processes claim id {j}, or an injector")
            return Offer.CONFLICT
        if msg.step < current_step - self.window:
            return Offer.STALE
        if msg.step > current_step + self.window:
            return Offer.AHEAD
        if not newer:  # an older sequence number for a slot never seen: a second writer
            self.conflict = (f"agent {j} sent step {msg.step} stage {msg.stage} with sequence number {msg.seq} after "
                             f"{self.last_seq[j]}: two processes claim id {j}, or an injector")
            return Offer.CONFLICT
        self.last_seq[j] = msg.seq
        self.values[j][slot] = msg.z
        return Offer.ACCEPTED

    def get(self, j: int, step: int, stage: int) -> tuple[float, ...] | None:
        return self.values[j].get((step, stage))

    def renew(self, j: int, incarnation: int) -> None:
        """A new life of the edge from j (open membership): pin its incarnation afresh, forget its values."""
        self.incarnation[j] = incarnation
        self.last_seq.pop(j, None)
        self.values[j] = {}

    def forget_before(self, step: int) -> None:
        """Drop remembered values older than the window behind ``step``."""
        horizon = step - self.window
        for held in self.values.values():
            for slot in [s for s in held if s[0] < horizon]:
                del held[slot]
