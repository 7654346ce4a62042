"""The asynchronous network in one process: every agent on its own clock, seeded faults, the flush.

Pure (no I/O, no threads): a discrete-event simulation in real time.  Agent i's clock runs at rate
r_i (``async_faults.clock_rate``), so its step k happens at real time ``start_i + k h_i / r_i``: it
takes in the newest values it holds, takes one RK4 step of its own h_i (``AsyncAgent.step``) and
publishes one message to each neighbour.  Each copy is lost with probability ``loss``, cut while its
link is cut, or delivered after a delay drawn uniformly in [lo, hi] (so copies overtake each
other).  At its own t_final an agent stops and flushes: it takes in what arrives, retransmits its
final message every h_i of its clock to every neighbour that has not acknowledged it, and is done
when it holds every neighbour's final and every neighbour holds its own (or after
``flush_timeout``; what was not flushed is reported with its size).  The naive baseline
(``naive=True``) runs on the same seeds: the same messages meet the same fates.

What comes out is what a verification needs without trusting this code: each agent's trajectory at
its own times, every message it published, its record of used inputs (``async_replay`` rebuilds the
trajectories from these records alone, bit for bit), the target from the initial outputs alone, the
largest |y_i(T) - target|, the drift of sum w_i z_i after the flush and the counters.
"""
from __future__ import annotations

import heapq
import math
from collections.abc import Mapping
from dataclasses import dataclass, field

import numpy as np

from agent_runtime.core import invariant
from agent_runtime.core.async_faults import Fate, FaultSpec, LinkFaults, check_faults, clock_rate
from agent_runtime.core.async_flows import (Ack, AsyncAgent, AsyncRecord, AsyncSetup, ConflictError, FlowMessage,
                                            Receipt, Value)
from agent_runtime.core.control_law import LocalDynamics
from agent_runtime.core.errors import ConsensusError, ScenarioError, raise_if
from agent_runtime.core.scenario import ScenarioSpec

# event kinds, in the order they are handled at one instant: a departure first, every agent's initial
# message out before anything is delivered, and what arrives at an instant held before a step there
_LEAVE, _START, _DELIVER, _ACK, _DROP, _STEP, _TICK = range(7)


@dataclass(frozen=True)
class Counters:
    """Message counts of one run (copies: one per neighbour and message)."""

    sent: int = 0  # copies put on a link, retransmissions included
    lost: int = 0  # dropped by the injected loss
    cut: int = 0  # dropped because their link was cut
    delayed: int = 0  # delivered after a positive delay
    superseded: int = 0  # delivered after a newer one of the same sender: ignored
    duplicates: int = 0  # delivered again (a retransmission of a value held already)
    retransmitted: int = 0  # copies of final messages sent again in the flush
    acks_sent: int = 0
    acks_lost: int = 0  # lost or cut


@dataclass(frozen=True)
class AgentRun:
    """One agent's run: its trajectory at its own times and everything it published and used."""

    id: int
    h: float
    rate: float  # its clock's rate of real time
    start: float  # real time of its local time 0
    published_at: np.ndarray  # (k + 1,): real time state k was computed and published (k = 0..steps taken)
    states: np.ndarray  # (k + 1, size): s_i after k steps, at its local time k h
    published: tuple[FlowMessage, ...]  # its message of every sequence 0..k
    record: AsyncRecord
    settle_times: tuple[float, ...]  # real times of its settles (the record's settles, in order)
    settle_z: tuple[Value, ...]  # z_i after each settle
    final_z: Value  # z_i at the end (after the flush)
    flushed: bool
    unflushed: Mapping[int, float]  # neighbour -> size of our flow it did not acknowledge
    departed: float | None = None  # real time it left (no flush), if it did
    first: int = 0  # a scheduled joiner: the step of its clock it entered at (its first state's)

    @property
    def steps(self) -> int:
        return len(self.published_at) - 1

    @property
    def t_local(self) -> np.ndarray:
        """The local time of each state: k h."""
        return (self.first + np.arange(self.steps + 1)) * self.h

    def step_time(self, k: int) -> float:
        """Real time of step k (which takes state k to k + 1 and publishes it at that instant)."""
        return float(self.published_at[k + 1])


@dataclass(frozen=True)
class AsyncResult:
    """The outcome of ``simulate_async``: per agent its run; the figures computed from them here."""

    name: str
    naive: bool
    faults: FaultSpec
    ids: tuple[int, ...]
    weights: np.ndarray  # w_i (all ones without weights)
    runs: Mapping[int, AgentRun]
    target: np.ndarray  # sum w_i y_i(0) / sum w_i, from the initial outputs alone
    y_final: np.ndarray  # (N, m): y_i at each agent's last step (NaN for a departed agent)
    z_final: np.ndarray  # (N, m): z_i after the flush
    largest_error: float  # max_i |y_i(T) - target| over the agents that finished
    drift: float  # |sum w_i z_i(end) - sum w_i z_i(0)| / sum w_i |z_i(0)| over the finishers (fsum)
    in_flight: float  # mass sent and not taken in at the end: sum over links |P_ij - Phat_ij| (exactly 0 if flushed)
    counters: Counters
    max_age: float  # the oldest value any step used (real seconds since it was published)
    t_end: float  # real time of the last event
    flush_complete: bool
    component_targets: Mapping[int, np.ndarray] = field(default_factory=dict)  # finisher -> its target


def async_setups(spec: ScenarioSpec, dynamics: Mapping[int, LocalDynamics], *, naive: bool = False,
                 t_final: float | None = None) -> dict[int, AsyncSetup]:
    """Every agent of ``spec`` as the asynchronous mode steps it (own h, own step count, its neighbours)."""
    if len(spec.schedule.used_modes) != 1:
        raise ScenarioError(f"{spec.source}: the asynchronous mode needs one fixed graph (docs/async.md)")
    g = spec.schedule.modes[spec.schedule.used_modes[0]]
    horizon = spec.t_final if t_final is None else t_final
    out = {}
    for i in spec.ids:
        h = spec.h_of(i)
        n = round(horizon / h)
        if abs(horizon / h - n) > 1e-9 * max(1.0, horizon / h):
            raise ScenarioError(f"{spec.source}: agent {i}: t_final = {horizon:g} is not a whole number of its "
                                f"steps h = {h:g}")
        join_at = spec.agent(i).join_at
        out[i] = AsyncSetup(id=i, dynamics=dynamics[i], weight=spec.weight(i), h=h, n_steps=n,
                            neighbours=tuple(g.in_neighbours(i)), naive=naive,
                            first=0 if join_at is None else min(n, round(join_at / h)))
    return out


def initial_states(spec: ScenarioSpec, dynamics: Mapping[int, LocalDynamics]) -> dict[int, np.ndarray]:
    """(x_i(0), xi_i(0), z_i(0) = y_i(0)) of every agent."""
    return {i: dynamics[i].initial_state(spec.agent(i).x0, spec.agent(i).xi0) for i in spec.ids}


class _Sim:
    """The event loop; one instance per run."""

    def __init__(self, setups: Mapping[int, AsyncSetup], s0: Mapping[int, np.ndarray], faults: FaultSpec,
                 starts: Mapping[int, float], departures: Mapping[int, float], detect: float,
                 leaves: Mapping[int, int] | None = None) -> None:
        self.setups = setups
        self.faults = faults
        self.agents = {i: AsyncAgent(setups[i], s0[i]) for i in setups}
        self.rate = {i: clock_rate(faults, i) for i in setups}
        self.start = {i: float(starts.get(i, 0.0)) for i in setups}
        self.departures = dict(departures)
        self.leaves = dict(leaves or {})  # a scheduled leave: the agent's last step (it leaves once it published it)
        self.detect = detect
        self.links = {i: [(j, LinkFaults(faults, i, j)) for j, _ in setups[i].neighbours] for i in setups}
        self.link = {(i, j): link for i, links in self.links.items() for j, link in links}
        self.attempts: dict[tuple, int] = {}  # flush retransmissions (and acknowledgements) so far, per link
        self.heap: list = []
        self.order = 0
        self.counts = {name: 0 for name in Counters.__dataclass_fields__}
        self.published_at = {i: [] for i in setups}
        self.states = {i: [] for i in setups}
        self.settle_times = {i: [] for i in setups}
        self.settle_z = {i: [] for i in setups}
        self.departed: dict[int, float] = {}
        self.t = 0.0

    def push(self, t: float, kind: int, payload) -> None:
        self.order += 1
        heapq.heappush(self.heap, (t, kind, self.order, payload))

    def local_to_real(self, i: int, local: float) -> float:
        return self.start[i] + local / self.rate[i]

    def send(self, msg: FlowMessage, receivers=None) -> None:
        """One copy of ``msg`` to each neighbour (a run's message) or to ``receivers`` (a flush retransmission)."""
        if receivers is None:
            links = [(j, link, 0) for j, link in self.links[msg.sender]]
        else:
            links = []
            for j in receivers:
                n = self.attempts[(msg.sender, j)] = self.attempts.get((msg.sender, j), 0) + 1
                links.append((j, self.link[(msg.sender, j)], n))
            self.counts["retransmitted"] += len(links)
        counts, t, heap, seq = self.counts, self.t, self.heap, msg.seq
        counts["sent"] += len(links)
        for j, link, attempt in links:
            fate, delay = link.fate(t, seq, attempt)
            if fate is Fate.SENT:
                if delay > 0:
                    counts["delayed"] += 1
                self.order += 1
                heapq.heappush(heap, (t + delay, _DELIVER, self.order, (msg, j)))
            else:
                counts["lost" if fate is Fate.LOST else "cut"] += 1

    def send_ack(self, ack: Ack) -> None:
        key = (ack.sender, ack.to, "ack")
        n = self.attempts[key] = self.attempts.get(key, 0) + 1
        fate, delay = self.link[(ack.sender, ack.to)].fate(self.t, ack.seq, n, ack=True)
        self.counts["acks_sent"] += 1
        if fate is Fate.SENT:
            self.push(self.t + delay, _ACK, ack)
        else:
            self.counts["acks_lost"] += 1

    def neighbours(self, i: int) -> list[int]:
        return [j for j, _ in self.setups[i].neighbours]

    def run(self) -> None:
        for i, setup in self.setups.items():  # a scheduled joiner enters at its own time first h
            self.push(self.local_to_real(i, setup.first * setup.h), _START, i)
        for i, t in self.departures.items():
            self.push(t, _LEAVE, i)
            for j in self.neighbours(i):
                self.push(t + self.detect, _DROP, (j, i))
        while self.heap:
            self.t, kind, _, payload = heapq.heappop(self.heap)
            if kind == _LEAVE:
                self.departed[payload] = self.t
            elif kind == _START:
                self._record_state(payload)
                self.send(self.agents[payload].message)
                self.push(self.t, _STEP, payload)
            elif kind == _DELIVER:
                self._deliver(*payload)
            elif kind == _ACK:
                if payload.to not in self.departed:
                    self.agents[payload.to].receive_ack(payload)
            elif kind == _DROP:
                j, gone = payload
                if j not in self.departed:
                    self.agents[j].drop(gone)
                    if self.agents[j].stopped:  # its z changed after its last step: a settle records it
                        self._settle(j)
            elif kind == _STEP:
                self._step(payload)
            else:
                self._tick(payload)

    def _gone(self, i: int) -> bool:
        return i in self.departed

    def _record_state(self, i: int) -> None:
        self.published_at[i].append(self.t)
        self.states[i].append(self.agents[i].s.copy())

    def _settle(self, i: int) -> None:
        self.agents[i].settle()
        self.settle_times[i].append(self.t)
        self.settle_z[i].append(self.agents[i].z)

    def _deliver(self, msg: FlowMessage, j: int) -> None:
        if j in self.departed:
            return
        agent = self.agents[j]
        receipt = agent.receive(msg)
        if receipt is Receipt.CONFLICT:
            raise ConflictError(msg.sender, msg.seq, agent.conflict_text(msg))
        if receipt is Receipt.SUPERSEDED:
            self.counts["superseded"] += 1
        elif receipt is Receipt.DUPLICATE:
            self.counts["duplicates"] += 1
        if msg.final and not agent.setup.naive and receipt in (Receipt.NEW, Receipt.DUPLICATE):
            self.send_ack(agent.ack_of(msg))

    def _step(self, i: int) -> None:
        if self._gone(i):
            return
        agent = self.agents[i]
        msg = agent.step()
        self._record_state(i)
        self.send(msg)
        if agent.k == self.leaves.get(i):  # it leaves as scheduled: its neighbours hear its word, no flush
            self.departed[i] = self.t
            for j in self.neighbours(i):
                self.push(self.t + self.detect, _DROP, (j, i))
        elif not agent.stopped:
            self.push(self.local_to_real(i, agent.k * agent.setup.h), _STEP, i)
        elif not agent.setup.naive:
            self.push(self.local_to_real(i, agent.k * agent.setup.h), _TICK, i)

    def _tick(self, i: int) -> None:
        """The flush at agent i's clock: take in, retransmit to whoever has not acknowledged, until done."""
        if self._gone(i):
            return
        agent = self.agents[i]
        if agent.has_news():
            self._settle(i)
        if agent.flushed():
            return
        local = (self.t - self.start[i]) * self.rate[i]
        if local - agent.setup.n_steps * agent.setup.h >= self.faults.flush_timeout - 1e-12:
            return  # given up: what it could not flush is reported (AgentRun.unflushed)
        waiting = [j for j in self.neighbours(i) if agent.acked.get(j, -1) < agent.k and j not in agent.gone]
        self.send(agent.message, waiting)
        self.push(self.local_to_real(i, local + agent.setup.h), _TICK, i)


def simulate_async(spec: ScenarioSpec, dynamics: Mapping[int, LocalDynamics], faults: FaultSpec = FaultSpec(), *,
                   naive: bool = False, t_final: float | None = None, starts: Mapping[int, float] | None = None,
                   departures: Mapping[int, float] | None = None, detect: float = 0.5) -> AsyncResult:
    """Run ``spec`` asynchronously in this process under ``faults``; ``naive`` for the baseline without flows.

    ``starts`` (agent -> real time of its local time 0, default 0) staggers the starts;
    ``departures`` (agent -> real time) makes agents leave without a flush, their neighbours dropping
    their edges ``detect`` seconds later (docs/async.md, membership).  The scenario's own ``join_at``
    and ``leave_at`` are read on each agent's clock: a joiner enters at its step ``join_at / h_i``
    (z = y there, its plant from x0), a leaver leaves once it has published its step ``leave_at / h_i``.
    """
    check_faults(faults, spec.ids)
    problems = [f"{what} of agent {i}: expected a finite time >= 0 s of an agent of the scenario, found {t!r}"
                for what, times in (("start", starts or {}), ("departure", departures or {}))
                for i, t in times.items() if i not in spec.ids or not (math.isfinite(t) and t >= 0)]
    if not (math.isfinite(detect) and detect >= 0):
        problems.append(f"detect: expected a finite delay >= 0 s, found {detect!r}")
    raise_if(problems, ConsensusError, header=f"{len(problems)} problem(s) in the simulation's options")
    setups = async_setups(spec, dynamics, naive=naive, t_final=t_final)
    s0 = initial_states(spec, dynamics)
    leave_steps = {i: round(at / setups[i].h) for i in spec.ids if (at := spec.agent(i).leave_at) is not None}
    leaves = {i: k for i, k in leave_steps.items() if k < setups[i].n_steps}  # a leave at the end is no leave
    sim = _Sim(setups, s0, faults, starts or {}, departures or {}, detect, leaves)
    sim.run()
    runs = {}
    for i in spec.ids:
        a = sim.agents[i]
        runs[i] = AgentRun(id=i, h=a.setup.h, rate=sim.rate[i], start=sim.start[i],
                           published_at=np.array(sim.published_at[i]),
                           states=np.array(sim.states[i]), published=tuple(a.published), record=a.record,
                           settle_times=tuple(sim.settle_times[i]), settle_z=tuple(sim.settle_z[i]), final_z=a.z,
                           flushed=a.flushed(), unflushed=a.unflushed() if not naive else {},
                           departed=sim.departed.get(i), first=a.setup.first)
    return _result(spec, naive, faults, runs, sim)


def components(spec: ScenarioSpec, members: list[int]) -> list[list[int]]:
    """The connected components of the scenario's graph among ``members`` (each sorted, by smallest id)."""
    g = spec.schedule.modes[spec.schedule.used_modes[0]]
    left, out = set(members), []
    while left:
        todo, comp = [min(left)], set()
        while todo:
            i = todo.pop()
            if i in comp:
                continue
            comp.add(i)
            todo += [j for j, _ in g.in_neighbours(i) if j in left and j not in comp]
        left -= comp
        out.append(sorted(comp))
    return out


def _result(spec: ScenarioSpec, naive: bool, faults: FaultSpec, runs: Mapping[int, AgentRun], sim: _Sim) -> AsyncResult:
    ids = spec.ids
    w = np.array([spec.weight(i) for i in ids])
    y0 = spec.initial_outputs()
    finishers = [i for i in ids if runs[i].departed is None]
    targets: dict[int, np.ndarray] = {}
    for comp in components(spec, finishers):
        idx = [ids.index(i) for i in comp]
        value = invariant.target(w[idx], y0[idx])
        targets.update({i: value for i in comp})
    m = y0.shape[1]
    y_final = np.full((len(ids), m), np.nan)
    z_final = np.full((len(ids), m), np.nan)
    for n, i in enumerate(ids):
        d = sim.agents[i].setup.dynamics
        if runs[i].departed is None:
            y_final[n] = d.output(runs[i].states[-1])
        z_final[n] = runs[i].final_z
    fin = [ids.index(i) for i in finishers]
    largest = max((float(np.abs(y_final[ids.index(i)] - targets[i]).max()) for i in finishers), default=math.nan)
    drift = 0.0
    for c in range(m):
        start = math.fsum(w[n] * y0[n, c] for n in fin)
        end = math.fsum(w[n] * z_final[n, c] for n in fin)
        scale = math.fsum(abs(w[n] * y0[n, c]) for n in fin) or 1.0
        drift = max(drift, abs(end - start) / scale)
    in_flight = 0.0 if naive else _in_flight(sim, finishers)
    ages = [_max_age(runs, i) for i in ids]
    return AsyncResult(
        name=spec.name, naive=naive, faults=faults, ids=ids, weights=w, runs=runs,
        target=spec.target(), y_final=y_final, z_final=z_final, largest_error=largest, drift=drift,
        in_flight=in_flight, counters=Counters(**sim.counts), max_age=max(ages, default=0.0), t_end=sim.t,
        flush_complete=all(runs[i].flushed for i in finishers) and not naive, component_targets=targets)


def _in_flight(sim: _Sim, members: list[int]) -> float:
    """sum over links between members of |P_ij(i's last) - Phat_ij(what j holds)|, largest channel."""
    total = 0.0
    for i in members:
        a = sim.agents[i]
        for j, (inc, p) in a.flows.items():
            if j not in members:
                continue
            held = sim.agents[j].held.get(i)
            seen = held.flow_to(j, inc, a.m) if held is not None else (0.0,) * a.m
            total += max(abs(x - y) for x, y in zip(p, seen))
    return total


def _max_age(runs: Mapping[int, AgentRun], i: int) -> float:
    """The oldest value agent i used in a step: its step time minus the time the value was published.

    A neighbour's final message does not count: its edge carries no more flow, its value is not used.
    """
    run = runs[i]
    worst = 0.0
    for k, used in enumerate(run.record.steps):
        t = run.step_time(k)
        for j, _, seq in used:
            n = seq - runs[j].published[0].seq  # a scheduled joiner's first message is not sequence 0
            if not runs[j].published[n].final:
                worst = max(worst, t - float(runs[j].published_at[n]))
    return worst
