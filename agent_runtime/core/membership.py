"""Open membership as data: which edges were live when, and which steps each agent computed.

Pure (no I/O).  An agent keeps an ``EdgeBook`` of its in-edges: each edge has
one or more *lives* ``[start, end)`` in (step, stage) units; an edge that is
not live at a stage contributes nothing to v_i, and its flow is subtracted
from z_i at the end of the step in which it ended (``lockstep.py``;
docs/membership.md).  A ``Plan`` is every agent's window of steps and every
agent's book: made from a scenario's scheduled leaves and joins
(``plan_from_scenario``), or from what the agents of a run recorded
(``plan_from_records``), it lets the in-process reference replay a run's
membership edge by edge.
"""
from __future__ import annotations

from collections.abc import Iterable, Mapping, Sequence
from dataclasses import dataclass, field
from typing import Any

from agent_runtime.core import invariant

Stage = tuple[int, int]  # (step, stage)


@dataclass
class EdgeLife:
    """One life of an edge: used from ``start`` on, up to (not including) ``end`` (None: still live)."""

    start: Stage
    end: Stage | None = None

    def covers(self, at: Stage) -> bool:
        return self.start <= at and (self.end is None or at < self.end)


@dataclass
class EdgeBook:
    """One agent's in-edges and their lives: a ``lockstep.Links`` for a kernel of that one agent."""

    owner: int
    lives: dict[int, list[EdgeLife]] = field(default_factory=dict)

    def live(self, i: int, j: int, step: int, stage: int) -> bool:
        return any(life.covers((step, stage)) for life in self.lives.get(j, ()))

    def ended(self, i: int, step: int) -> list[int]:
        return [j for j, lives in self.lives.items() if any(life.end is not None and life.end[0] == step
                                                             for life in lives)]

    def is_open(self, j: int, step: int) -> bool:
        """Is the edge from j live at ``step`` or due to start later (its last life not ended by then)?

        A scheduled end (a ``leave_at``) in the future keeps the edge open until it comes.
        """
        lives = self.lives.get(j)
        return bool(lives) and (lives[-1].end is None or lives[-1].end > (step, 0))

    def end(self, j: int, step: int, stage: int) -> bool:
        """End j's last life at (step, stage), the first stage not used; False if it had ended by then.

        A departure before a scheduled end moves the end earlier; one after it changes nothing.
        """
        lives = self.lives.get(j)
        if not lives:
            return False
        life = lives[-1]
        at = max((step, stage), life.start)
        if life.end is not None and life.end <= at:
            return False
        life.end = at
        return True

    def start(self, j: int, step: int) -> None:
        """A new life of the edge from j, from stage 0 of ``step`` on."""
        self.lives.setdefault(j, []).append(EdgeLife((step, 0)))

    def records(self) -> dict[str, list[list[int | None]]]:
        """For the result file: neighbour -> [[start step, start stage, end step, end stage], ...]."""
        return {str(j): [[*life.start, *(life.end if life.end is not None else (None, None))] for life in lives]
                for j, lives in sorted(self.lives.items())}

    @classmethod
    def from_records(cls, owner: int, records: Mapping[str, Sequence[Sequence[Any]]]) -> EdgeBook:
        book = cls(owner)
        for j, lives in records.items():
            book.lives[int(j)] = [EdgeLife((int(a), int(b)), None if c is None else (int(c), int(d)))
                                  for a, b, c, d in lives]
        return book


@dataclass
class Books:
    """Every member's book at once: the ``lockstep.Links`` of the in-process reference."""

    books: Mapping[int, EdgeBook]

    def live(self, i: int, j: int, step: int, stage: int) -> bool:
        return self.books[i].live(i, j, step, stage)

    def ended(self, i: int, step: int) -> list[int]:
        return self.books[i].ended(i, step)


@dataclass
class Plan:
    """Who computed which steps, and every agent's in-edge lives."""

    windows: dict[int, tuple[int, int]]
    books: dict[int, EdgeBook]

    def links(self) -> Books:
        return Books(self.books)

    def members_at(self, step: int) -> list[int]:
        return sorted(i for i, (first, last) in self.windows.items() if first <= step <= last)


def scheduled_lives(windows: Mapping[int, tuple[int, int]], in_neighbours: Mapping[int, Iterable[int]],
                    n_steps: int) -> dict[int, EdgeBook]:
    """The books that scheduled joins and leaves imply: an edge lives while both ends are members."""
    books = {}
    for i, hears in in_neighbours.items():
        book = EdgeBook(i)
        fi, li = windows[i]
        for j in hears:
            fj, lj = windows[j]
            first, last = max(fi, fj), min(li, lj)
            if first > last:
                continue
            book.lives[j] = [EdgeLife((first, 0), None if last >= n_steps else (last + 1, 0))]
        books[i] = book
    return books


def plan_from_scenario(spec) -> Plan:
    """The plan of ``spec``'s scheduled leaves and joins (``leave_at``, ``join_at``)."""
    windows = {i: spec.window(i) for i in spec.ids}
    union = spec.schedule.union()
    hears = {i: [j for j, _ in union.in_neighbours(i)] for i in spec.ids}
    return Plan(windows, scheduled_lives(windows, hears, spec.n_steps))


def plan_from_records(spec, records: Mapping[int, Mapping[str, Any] | None]) -> Plan:
    """The plan of a run from its agents' records (``membership`` in each result file).

    An agent that left no record (killed) computed from its scheduled first step
    up to the last step in which a neighbour still used one of its stages; its
    own in-edges are taken as live while both ends were members (it did not
    survive to say otherwise, and nothing it heard after its last used stage
    matters to anyone).
    """
    union = spec.schedule.union()
    hears = {i: [j for j, _ in union.in_neighbours(i)] for i in spec.ids}
    books: dict[int, EdgeBook] = {}
    windows: dict[int, tuple[int, int]] = {}
    for i in spec.ids:
        rec = records.get(i)
        if rec:
            windows[i] = (int(rec["first"]), int(rec["last"]))
            books[i] = EdgeBook.from_records(i, rec["edges"])
    for i in spec.ids:
        if i in windows:
            continue
        first, _ = spec.window(i)
        used = [life.end for b in books.values() for life in b.lives.get(i, ()) if life.end is not None]
        last = max((k if r > 0 else k - 1 for k, r in used), default=first - 1)
        windows[i] = (first, last)
    for i in spec.ids:
        if i not in books:
            books[i] = scheduled_lives(windows, {i: hears[i]}, spec.n_steps)[i]
    return Plan(windows, books)



def neighbour_map(spec) -> dict[int, set[int]]:
    """Each agent's neighbours in the scenario's union graph, either way (the graphs are undirected here)."""
    out: dict[int, set[int]] = {i: set() for i in spec.ids}
    for e in spec.schedule.union().edges:
        out[e.src].add(e.dst)
        out[e.dst].add(e.src)
    return out


def components(neighbours: Mapping[int, set[int]], members: Iterable[int]) -> list[list[int]]:
    """The connected components among ``members`` (each sorted; ordered by smallest id)."""
    left = set(members)
    out: list[list[int]] = []
    for i in sorted(left):
        if i not in left:
            continue
        comp, todo = {i}, [i]
        left.discard(i)
        while todo:
            for b in neighbours[todo.pop()] & left:
                left.discard(b)
                comp.add(b)
                todo.append(b)
        out.append(sorted(comp))
    return out


def final_components(spec, plan: Plan) -> list[list[int]]:
    """The components of the members at the last step: each converges to its own average."""
    return components(neighbour_map(spec), plan.members_at(spec.n_steps))


def component_targets(spec, comps: Iterable[Sequence[int]]) -> dict[int, Any]:
    """Each member's target: the weighted average of its component's entry values z_j(entry) = y_j(0)."""
    q, y0 = spec.consensus_weights(), spec.initial_outputs()
    out: dict[int, Any] = {}
    for comp in comps:
        idx = [spec.ids.index(j) for j in comp]
        value = invariant.target(q[idx], y0[idx])
        out.update({j: value for j in comp})
    return out
