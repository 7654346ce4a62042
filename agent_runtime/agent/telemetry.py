"""What the agent tells the monitor: telemetry rows in batches, and typed events."""
from __future__ import annotations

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
        payload = self.writer.telemetry(self._k0, self.t, self.y, self.z, self.u, self.V if self.with_v else None,
                                        self.gv if self.with_v else None)
        self._k0 += len(self.t)
        self._clear()
        return payload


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
