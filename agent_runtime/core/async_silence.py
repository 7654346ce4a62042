"""Timing async: when a silent neighbour counts as departed (docs/async.md, "A cut, and the grace").

Pure: the caller passes the time (wall seconds, any monotonic origin).  In async a vanished
liveliness token is not a departure by itself: under a link cut longer than the Zenoh lease the
token vanishes although the neighbour is alive and the link will come back, and loss (a cut is
loss) must behave like extra delay.  So a neighbour is *departed by silence* only when both hold:
its token is gone, and nothing of it (a flow message, an ack) has arrived for ``grace`` seconds.
A message, or its token coming back, within the grace ends the silence: nothing happened but delay.
Its own word (an abort, a final message) is not decided here: the caller acts on it at once.

It also keeps what the result reports: how many silences with the token gone ended by the
neighbour coming back, and the longest silence (the longest gap between two of a neighbour's
messages, whether or not its token went).
"""
from __future__ import annotations

import math
from collections.abc import Iterable
from dataclasses import dataclass

#: seconds (wall) a neighbour may stay silent with its token gone before it counts as departed.  Longer
#: than the 20 s cut the async mode promises to survive, plus the ~10 s Zenoh lease and a reconnection.
DEFAULT_GRACE = 60.0


def grace_problems(grace: object) -> list[str]:
    """Why ``grace`` cannot be a silence grace (empty: it can)."""
    if isinstance(grace, bool) or not isinstance(grace, (int, float)) or not (math.isfinite(grace) and grace > 0):
        return [f"silence-grace: expected a finite number of seconds > 0, found {grace!r}"]
    return []


@dataclass
class _Heard:
    last: float  # when the neighbour was last heard from (or when the watch started)
    vanished: float | None = None  # when its token vanished, while it has not been heard from since
    loss: float | None = None  # the vanishing last counted (the caller notices one loss again and again)
    returned: bool = True  # that loss has been counted as a return


class SilenceWatch:
    """Per neighbour: when it was last heard from, whether its token is gone; who is departed by silence."""

    def __init__(self, grace: float, neighbours: Iterable[int], now: float) -> None:
        problems = grace_problems(grace)
        if problems:
            raise ValueError(problems[0])
        self.grace = float(grace)
        self._of = {j: _Heard(now) for j in neighbours}
        self.came_back = 0  # token losses that ended by a message or the token's return
        self.longest = 0.0  # s: the longest gap between two messages of one neighbour
        self.longest_of: int | None = None
        self.token_losses = 0  # how many times a neighbour's token vanished (each vanishing once)

    def heard(self, j: int, now: float) -> None:
        """A message of j arrived (any valid one: it is alive and its link carries)."""
        h = self._of.get(j)
        if h is None:
            return
        self._gap(j, now - h.last)
        if h.vanished is not None:
            h.vanished = None
            self._returned(h)
        h.last = now

    def _gap(self, j: int, gap: float) -> None:
        if gap > self.longest:
            self.longest, self.longest_of = gap, j

    def _returned(self, h: _Heard) -> None:
        if not h.returned:
            h.returned = True
            self.came_back += 1

    def token_gone(self, j: int, at: float) -> None:
        """j's liveliness token vanished at ``at`` (a second notice of the same loss changes nothing)."""
        h = self._of.get(j)
        if h is not None and h.vanished is None:
            h.vanished = at
            if at != h.loss:  # a new vanishing (messages may go on arriving while the token stays gone)
                h.loss, h.returned = at, False
                self.token_losses += 1

    def token_back(self, j: int) -> None:
        """j's token is there again: no departure pending; its silence goes on until its next message."""
        h = self._of.get(j)
        if h is not None and h.vanished is not None:
            h.vanished = None
            self._returned(h)

    def silent_for(self, j: int, now: float) -> float:
        return now - self._of[j].last

    def expired(self, now: float) -> list[int]:
        """The neighbours whose token is gone and who have been silent for the grace or longer (in id order)."""
        return sorted(j for j, h in self._of.items() if h.vanished is not None and now - h.last >= self.grace)

    def pending(self) -> list[int]:
        """The neighbours whose token is gone, within the grace."""
        return sorted(j for j, h in self._of.items() if h.vanished is not None)

    def forget(self, j: int, now: float | None = None) -> None:
        """j's edge ended: it is watched no more.  ``now`` (a departure): its silence until now counts as one;
        without it (it finished) the quiet after its final message is no silence."""
        h = self._of.pop(j, None)
        if h is not None and now is not None:
            self._gap(j, now - h.last)

    def summary(self, now: float) -> dict:
        """What the agent's result reports (the longest silence counts one still going on)."""
        longest, of = self.longest, self.longest_of
        for j, h in self._of.items():
            if h.vanished is not None and now - h.last > longest:
                longest, of = now - h.last, j
        return {"grace_s": self.grace, "token_losses": self.token_losses, "came_back": self.came_back,
                "longest_s": longest, "longest_of": of, "pending": self.pending()}


__all__ = ["DEFAULT_GRACE", "SilenceWatch", "grace_problems"]
