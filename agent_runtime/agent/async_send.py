"""The asynchronous agent's sending part: its flow messages and acks on ``z/<i>``, through the injected faults.

The faults are applied here, at the sender, per neighbour: each copy's fate is
``LinkFaults(f, i, j).fate(t, seq, attempt)`` (``core/async_faults.py``), a pure function of the
message, so a run's losses are the same whoever computes them.  A lost copy is never put; a
delayed one is put by the scheduler thread at its time, so copies really overtake each other on
the wire.  Without loss or delay one copy for every neighbour (``BROADCAST``) goes out at once.
Delays are of the run's virtual time: at a realtime factor F they last delay / F wall seconds.
"""
from __future__ import annotations

import heapq
import threading
import time
from collections import Counter
from collections.abc import Callable, Sequence

from agent_runtime.contract.async_wire import BROADCAST, encode_ack, encode_flow
from agent_runtime.contract.protocol import Writer
from agent_runtime.core.async_faults import Fate, FaultSpec, LinkFaults
from agent_runtime.core.async_flows import Ack, FlowMessage


class FaultySender:
    """Encodes on the caller's thread (the writer's sequence is its own), puts now or at a copy's delay."""

    def __init__(self, agent_id: int, neighbours: Sequence[int], faults: FaultSpec, writer: Writer,
                 put: Callable[[bytes], None], speed: float) -> None:
        self.i = agent_id
        self.writer = writer
        self._put = put
        self.speed = speed  # virtual seconds per wall second
        self.links = {j: LinkFaults(faults, agent_id, j) for j in neighbours}
        self.direct = not (faults.loss or faults.delay_ms[1] or faults.cuts)
        self.counts: Counter[str] = Counter()  # the names of async_network.Counters (the sender's half)
        self.per_link: dict[int, Counter[str]] = {j: Counter() for j in neighbours}
        self._attempts: Counter[tuple[int, bool]] = Counter()  # (neighbour, ack?) -> retransmissions / acks so far
        self._heap: list[tuple[float, int, bytes]] = []
        self._order = 0
        self._cv = threading.Condition()
        self._closing = False
        self._thread = threading.Thread(target=self._run, name="delays", daemon=True)
        self._thread.start()

    # --- what the loop sends ---------------------------------------------------------------
    def flow(self, msg: FlowMessage, t: float, receivers: Sequence[int] | None = None) -> None:
        """``msg`` to every neighbour (a step's message) or to ``receivers`` (a flush retransmission)."""
        retransmit = receivers is not None
        targets = list(self.links) if receivers is None else list(receivers)
        self.counts["sent"] += len(targets)
        if retransmit:
            self.counts["retransmitted"] += len(targets)
        if self.direct and not retransmit:
            for j in targets:
                self.per_link[j]["sent"] += 1
            self._put(encode_flow(self.writer, msg, 0, BROADCAST))
            return
        # per link: a step's message counts as sent/lost/delayed, a flush retransmission as resent/resent lost
        for j in targets:
            attempt = 0
            if retransmit:
                self._attempts[(j, False)] += 1
                attempt = self._attempts[(j, False)]
            fate, delay = self.links[j].fate(t, msg.seq, attempt)
            self._send(j, fate, delay, lambda: encode_flow(self.writer, msg, attempt, j), "lost", retransmit)

    def ack(self, ack: Ack, t: float) -> None:
        self._attempts[(ack.to, True)] += 1
        fate, delay = self.links[ack.to].fate(t, ack.seq, self._attempts[(ack.to, True)], ack=True)
        self.counts["acks_sent"] += 1
        self._send(ack.to, fate, delay, lambda: encode_ack(self.writer, ack), "acks_lost")

    def _send(self, j: int, fate: Fate, delay: float, encode: Callable[[], bytes], lost: str,
              retransmit: bool = False) -> None:
        link, prefix = self.per_link[j], "resent " if retransmit else ""
        if lost == "lost":
            link[prefix + "sent"] += 1
        if fate is not Fate.SENT:
            self.counts[lost if fate is Fate.LOST else "cut"] += 1
            link[prefix + (lost if fate is Fate.LOST else "cut")] += 1
            return
        payload = encode()
        if delay <= 0:
            self._put(payload)
            return
        if lost == "lost":
            self.counts["delayed"] += 1
            link[prefix + "delayed"] += 1
        with self._cv:
            self._order += 1
            heapq.heappush(self._heap, (time.monotonic() + delay / self.speed, self._order, payload))
            self._cv.notify()

    # --- the delays ------------------------------------------------------------------------
    def _run(self) -> None:
        while True:
            with self._cv:
                while not self._closing and (not self._heap or self._heap[0][0] > time.monotonic()):
                    self._cv.wait(None if not self._heap else max(self._heap[0][0] - time.monotonic(), 0.0))
                if self._closing:
                    return
                _, _, payload = heapq.heappop(self._heap)
            try:
                self._put(payload)
            except Exception:  # a closing session: what was still delayed is lost, as on a link going down
                return

    def pending(self) -> int:
        with self._cv:
            return len(self._heap)

    def drain(self, timeout: float) -> int:
        """Wait until every delayed copy is out (at most ``timeout`` s); then stop; return how many were left."""
        deadline = time.monotonic() + timeout
        while self.pending() and time.monotonic() < deadline:
            time.sleep(0.005)  # short: the last delayed copies are due within the largest delay
        left = self.pending()
        with self._cv:
            self._closing = True
            self._cv.notify()
        return left
