"""What the agent tells the monitor: telemetry rows in batches, and typed events."""
from __future__ import annotations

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


class Backlog:
    """Timing async: the telemetry batches the monitor may have missed, resent when its route is back.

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
