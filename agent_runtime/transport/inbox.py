"""The one queue a process's main thread waits on, which no traffic can fill.

Zenoh callbacks run on Zenoh's own threads and never block: they put what
the main thread must react to into the inbox, and the main thread always
waits on it with a deadline.  A Zenoh delivery thread is therefore never
stalled by a slow consumer (which would back-pressure the router and every
link behind it).

* The monitor's callbacks decode and check telemetry and events *there* and
  put only well-formed messages of this run (``put_message``: at most
  ``FLOOD_LIMIT`` pending per sender, beyond that dropped and counted as a
  flood); junk is counted and dropped at once (``reject``).
* An agent's stage messages do not come through here: each in-neighbour's
  key has a ring channel of its own (``agent/link.py``), read and checked by
  the stepping thread (``agent/receive.py``).  Its inbox carries token
  changes, stop requests and leave requests, which wake the stepping thread.
* Both put liveliness token changes here, read by their ``Presence``.
"""
from __future__ import annotations

import enum
import queue
import threading
from collections import Counter
from typing import Any

from agent_runtime.contract.protocol import Reject
from agent_runtime.core.errors import WireError

FLOOD_LIMIT = 4096  # valid-looking messages pending from one sender before further ones are dropped

Empty = queue.Empty


class InboxKind(enum.Enum):
    """What an inbox item is: the first element of every item, the rest its payload."""

    MESSAGE = "message"  # (sender, checked message): put_message
    REJECTED = "rejected"  # (sender, WireError): the first refusal of a reason, to be reported once
    TOKEN = "token"  # a liveliness token changed: (keys.Token, appeared)
    STOP = "stop"  # (AgentFault,): stop the stepping thread with this fault
    LEAVE = "leave"  # (): leave the run at an announced step (open membership)


class Inbox:
    """A multi-producer, single-consumer queue with per-sender bounds and rejection counters."""

    def __init__(self, flood_limit: int = FLOOD_LIMIT) -> None:
        self._q: queue.SimpleQueue = queue.SimpleQueue()
        self._lock = threading.Lock()
        self.flood_limit = flood_limit
        self.pending: Counter[int] = Counter()
        self.rejected: Counter[tuple[int, Reject]] = Counter()  # (sender's key, reason) -> count
        self.first_rejection: dict[Reject, str] = {}

    def put_message(self, sender: int, msg: Any) -> None:
        """A checked message from ``sender``'s key; dropped (and counted) beyond the flood limit."""
        with self._lock:
            if self.pending[sender] >= self.flood_limit:
                self.rejected[(sender, Reject.FLOOD)] += 1
                return
            self.pending[sender] += 1
        self._q.put((InboxKind.MESSAGE, sender, msg))

    def reject(self, sender: int, err: WireError) -> None:
        """Count a refused message; the first of each reason is also queued, to be reported once."""
        with self._lock:
            self.rejected[(sender, err.reason)] += 1
            new = err.reason not in self.first_rejection
            if new:
                self.first_rejection[err.reason] = str(err)
        if new:
            self._q.put((InboxKind.REJECTED, sender, err))

    def put(self, kind: InboxKind, *payload: Any) -> None:
        self._q.put((kind, *payload))

    def get(self, timeout: float) -> tuple:
        """The next item; raises ``Empty`` after ``timeout`` seconds."""
        item = self._q.get(timeout=max(timeout, 0.0))
        if item[0] is InboxKind.MESSAGE:
            with self._lock:
                self.pending[item[1]] -= 1
        return item

    def empty(self) -> bool:
        """Nothing waiting (a snapshot: a producer may put right after)."""
        return self._q.empty()

    def rejected_by_reason(self) -> dict[str, int]:
        with self._lock:
            out: Counter[str] = Counter()
            for (_, reason), n in self.rejected.items():
                out[str(reason)] += n
            return dict(out)
