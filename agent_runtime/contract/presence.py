"""What the liveliness tokens say about the processes of a run: the one reading of them.

Pure: fed (token, appeared) pairs by whoever listens: the agent (its link),
the monitor and the launcher's progress line each keep one ``Presence``.
Tokens of ids outside the scenario are ignored, never a reason to refuse;
agent and monitor tokens count only with this run's digest; a disappearance
counts only for a token seen appearing.
"""
from __future__ import annotations

import enum
from collections.abc import Iterable

from agent_runtime.contract import keys


class Change(enum.Enum):
    """What one token change means to the agent (``Presence.update``)."""

    GONE = "gone"  # an agent's alive token vanished
    FOREIGN = "foreign"  # an agent announces another scenario digest
    MONITOR_LOST = "monitor lost"


class Presence:
    """The run's processes as their tokens show them: alive, ready, done, gone, the monitor."""

    def __init__(self, ids: Iterable[int], digest: str) -> None:
        self.ids = frozenset(ids)
        self.digest = digest
        self.alive: set[int] = set()
        self.ready: set[int] = set()
        self.done: set[int] = set()  # done tokens held now
        self.finished: set[int] = set()  # done tokens ever seen: the agent had every final message it needed
        self.monitor = False
        self.monitor_lost = False
        self.gone: set[int] = set()
        self.foreign: dict[int, str] = {}  # id -> another digest announced for it

    def update(self, tok: keys.Token, appeared: bool) -> Change | None:
        """Apply one token change; return what it means for the caller, or None."""
        if tok.kind == keys.TokenKind.MONITOR:
            if tok.digest != self.digest:
                return None
            if appeared:
                self.monitor = True
                return None
            if self.monitor:
                self.monitor, self.monitor_lost = False, True
                return Change.MONITOR_LOST
            return None
        if tok.agent not in self.ids:
            return None
        if tok.kind == keys.TokenKind.ALIVE:
            if tok.digest != self.digest:
                if appeared and self.foreign.get(tok.agent) != tok.digest:
                    self.foreign[tok.agent] = tok.digest
                    return Change.FOREIGN
                return None
            if appeared:
                self.alive.add(tok.agent)
                self.gone.discard(tok.agent)
                return None
            if tok.agent in self.alive:
                self.alive.discard(tok.agent)
                self.gone.add(tok.agent)
                return Change.GONE
            return None
        held = self.ready if tok.kind == keys.TokenKind.READY else self.done
        if appeared:
            held.add(tok.agent)
            if tok.kind == keys.TokenKind.DONE:
                self.finished.add(tok.agent)
        else:
            held.discard(tok.agent)
        return None

    def back(self, j: int) -> None:
        """A liveliness query found j alive after all (a forged or flapping token must not kill it)."""
        self.alive.add(j)
        self.gone.discard(j)
