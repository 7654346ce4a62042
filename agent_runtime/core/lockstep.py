"""The one RK4 lockstep kernel: the reference and every agent process step with this code.

One RK4 step of the network is four exchange rounds.  In round (stage) s each
agent evaluates its stage point ``s_i + c_s h k_{s-1}``, takes its abstraction
value z_i there, *exchanges* it (publishes its own, obtains its
in-neighbours'), forms v_i = (1/w_i) sum_j a_ij (z_j - z_i) (ctr:abs,
rem:weighted) and evaluates its right-hand side ``M_i s_i + N_i v_i``
(``control_law.LocalDynamics``).  After the fourth round each agent combines
its four slopes (``rk4.combine``).

The kernel does not know how values travel: an ``Exchange`` does.  The
in-process reference (``network.simulate``) passes :class:`InMemoryExchange`,
which holds every agent; an agent process passes its Zenoh exchange
(``agent.ZenohExchange``), which holds one.  Both run the very same
floating-point operations in the same order, which is why a distributed run
reproduces the reference to the last bit.

The last step point t_N = N h is exchanged and recorded but not stepped: the
rule "record at stage 0, stop after the exchange of step N" lives here only.
The graph active during step k is the schedule's mode at step k (rem:switch).

Open membership (docs/membership.md) adds three things, all optional and off
unless given: ``Links`` say which in-edges of a member are live at a stage
(an edge that is not live contributes nothing: a departed neighbour's missing
stage counts as zero flow); ``flows`` hold per edge the RK4 integral of
a_ij (z_j - z_i), formed from the very terms of v_i and subtracted from z_i at
the end of the step in which the edge ended; ``windows`` say which steps each
member computes (a joiner enters with its initial state, a leaver stops), or
``lives`` when a member computed several stretches (a restart enters again
from its initial state, with no flows).
"""
from __future__ import annotations

from collections.abc import Callable, Iterable, Mapping, Sequence
from dataclasses import dataclass
from typing import Any, Protocol

import numpy as np

from agent_runtime.core.control_law import LocalDynamics, edge_terms, sum_terms
from agent_runtime.core.rk4 import N_STAGES, combine, stage_point


@dataclass(frozen=True)
class Member:
    """One agent as the kernel steps it: its closed loop, its weight, whom it hears in each mode."""

    id: int
    dynamics: LocalDynamics
    weight: float
    hears: tuple[tuple[tuple[int, float], ...], ...]  # per mode: ((j, a_ij), ...) in increasing j

    def heard_in(self, mode: int) -> tuple[tuple[int, float], ...]:
        return self.hears[mode]


class Exchange(Protocol):
    """How stage values travel between the members of a kernel and the agents they hear."""

    def exchange(self, step: int, stage: int, own: Mapping[int, np.ndarray]) -> Mapping[int, np.ndarray]:
        """Publish the members' stage values ``own``; return the stage values of every agent they hear."""
        ...


#: Called at stage 0 of every step with (step, member, state s_i(t_k), v_i(t_k)).
Recorder = Callable[[int, Member, np.ndarray, np.ndarray], None]
#: Called before every step with (step, mode): pacing, progress, bookkeeping.
StepHook = Callable[[int, int], None]


class Links(Protocol):
    """Which in-edges of the members are live, stage by stage (open membership)."""

    def live(self, i: int, j: int, step: int, stage: int) -> bool:
        """Does member i use in-neighbour j's value at (step, stage)?"""
        ...

    def ended(self, i: int, step: int) -> Iterable[int]:
        """The in-neighbours of i whose edge ended during ``step``: their flows leave z_i after it."""
        ...


class InMemoryExchange:
    """Every agent in one process: what each member hears is what the others just computed."""

    def exchange(self, step: int, stage: int, own: Mapping[int, np.ndarray]) -> Mapping[int, np.ndarray]:
        return own


def step_once(members: Sequence[Member], states: Mapping[int, np.ndarray], step: int, mode: int, h: float,
              exchange: Exchange, *, last: bool, record: Recorder | None = None, links: Links | None = None,
              flows: dict[int, dict[int, Any]] | None = None) -> dict[int, np.ndarray]:
    """One RK4 step of ``members`` from ``states`` (or, when ``last``, only its exchange and record).

    With ``links``, only live edges count; with ``flows`` (member -> neighbour -> flow, updated in
    place) each edge's flow is integrated with the step's own terms and subtracted when it ends.
    """
    if len(members) == 1 and links is None and flows is None:
        m = members[0]
        return {m.id: _step_alone(m, states[m.id], step, mode, h, exchange, last, record)}
    slopes: dict[int, list[np.ndarray]] = {m.id: [] for m in members}
    stage_terms: dict[int, dict[int, list]] | None = {m.id: {} for m in members} if flows is not None else None
    for stage in range(N_STAGES):
        points = {m.id: stage_point(states[m.id], slopes[m.id][-1] if stage else None, stage, h) for m in members}
        own = {m.id: m.dynamics.abstraction(points[m.id]) for m in members}
        heard = exchange.exchange(step, stage, own)
        for m in members:
            pairs = m.heard_in(mode)
            if links is not None:
                pairs = [(j, a) for j, a in pairs if links.live(m.id, j, step, stage)]
            terms = edge_terms(own[m.id], [(a, heard[j]) for j, a in pairs])
            v = sum_terms(terms, own[m.id], m.weight)
            if stage_terms is not None:
                mine = stage_terms[m.id]
                for (j, _), g in zip(pairs, terms):
                    mine.setdefault(j, [0.0, 0.0, 0.0, 0.0])[stage] = g  # a stage that did not happen: 0
            if stage == 0 and record is not None:
                record(step, m, states[m.id], v)
            if not last:
                slopes[m.id].append(m.dynamics.rhs(points[m.id], v))
        if last:
            return dict(states)  # the final point is exchanged and recorded, not stepped
    new = {m.id: combine(states[m.id], slopes[m.id], h) for m in members}
    if flows is not None:
        for m in members:
            new[m.id] = _settle_flows(m, new[m.id], flows.setdefault(m.id, {}), stage_terms[m.id],
                                      links.ended(m.id, step) if links is not None else (), h)
    return new


def _step_alone(m: Member, s: np.ndarray, step: int, mode: int, h: float, exchange: Exchange, last: bool,
                record: Recorder | None) -> np.ndarray:
    """:func:`step_once` for one member on a fixed network (an agent process): the very same operations
    in the same order, without the per-member dictionaries (they cost more than the arithmetic here)."""
    i, dyn, weight = m.id, m.dynamics, m.weight
    pairs = m.heard_in(mode)
    slopes: list[np.ndarray] = []
    for stage in range(N_STAGES):
        point = stage_point(s, slopes[-1] if stage else None, stage, h)
        own = dyn.abstraction(point)
        heard = exchange.exchange(step, stage, {i: own})
        v = sum_terms(edge_terms(own, [(a, heard[j]) for j, a in pairs]), own, weight)
        if stage == 0 and record is not None:
            record(step, m, s, v)
        if last:
            return s  # the final point is exchanged and recorded, not stepped
        slopes.append(dyn.rhs(point, v))
    return combine(s, slopes, h)


def _settle_flows(m: Member, s: np.ndarray, flows: dict[int, Any], terms: Mapping[int, list],
                  ended: Iterable[int], h: float) -> np.ndarray:
    """f_ij += h/6 (g0 + 2 g1 + 2 g2 + g3) for every edge of the step; then z_i -= f_ij / w_i for each ended edge.

    With a_ij = a_ji the terms of i and j are exact negatives, so are these
    combinations: f_ij = -f_ji bit for bit while both are members.
    """
    for j, g in terms.items():
        flows[j] = flows.get(j, 0.0) + (h / 6.0) * (g[0] + 2.0 * g[1] + 2.0 * g[2] + g[3])
    gone = [flows.pop(j) for j in sorted(ended) if j in flows]
    if not gone:
        return s
    s = s.copy()
    zs = m.dynamics.z_slice
    for f in gone:
        s[zs] = s[zs] - (np.asarray(f) / m.weight if m.weight != 1.0 else np.asarray(f))
    return s


def run_lockstep(members: Sequence[Member], states: Mapping[int, np.ndarray], *, h: float, n_steps: int,
                 switches: Mapping[int, int], exchange: Exchange, record: Recorder | None = None,
                 before_step: StepHook | None = None, links: Links | None = None,
                 flows: dict[int, dict[int, Any]] | None = None,
                 windows: Mapping[int, Sequence[int]] | None = None,
                 lives: Mapping[int, Sequence[tuple[int, int]]] | None = None) -> dict[int, np.ndarray]:
    """Steps 0..n_steps (the last one recorded, not stepped); returns each member's last state.

    ``switches`` maps a step to the mode that becomes active there (step 0
    included).  ``windows`` maps a member to the (first, last) steps it
    computes (default: all): it enters at ``first`` with its state from
    ``states`` and, if ``last < n_steps``, steps ``last`` and leaves.
    ``lives`` (instead of ``windows``) maps a member to several such
    stretches, in order: it enters each one afresh, from its state in
    ``states`` and with no flows (a restarted process).
    """
    spans = windows if windows is not None else {}

    def lives_of(i: int) -> Sequence[Sequence[int]]:  # read at every step: an agent may decide to leave while it runs
        if lives is not None and i in lives:
            return lives[i]
        return (spans.get(i, (0, n_steps)),)

    k = min(life[0] for m in members for life in lives_of(m.id))
    entry = dict(states)
    current: dict[int, np.ndarray] = {}
    entered: dict[int, int] = {}  # member -> the first step of the life it is in
    mode = switches[max(s for s in switches if s <= k)]
    while k <= max(life[1] for m in members for life in lives_of(m.id)):
        mode = switches.get(k, mode)
        active = []
        for m in members:
            first = next((life[0] for life in lives_of(m.id) if life[0] <= k <= life[1]), None)
            if first is None:
                continue
            active.append(m)
            if entered.get(m.id) != first:  # a life begins: from the entry state, with no flows
                if m.id in entered and flows is not None:
                    flows[m.id] = {}
                entered[m.id] = first
                current[m.id] = entry[m.id]
        if before_step is not None:
            before_step(k, mode)
        current.update(step_once(active, {m.id: current[m.id] for m in active}, k, mode, h, exchange,
                                 last=k == n_steps, record=record, links=links, flows=flows))
        k += 1
    return current
