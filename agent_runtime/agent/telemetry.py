"""What the agent tells the monitor: telemetry rows in batches, and typed events."""
from __future__ import annotations

import logging
import time
from collections import deque
from collections.abc import Callable

import numpy as np

from agent_runtime.contract import protocol
from agent_runtime.contract.protocol import EventKind
from agent_runtime.core.control_law import LocalDynamics


class TelemetryBuffer:
    """Rows of (t, y, z, u, V, gamma(|v|)) waiting to be published as one batch."""

    def __init__(self, dyn: LocalDynamics, writer: protocol.Writer, every: int, n_steps: int, h: float,
                 first: int = 0) -> None:
        self.dyn = dyn
        self.h = h
        self.writer = writer
        self.every = every
        self.n_steps = n_steps
        self.with_v = dyn.controller != "output"
        self._k0 = first  # the step of the first row of the next batch
        self._clear()

    def _clear(self) -> None:
        self.t: list[float] = []
        self.y: list[float] = []
        self.z: list[float] = []
        self.u: list[float] = []
        self.V: list[float] = []
        self.gv: list[float] = []

    def add(self, k: int, s: np.ndarray, v: np.ndarray, final: bool = False) -> bytes | None:
        """Add step k's row; return a packed batch when one is full (or k is this agent's last step)."""
        dyn = self.dyn
        self.t.append(k * self.h)
        self.y.extend(dyn.output(s).tolist())
        self.z.extend(dyn.abstraction(s).tolist())
        self.u.extend(dyn.control(s, v).tolist())
        if self.with_v:
            self.V.append(dyn.simulation_value(s))
            self.gv.append(dyn.gain_of(v))
        if len(self.t) < self.every and k < self.n_steps and not final:
            return None
        self.last = (self._k0, self.t, self.y, self.z, self.u, self.V if self.with_v else None,
                     self.gv if self.with_v else None)
        payload = self.writer.telemetry(*self.last)
        self._k0 += len(self.t)
        self._clear()
        return payload

    def encode(self, fields: tuple) -> bytes:
        """A batch's fields (``last``) again, under the writer's next sequence number (a resend)."""
        return self.writer.telemetry(*fields)


log = logging.getLogger("consensus.agent")

#: wall s of telemetry kept for a resend after a cut: more than the zenoh lease (about 10 s), in which puts are
#: lost without the session knowing
TELEMETRY_KEEP = 30.0


class Backlog:
    """The telemetry batches the monitor may have missed, resent when its route is back (both timings).

    Over a cut longer than the zenoh lease, a batch put while the session still believed in its link is
    lost with the link, and one put after it has no route.  So the batches of the last ``keep`` wall
    seconds are kept while the publisher has a matching subscriber (the monitor); from the moment it has
    none, nothing is pruned; when it has one again, everything kept is resent (``resend_due``), and once
    more at each delay of ``again`` after that: over TLS, zenoh 1.10 routed some puts under other keys
    for seconds after a reconnection (docs/async.md, "A cut, and the grace"), a resend among them.  The
    monitor's ledger takes a resent batch's rows it lacks and counts the rows it holds, identical, as a
    retransmission (``TelemetryLedger.add``).  ``keep`` must outlast the lease (about 10 s).
    """

    def __init__(self, keep: float, again: tuple[float, ...] = (10.0, 20.0)) -> None:
        self.keep = keep
        self.again = tuple(sorted(again))
        self._kept: deque[tuple[float, tuple]] = deque()
        self._lost = False
        self._due: list[float] = []  # when the later resends are due, earliest first
        self.resent = 0  # batches resent
        self.resends = 0  # times the route came back

    def add(self, now: float, fields: tuple) -> None:
        self._kept.append((now, fields))

    def resend_due(self, now: float, matching: bool) -> list[tuple]:
        """After a put: the batches to resend now (the route came back), else [] (pruned to ``keep``)."""
        if not matching:
            self._lost = True
            return []
        if self._lost or (self._due and now >= self._due[0]):
            if self._lost:  # the route is back: now, and at each delay of ``again`` from now
                self._due, self._lost = [now + d for d in self.again], False
                self.resends += 1
            else:
                self._due = [t for t in self._due if t > now]
            self.resent += len(self._kept)
            return [fields for _, fields in self._kept]
        if not self._due:  # pruned only once the last resend is out
            while self._kept and self._kept[0][0] < now - self.keep:
                self._kept.popleft()
        return []


class TelemetryStream:
    """An agent's rows to the monitor: batched (``TelemetryBuffer``), put, kept and resent (``Backlog``).

    A route to the monitor can go and come back without any error reaching the agent: a cut, or
    under the load of a 256-agent start a router link that zenoh closes and reopens. A put while the
    publisher has no matching subscriber goes nowhere. So the publisher's matching status is read after
    every put: its loss is logged, and when it is back everything kept is resent; at the end,
    ``settle`` waits a bounded time for a route that is gone, then resends (the monitor takes the rows
    it lacks and counts the ones it holds as resent, ``TelemetryLedger.add``).
    """

    def __init__(self, tel: TelemetryBuffer, put: Callable[[bytes], None], matched: Callable[[], bool] | None,
                 backlog: Backlog, agent_id: int) -> None:
        """``matched`` None: no monitor runs (``--no-monitor``), so no route is expected and none is waited for."""
        self.tel = tel
        self.put = put
        self.matched = matched or (lambda: True)
        self.backlog = backlog
        self.i = agent_id
        self.lost_at: float | None = None  # when a put last found no route (None: the route is there)
        self.lost_puts = 0  # batches put while the monitor had no route

    @classmethod
    def on_link(cls, link, dyn: LocalDynamics, every: int, n_steps: int, h: float, first: int, *, monitor: bool,
                backlog: Backlog, agent_id: int) -> "TelemetryStream":
        """The stream over an agent's link (``agent.link.Link``: its telemetry writer, put and matching status)."""
        return cls(TelemetryBuffer(dyn, link.tel_writer, every, n_steps, h, first), link.put_telemetry,
                   link.telemetry_matched if monitor else None, backlog, agent_id)

    def row(self, k: int, s: np.ndarray, v: np.ndarray, final: bool = False) -> None:
        payload = self.tel.add(k, s, v, final=final)
        if payload is None:
            return
        self.put(payload)
        now = time.monotonic()
        self.backlog.add(now, self.tel.last)
        self._resend(now, k)

    def _resend(self, now: float, k: int) -> None:
        matching = self.matched()
        if not matching:
            self.lost_puts += 1
            if self.lost_at is None:
                self.lost_at = now
                log.warning("agent %d: no route to the monitor's telemetry subscriber at step %d: keeping the "
                            "rows to resend when it is back", self.i, k)
        elif self.lost_at is not None:
            log.warning("agent %d: the monitor's route is back at step %d after %.1f s: resending the rows kept "
                        "since %g s before it went", self.i, k, now - self.lost_at, self.backlog.keep)
            self.lost_at = None
        for fields in self.backlog.resend_due(now, matching):
            self.put(self.tel.encode(fields))

    def settle(self, timeout: float, k: int) -> None:
        """After the last row: a route gone is waited for up to ``timeout`` s, then what is kept is resent."""
        if self.lost_at is None and self.matched():
            return
        end = time.monotonic() + timeout
        while not self.matched() and time.monotonic() < end:
            time.sleep(0.05)
        self._resend(time.monotonic(), k)
        if self.lost_at is not None:
            log.warning("agent %d: no route to the monitor for %.1f s at the end: %d batch(es) put meanwhile may "
                        "be missing from the recording", self.i, time.monotonic() - self.lost_at, self.lost_puts)


class Events:
    """Typed events to the monitor: a courtesy that never masks the cause of anything."""

    def __init__(self, writer: protocol.Writer, put: Callable[[bytes], None], h: float) -> None:
        self.writer = writer
        self.put = put
        self.h = h

    def send(self, kind: EventKind, step: int, text: str, **fields) -> None:
        try:
            self.put(self.writer.event(kind, step, step * self.h, text, **fields))
        except Exception:  # a closed session, a full queue: the event is lost, the run's own outcome is not
            pass
