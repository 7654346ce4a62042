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
    """Who computed which steps, and every agent's in-edge lives.

    ``windows``: each agent's steps (first, last), as its record says;
    ``unrecorded``: the other stretches of an agent that left no record of them
    (a first life killed and restarted, a new process on its key that wrote no
    result), inferred from its neighbours' books: each entered afresh.
    """

    windows: dict[int, tuple[int, int]]
    books: dict[int, EdgeBook]
    unrecorded: dict[int, list[tuple[int, int]]] = field(default_factory=dict)

    def links(self) -> Books:
        return Books(self.books)

    def spans(self, i: int) -> list[tuple[int, int]]:
        """Every stretch of steps agent i computed, in order (its lives)."""
        return sorted(s for s in [self.windows[i], *self.unrecorded.get(i, ())] if s[0] <= s[1])

    def members_at(self, step: int) -> list[int]:
        return sorted(i for i in self.windows if any(first <= step <= last for first, last in self.spans(i)))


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


def _used(life: EdgeLife, n_steps: int) -> tuple[int, int] | None:
    """The steps [a, b] in which one life of an edge used at least one stage (None: not one)."""
    a = life.start[0]
    if life.end is None:
        b = n_steps
    else:
        k, r = life.end
        b = k if r > 0 else k - 1
    return (a, b) if b >= a else None


def _merge(parts: Iterable[tuple[int, int]]) -> list[tuple[int, int]]:
    """Step intervals that overlap or touch, merged; in order."""
    out: list[tuple[int, int]] = []
    for a, b in sorted(parts):
        if out and a <= out[-1][1] + 1:
            out[-1] = (out[-1][0], max(out[-1][1], b))
        else:
            out.append((a, b))
    return out


def plan_from_records(spec, records: Mapping[int, Mapping[str, Any] | None]) -> Plan:
    """The plan of a run from its agents' records (``membership`` in each result file).

    Every stretch in which a neighbour used an agent's stages is one of its
    lives: its record covers one (its last process's); any other (an agent
    killed with no record at all, a first life killed and restarted, a
    process on its key that wrote no result) is inferred here, from the
    neighbours' books: it began at the agent's scheduled first step (its first
    life) or at the earliest step a neighbour's edge with it started (a
    rejoin), and lasted up to the last step in which a neighbour still used
    one of its stages.  In such a life its own in-edges are taken as live
    while both ends were members, from where the neighbour's book starts the
    edge (it did not survive to say otherwise, and nothing it heard after its
    last used stage matters to anyone).
    """
    union = spec.schedule.union()
    n = spec.n_steps
    hears = {i: [j for j, _ in union.in_neighbours(i)] for i in spec.ids}
    books: dict[int, EdgeBook] = {}
    windows: dict[int, tuple[int, int]] = {}
    for i in spec.ids:
        rec = records.get(i)
        if rec:
            windows[i] = (int(rec["first"]), int(rec["last"]))
            books[i] = EdgeBook.from_records(i, rec["edges"])
    recorded = dict(books)
    unrecorded: dict[int, list[tuple[int, int]]] = {}
    for j in spec.ids:
        parts = []
        for b in recorded.values():
            for life in b.lives.get(j, ()):
                used = _used(life, n)
                if used is None:
                    continue
                a, z = used
                if j not in windows:
                    parts.append((a, z))
                    continue
                f, last = windows[j]
                if a < f:
                    parts.append((a, min(z, f - 1)))
                if z > last:
                    parts.append((max(a, last + 1), z))
        spans = _merge(parts)
        first = spec.window(j)[0]
        if spans and (j not in windows or spans[0][0] < windows[j][0]):
            spans[0] = (min(first, spans[0][0]), spans[0][1])  # its first life began at its scheduled step
        if j not in windows:
            windows[j] = spans.pop(0) if spans else (first, first - 1)
        if spans:
            unrecorded[j] = spans
    plan = Plan(windows, books, unrecorded)
    for i in spec.ids:
        lives = unrecorded.get(i, []) + ([] if i in recorded else [windows[i]])
        if not lives:
            continue
        book = books.setdefault(i, EdgeBook(i))
        for j in hears[i]:
            for f, last in lives:
                for fj, lj in plan.spans(j):
                    a, z = max(f, fj), min(last, lj)
                    if a > z:
                        continue
                    starts = [life.start[0] for life in recorded.get(j, EdgeBook(j)).lives.get(i, ())
                              if a <= life.start[0] <= z]
                    a = max([a, *starts[:1]])
                    book.lives.setdefault(j, []).append(EdgeLife((a, 0), None if z >= n else (z + 1, 0)))
            if j in book.lives:
                book.lives[j].sort(key=lambda life: life.start)
    return plan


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
