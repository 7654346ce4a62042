"""Stage values by (sender, step, stage): each taken once, duplicates ignored, conflicts named.

Pure (no I/O, no threads): the receive path offers every checked stage
message here and acts on the verdict.
"""
from __future__ import annotations

import enum
from collections.abc import Iterable

from agent_runtime.contract.protocol import HELLO_STEP, StageMessage


class Offer(enum.Enum):
    """What :meth:`StageSlots.offer` made of a message."""

    ACCEPTED = "accepted"
    DUPLICATE = "duplicate"
    CONFLICT = "conflict"
    STALE = "stale"
    AHEAD = "ahead"


# Read per message (an enum member through its class costs about 100 ns on Python 3.11, a global 20 ns).
ACCEPTED, DUPLICATE, CONFLICT, STALE, AHEAD = Offer.ACCEPTED, Offer.DUPLICATE, Offer.CONFLICT, Offer.STALE, Offer.AHEAD


class StageSlots:
    """Stage values by (sender, step, stage): each taken once; duplicates ignored; conflicts named.

    ``window`` bounds how far ahead of the receiver's own step a value is
    kept, and how long a used value is remembered to recognise a later
    duplicate or conflict.  The sender's incarnation and sequence number are
    checked before, for every message on its key (``streams.py``): ``newer``
    says whether this one's number is above every one before.  With
    ``repeats`` (open membership) a sender may repeat its value while it
    waits: an identical value with a newer number is accepted as a repeat,
    not refused as a replay.
    """

    def __init__(self, senders: Iterable[int], window: int, *, repeats: bool = False) -> None:
        self.window = window
        self.repeats = repeats
        self.values: dict[int, dict[tuple[int, int], tuple[float, ...]]] = {j: {} for j in senders}
        self.hello: set[int] = set()
        self.conflict: str | None = None  # the first conflict, named

    def offer(self, msg: StageMessage, current_step: int, newer: bool, last_seq: int = -1) -> Offer:
        """``newer``: its number is above every one before on its key (``last_seq``, for the text)."""
        j = msg.sender
        if msg.step == HELLO_STEP:  # the barrier's hello (``is_hello`` without a property's call)
            if newer:
                self.hello.add(j)
            return ACCEPTED if newer else DUPLICATE
        slot = (msg.step, msg.stage)
        held = self.values[j].get(slot)
        if held is not None:
            if held == msg.z:
                if newer and self.repeats:  # its sender repeating itself while it waits: harmless
                    return ACCEPTED
                return DUPLICATE  # the same message again, or a replay
            self.conflict = (f"conflicting values for agent {j} at step {msg.step} stage {msg.stage}: "
                             f"two processes claim id {j}, or an injector")
            return CONFLICT
        if msg.step < current_step - self.window:
            return STALE
        if not newer:  # an older sequence number for a slot never seen: a second writer
            self.conflict = (f"agent {j} sent step {msg.step} stage {msg.stage} with sequence number {msg.seq} after "
                             f"{last_seq}: two processes claim id {j}, or an injector")
            return CONFLICT
        if msg.step > current_step + self.window:
            return AHEAD
        self.values[j][slot] = msg.z
        return ACCEPTED

    def get(self, j: int, step: int, stage: int) -> tuple[float, ...] | None:
        return self.values[j].get((step, stage))

    def forget(self, j: int) -> None:
        """A new life of j's key (open membership): the values of its old life mean nothing now."""
        self.values[j] = {}

    def forget_before(self, step: int) -> None:
        """Drop remembered values older than the window behind ``step``."""
        horizon = step - self.window
        for held in self.values.values():
            for slot in [s for s in held if s[0] < horizon]:
                del held[slot]
