"""Injected faults of the asynchronous mode, seeded and reproducible: loss, delay, clock drift, link cuts.

Pure.  The randomness comes from ``fault_seed`` alone (the scenario's own ``seed`` draws x0).  The
fate of a message is a function of what it is: (fault seed, directed link, sequence, attempt), hashed
with SplitMix64 into two uniforms (``message_uniforms``), with no state to keep in step.  So the
naive baseline and the flow mode see the same fate for the same message, the in-process simulator
and an agent process compute the same fates, and a receiver can compute the fate of a message it
got as well as its sender can.  The flush's retransmissions (attempt 1, 2, ...) and acknowledgements
draw from families of their own; each agent's clock rate from its own generator.
"""
from __future__ import annotations

import enum
import math
from collections.abc import Iterable
from dataclasses import dataclass

import numpy as np

from agent_runtime.core.errors import ConsensusError, raise_if

_RUN, _CLOCK, _FLUSH, _ACK = 1, 2, 3, 4  # the families of draws (part of every key)
_MASK = (1 << 64) - 1
_BLOCK = 1024


def _mix(x: int) -> int:
    """SplitMix64's finalizer: a bijection of 64-bit integers that scrambles every bit."""
    x = (x + 0x9E3779B97F4A7C15) & _MASK
    x = ((x ^ (x >> 30)) * 0xBF58476D1CE4E5B9) & _MASK
    x = ((x ^ (x >> 27)) * 0x94D049BB133111EB) & _MASK
    return x ^ (x >> 31)


def _key(*parts: int) -> int:
    h = 0
    for part in parts:
        h = _mix(h ^ (part & _MASK))
    return h


def _uniforms(link_key: int, seq: int, attempt: int) -> tuple[float, float]:
    h = _mix(_mix(link_key ^ (seq & _MASK)) ^ attempt)
    return (_mix(h) >> 11) * 2.0 ** -53, (_mix(h ^ 1) >> 11) * 2.0 ** -53


def _mix_array(x: np.ndarray) -> np.ndarray:
    """``_mix`` on an array of uint64 (numpy's uint64 arithmetic wraps modulo 2**64, as the mask does)."""
    with np.errstate(over="ignore"):
        x = x + np.uint64(0x9E3779B97F4A7C15)
        x = (x ^ (x >> np.uint64(30))) * np.uint64(0xBF58476D1CE4E5B9)
        x = (x ^ (x >> np.uint64(27))) * np.uint64(0x94D049BB133111EB)
    return x ^ (x >> np.uint64(31))


def _uniforms_block(link_key: int, first: int, n: int) -> tuple[list[float], list[float]]:
    """``_uniforms(link_key, seq, 0)`` for seq = first .. first + n - 1, computed at once (the same bits)."""
    seqs = np.arange(first, first + n, dtype=np.uint64)
    h = _mix_array(_mix_array(np.uint64(link_key) ^ seqs) ^ np.uint64(0))
    scale = 2.0 ** -53
    return ((_mix_array(h) >> np.uint64(11)).astype(np.float64) * scale).tolist(), \
        ((_mix_array(h ^ np.uint64(1)) >> np.uint64(11)).astype(np.float64) * scale).tolist()


def message_uniforms(fault_seed: int, sender: int, receiver: int, seq: int, attempt: int = 0, *,
                     ack: bool = False) -> tuple[float, float]:
    """Two uniforms in [0, 1) for one message (the first decides its loss, the second its delay).

    ``attempt`` 0 is the message as first sent, 1, 2, ... its retransmissions in the flush; ``ack``:
    the acknowledgement ``sender`` sends for ``receiver``'s message ``seq``.
    """
    family = _ACK if ack else _FLUSH if attempt else _RUN
    return _uniforms(_key(fault_seed, family, sender, receiver), seq, attempt)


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
    """The fate of each message on one directed link: a function of the message, not of what came before."""

    def __init__(self, f: FaultSpec, sender: int, receiver: int) -> None:
        self.loss = f.loss
        self.lo, self.hi = f.delay_ms[0] / 1000.0, f.delay_ms[1] / 1000.0
        self.cuts = tuple(c for c in f.cuts if {sender, receiver} == {c.a, c.b})
        self.sender, self.receiver = sender, receiver
        self._keys = {family: _key(f.fault_seed, family, sender, receiver) for family in (_RUN, _FLUSH, _ACK)}
        self._blocks: dict[int, tuple[list[float], list[float]]] = {}  # first sendings, by blocks of sequences

    def fate(self, t: float, seq: int, attempt: int = 0, *, ack: bool = False) -> tuple[Fate, float]:
        """For message ``seq`` sent at real time t (``attempt`` > 0: a retransmission in the flush; ``ack``:
        the acknowledgement of the receiver's message ``seq``): its fate and its delay in seconds (0 unless sent)."""
        if attempt or ack:
            u_loss, u_delay = _uniforms(self._keys[_ACK if ack else _FLUSH], seq, attempt)
        else:  # the bulk of the messages: their draws computed a block at a time
            b, at = divmod(seq, _BLOCK)
            block = self._blocks.get(b)
            if block is None:
                block = self._blocks[b] = _uniforms_block(self._keys[_RUN], b * _BLOCK, _BLOCK)
            u_loss, u_delay = block[0][at], block[1][at]
        if self.cuts and any(c.cuts(self.sender, self.receiver, t) for c in self.cuts):
            return Fate.CUT, 0.0
        if u_loss < self.loss:
            return Fate.LOST, 0.0
        return Fate.SENT, self.lo + (self.hi - self.lo) * u_delay
