"""Injected faults of the asynchronous mode, seeded and reproducible: loss, delay, clock drift, link cuts.

Pure.  The randomness comes from ``fault_seed`` alone (the scenario's own ``seed`` draws x0), in
streams that do not depend on each other: one per directed link for the messages of the run (the
k-th message on a link always gets the k-th draw, so the naive baseline and the flow mode see the
same fate for the same message), one per link for the flush (retransmissions and acknowledgements,
which only the flow mode sends), one per agent for its clock.  The in-process simulator draws from
them; an agent process can draw from the same ones for its own outgoing messages.
"""
from __future__ import annotations

import enum
import math
from collections.abc import Iterable
from dataclasses import dataclass

import numpy as np

from agent_runtime.core.errors import ConsensusError, raise_if

_RUN, _CLOCK, _FLUSH = 1, 2, 3  # the stream families (part of each stream's seed)
_BLOCK = 512  # draws fetched at once per stream


class Fate(enum.Enum):
    """What happens to one message put on a link."""

    SENT = "sent"  # delivered after its delay
    LOST = "lost"  # dropped by the injected loss
    CUT = "cut"  # dropped because the link is cut


@dataclass(frozen=True)
class LinkCut:
    """The link between ``a`` and ``b`` is down, both ways, from ``start`` to ``end`` (seconds of real time)."""

    a: int
    b: int
    start: float
    end: float

    def cuts(self, sender: int, receiver: int, t: float) -> bool:
        return {sender, receiver} == {self.a, self.b} and self.start <= t < self.end


@dataclass(frozen=True)
class FaultSpec:
    """What goes wrong, and how: off unless asked for."""

    loss: float = 0.0  # each message dropped with this probability
    delay_ms: tuple[float, float] = (0.0, 0.0)  # each delivered message delayed uniformly in [lo, hi] ms
    clock_drift: float = 0.0  # each agent's clock rate is 1 + u, u uniform in [-D, D]
    fault_seed: int = 0
    cuts: tuple[LinkCut, ...] = ()
    flush_timeout: float = 5.0  # seconds (of the agent's clock) the flush may take after t_final

    @property
    def any(self) -> bool:
        return bool(self.loss or self.delay_ms[1] or self.clock_drift or self.cuts)

    def describe(self) -> str:
        lo, hi = self.delay_ms
        parts = [f"loss {self.loss:g}", f"delay {lo:g}-{hi:g} ms", f"clock drift +-{self.clock_drift:g}",
                 f"fault seed {self.fault_seed}"]
        parts += [f"link {c.a}-{c.b} cut from {c.start:g} s to {c.end:g} s" for c in self.cuts]
        return ", ".join(parts)


def fault_problems(f: FaultSpec, ids: Iterable[int] | None = None) -> list[str]:
    """Every problem with ``f`` (empty: none), each naming the option, what was expected and what was found."""
    out = []
    if not (isinstance(f.loss, (int, float)) and 0.0 <= f.loss < 1.0):
        out.append(f"loss: expected a probability in [0, 1) (1 would lose every message), found {f.loss!r}")
    lo, hi = f.delay_ms
    if not (math.isfinite(lo) and math.isfinite(hi) and 0.0 <= lo <= hi <= 1e6):
        out.append(f"delay-ms: expected 0 <= LO <= HI <= 1e6 milliseconds, found {lo!r}:{hi!r}")
    if not (isinstance(f.clock_drift, (int, float)) and 0.0 <= f.clock_drift <= 0.5):
        out.append(f"clock-drift: expected a fraction in [0, 0.5], found {f.clock_drift!r}")
    if isinstance(f.fault_seed, bool) or not isinstance(f.fault_seed, int) or not 0 <= f.fault_seed < 2**63:
        out.append(f"fault-seed: expected an integer in [0, 2**63), found {f.fault_seed!r}")
    if not (math.isfinite(f.flush_timeout) and f.flush_timeout > 0):
        out.append(f"flush timeout: expected a finite number of seconds > 0, found {f.flush_timeout!r}")
    known = None if ids is None else set(ids)
    for c in f.cuts:
        if not (math.isfinite(c.start) and math.isfinite(c.end) and 0 <= c.start < c.end):
            out.append(f"cut {c.a}-{c.b}: expected 0 <= start < end, found {c.start!r} to {c.end!r}")
        if known is not None and not {c.a, c.b} <= known:
            out.append(f"cut {c.a}-{c.b}: names agent(s) {sorted({c.a, c.b} - known)} not in the scenario")
    return out


def check_faults(f: FaultSpec, ids: Iterable[int] | None = None) -> FaultSpec:
    """``f`` itself, or one error listing every problem."""
    problems = fault_problems(f, ids)
    raise_if(problems, ConsensusError, header=f"{len(problems)} problem(s) in the injected faults")
    return f


def parse_delay_ms(text: str) -> tuple[float, float]:
    """``"LO:HI"`` (or one number for a fixed delay) in milliseconds, checked."""
    parts = str(text).split(":")
    try:
        lo, hi = (float(parts[0]), float(parts[-1])) if len(parts) in (1, 2) else (math.nan, math.nan)
    except ValueError:
        lo = hi = math.nan
    if not (math.isfinite(lo) and math.isfinite(hi) and 0.0 <= lo <= hi <= 1e6):
        raise ConsensusError(f"--delay-ms: expected LO:HI with 0 <= LO <= HI <= 1e6 milliseconds, found {text!r}")
    return lo, hi


def clock_rate(f: FaultSpec, agent: int) -> float:
    """Agent ``agent``'s clock runs at this rate of real time (1 +- at most the drift)."""
    if not f.clock_drift:
        return 1.0
    return 1.0 + float(np.random.default_rng([f.fault_seed, _CLOCK, agent]).uniform(-f.clock_drift, f.clock_drift))


class LinkFaults:
    """The fate of each message on one directed link, drawn in order from its own stream."""

    def __init__(self, f: FaultSpec, sender: int, receiver: int, *, flush: bool = False) -> None:
        self.loss = f.loss
        self.lo, self.hi = f.delay_ms[0] / 1000.0, f.delay_ms[1] / 1000.0
        self.cuts = tuple(c for c in f.cuts if {sender, receiver} == {c.a, c.b})
        self.sender, self.receiver = sender, receiver
        self._rng = np.random.default_rng([f.fault_seed, _FLUSH if flush else _RUN, sender, receiver])
        self._draws: list[tuple[float, float]] = []

    def fate(self, t: float) -> tuple[Fate, float]:
        """For a message sent at real time t: its fate and its delay in seconds (0 unless sent)."""
        if not self._draws:
            self._draws = [tuple(r) for r in self._rng.random((_BLOCK, 2)).tolist()][::-1]
        u_loss, u_delay = self._draws.pop()  # always both draws: the streams stay aligned whatever happens
        if self.cuts and any(c.cuts(self.sender, self.receiver, t) for c in self.cuts):
            return Fate.CUT, 0.0
        if u_loss < self.loss:
            return Fate.LOST, 0.0
        return Fate.SENT, self.lo + (self.hi - self.lo) * u_delay
