"""Switching communication topologies (Remark rem:switch).

Remark ``rem:switch`` of the paper: the results still hold when the topology
switches among finitely many strongly connected and balanced graphs; the
simulation section switches G1, G2, G1, G2, ... with period T = 5 (each graph
held for 5 time units).  A :class:`Schedule` is a tuple of modes (digraphs on
the same agents) plus either

* a periodic sequence of mode indices, each held for ``dwell`` time, cycled; or
* explicit start times: ``sequence[k]`` is active on
  ``[switch_times[k], switch_times[k+1])``, ``switch_times[0] == 0``, and the
  last mode stays on forever.

A fixed graph is a schedule with one mode.  :meth:`Schedule.steps` maps the
times onto integer steps of a fixed integration step ``h`` (it must divide
every switching time exactly), so that all agents switch on the same step.

Connectivity (``check_schedule``): balanced modes (Corollary ``cor:state``)
keep the sum of z, hence the average; convergence needs, for a periodic
schedule, that the union of the modes over one period is strongly connected
(joint connectivity, as in the paper's reference olfati2004consensus); for
explicit times, that the final mode — the one active forever — is strongly
connected (earlier modes act only for a finite time, so their union cannot
help).

Pure math: no I/O.
"""
from __future__ import annotations

import bisect
import math
from collections.abc import Sequence
from dataclasses import dataclass, field
from numbers import Integral, Real

from topology.errors import GraphError, raise_if

from .graph import Digraph, Edge, GraphReport, _fmt, _fmt_set, balance_problems, check_graph, connectivity_problems

__all__ = [
    "Schedule",
    "ScheduleSteps",
    "ScheduleReport",
    "fixed",
    "periodic",
    "at_times",
    "check_schedule",
    "require_schedule",
    "STEP_RTOL",
]

#: relative tolerance for "h divides t": |t/h - round(t/h)| <= STEP_RTOL * max(1, t/h)
STEP_RTOL = 1e-9


def _snap(r: float) -> int | None:
    """round(r) if r is an integer up to STEP_RTOL, else None."""
    k = round(r)
    return int(k) if abs(r - k) <= STEP_RTOL * max(1.0, abs(r)) else None


def _floor_snapped(r: float) -> int:
    """floor(r), but a value within tolerance of an integer counts as that integer.

    So that t = 0.3 with dwell 0.1 (0.3/0.1 = 2.9999999999999996) is on the
    same side of the boundary as step arithmetic puts it.
    """
    k = _snap(r)
    return k if k is not None else math.floor(r)


def _mode_label(g: Digraph, k: int) -> str:
    return f"mode {g.name}" if g.name else f"mode #{k}"


@dataclass(frozen=True)
class ScheduleSteps:
    """A schedule expressed in integer steps of size ``h``.

    Periodic: interval ``q`` covers steps ``[q*dwell_steps, (q+1)*dwell_steps)``
    with mode ``sequence[q % len(sequence)]``.  Explicit: mode ``sequence[k]``
    from step ``start_steps[k]`` on.
    """

    h: float
    sequence: tuple[int, ...]
    dwell_steps: int | None = None
    start_steps: tuple[int, ...] | None = None

    def mode_index_at(self, k: int) -> int:
        """Mode active during step k, i.e. on [k h, (k+1) h)."""
        if isinstance(k, bool) or not isinstance(k, Integral) or k < 0:
            raise GraphError(f"step {k!r}: expected an integer >= 0")
        if self.dwell_steps is not None:
            return self.sequence[(int(k) // self.dwell_steps) % len(self.sequence)]
        assert self.start_steps is not None
        return self.sequence[bisect.bisect_right(self.start_steps, int(k)) - 1]

    def switches(self, n_steps: int) -> list[tuple[int, int]]:
        """``(step, mode)`` for step 0 and each step < n_steps where the mode changes."""
        if isinstance(n_steps, bool) or not isinstance(n_steps, Integral) or n_steps < 0:
            raise GraphError(f"n_steps {n_steps!r}: expected an integer >= 0")
        if self.dwell_steps is not None:
            starts = range(0, int(n_steps), self.dwell_steps)
        else:
            assert self.start_steps is not None
            starts = [s for s in self.start_steps if s < n_steps]
        out: list[tuple[int, int]] = []
        for s in starts:
            m = self.mode_index_at(s)
            # a mode repeated back to back is not a switch
            if not out or out[-1][1] != m:
                out.append((s, m))
        return out


@dataclass(frozen=True)
class Schedule:
    """Modes plus a periodic (``dwell``) or explicit (``switch_times``) switching rule.

    Exactly one of ``dwell`` and ``switch_times`` is given.  All modes must
    have the same agents; they are re-ordered to ``modes[0].nodes`` so that
    every mode's matrices share one row order.
    """

    modes: tuple[Digraph, ...]
    sequence: tuple[int, ...]
    dwell: float | None = None
    switch_times: tuple[float, ...] | None = None
    _steps_cache: dict = field(default_factory=dict, init=False, repr=False, compare=False, hash=False)

    def __post_init__(self) -> None:
        modes = tuple(self.modes)
        seq = tuple(self.sequence)
        problems: list[str] = []
        if not modes:
            problems.append("modes: expected at least one graph, found none")
        for k, g in enumerate(modes):
            if not isinstance(g, Digraph):
                problems.append(f"mode #{k}: expected a Digraph, found {type(g).__name__}")
        good = all(isinstance(g, Digraph) for g in modes) and bool(modes)
        if good:
            ref = set(modes[0].nodes)
            for k, g in enumerate(modes[1:], start=1):
                s = set(g.nodes)
                if s != ref:
                    parts = []
                    if ref - s:
                        parts.append(f"missing {_fmt_set(ref - s)}")
                    if s - ref:
                        parts.append(f"extra {_fmt_set(s - ref)}")
                    problems.append(
                        f"{_mode_label(g, k)}: expected the agents of {_mode_label(modes[0], 0)} "
                        f"{_fmt_set(ref)}, found {_fmt_set(s)} ({', '.join(parts)})"
                    )
        if not seq:
            problems.append("sequence: expected at least one mode index, found none")
        for pos, m in enumerate(seq):
            if isinstance(m, bool) or not isinstance(m, Integral) or not (0 <= m < len(modes)):
                problems.append(f"sequence[{pos}]: expected a mode index in 0..{len(modes) - 1}, found {m!r}")
        if (self.dwell is None) == (self.switch_times is None):
            problems.append("schedule: expected exactly one of dwell (periodic) and switch_times (explicit)")
        if self.dwell is not None:
            d = self.dwell
            if isinstance(d, bool) or not isinstance(d, Real) or not math.isfinite(d) or d <= 0:
                problems.append(f"dwell: expected a finite time > 0, found {d!r}")
        times: tuple[float, ...] | None = None
        if self.switch_times is not None:
            raw = tuple(self.switch_times)
            ok = True
            for pos, t in enumerate(raw):
                if isinstance(t, bool) or not isinstance(t, Real) or not math.isfinite(t):
                    problems.append(f"switch_times[{pos}]: expected a finite time, found {t!r}")
                    ok = False
            if len(raw) != len(seq):
                problems.append(
                    f"switch_times: expected one start time per sequence entry ({len(seq)}), found {len(raw)}"
                )
            if ok and raw:
                if raw[0] != 0:
                    problems.append(f"switch_times[0]: expected 0 (the first mode starts at t = 0), found {_fmt(raw[0])}")
                for pos in range(1, len(raw)):
                    if not raw[pos] > raw[pos - 1]:
                        problems.append(
                            f"switch_times[{pos}]: expected a time after switch_times[{pos - 1}] = "
                            f"{_fmt(raw[pos - 1])}, found {_fmt(raw[pos])}"
                        )
                times = tuple(float(t) for t in raw)
        raise_if(problems, GraphError, header="schedule is malformed")
        order = modes[0].nodes
        modes = tuple(g if g.nodes == order else g.reordered(order) for g in modes)
        object.__setattr__(self, "modes", modes)
        object.__setattr__(self, "sequence", tuple(int(m) for m in seq))
        if self.dwell is not None:
            object.__setattr__(self, "dwell", float(self.dwell))
        if times is not None:
            object.__setattr__(self, "switch_times", times)

    # -- facts -----------------------------------------------------------------
    @property
    def nodes(self) -> tuple[int, ...]:
        """Agents (order of ``modes[0]``)."""
        return self.modes[0].nodes

    @property
    def is_periodic(self) -> bool:
        return self.dwell is not None

    @property
    def period(self) -> float | None:
        """dwell * len(sequence) for periodic schedules, else None."""
        return None if self.dwell is None else self.dwell * len(self.sequence)

    @property
    def used_modes(self) -> tuple[int, ...]:
        """Mode indices that are ever active, sorted."""
        return tuple(sorted(set(self.sequence)))

    def mode_label(self, k: int) -> str:
        """``"mode G2"`` (or ``"mode #k"`` for unnamed graphs)."""
        return _mode_label(self.modes[k], k)

    # -- time -> mode ------------------------------------------------------------
    def mode_index_at_time(self, t: float) -> int:
        """Mode active at time t (intervals are [start, next start))."""
        if not (isinstance(t, Real) and math.isfinite(t) and t >= 0):
            raise GraphError(f"time {t!r}: expected a finite time >= 0")
        if self.dwell is not None:
            return self.sequence[_floor_snapped(t / self.dwell) % len(self.sequence)]
        assert self.switch_times is not None
        k = 0
        for pos, s in enumerate(self.switch_times):
            # t within tolerance of a switching time counts as at it, as in steps()
            if t >= s or math.isclose(t, s, rel_tol=STEP_RTOL):
                k = pos
        return self.sequence[k]

    def steps(self, h: float) -> ScheduleSteps:
        """Express the schedule in steps of ``h``; h must divide the dwell / every switching time."""
        if isinstance(h, bool) or not isinstance(h, Real) or not math.isfinite(h) or h <= 0:
            raise GraphError(f"step h: expected a finite time > 0, found {h!r}")
        h = float(h)
        cached = self._steps_cache.get(h)
        if cached is not None:
            return cached
        problems: list[str] = []
        if self.dwell is not None:
            r = self.dwell / h
            k = _snap(r)
            if k is None:
                problems.append(
                    f"dwell {_fmt(self.dwell)}: step h = {_fmt(h)} does not divide it "
                    f"(dwell / h = {r!r}, expected an integer)"
                )
            elif k < 1:
                problems.append(f"dwell {_fmt(self.dwell)}: shorter than one step h = {_fmt(h)} (dwell / h = {r!r})")
            result = ScheduleSteps(h, self.sequence, dwell_steps=k) if not problems else None
        else:
            assert self.switch_times is not None
            starts: list[int] = []
            for pos, t in enumerate(self.switch_times):
                r = t / h
                k = _snap(r)
                if k is None:
                    problems.append(
                        f"switch time {_fmt(t)} (switch_times[{pos}]): step h = {_fmt(h)} does not divide it "
                        f"(t / h = {r!r}, expected an integer)"
                    )
                else:
                    starts.append(k)
            if not problems:
                for pos in range(1, len(starts)):
                    if starts[pos] <= starts[pos - 1]:
                        problems.append(
                            f"switch times {_fmt(self.switch_times[pos - 1])} and {_fmt(self.switch_times[pos])}: "
                            f"fall on the same step with h = {_fmt(h)}"
                        )
            result = ScheduleSteps(h, self.sequence, start_steps=tuple(starts)) if not problems else None
        raise_if(problems, GraphError, header=f"schedule does not fit the step h = {_fmt(h)}")
        assert result is not None
        self._steps_cache[h] = result
        return result

    def mode_index_at_step(self, k: int, h: float) -> int:
        """Mode active during step k, i.e. on [k h, (k+1) h)."""
        return self.steps(h).mode_index_at(k)

    def mode_at_step(self, k: int, h: float) -> Digraph:
        """Graph active during step k."""
        return self.modes[self.mode_index_at_step(k, h)]

    def switch_steps(self, h: float, n_steps: int) -> list[tuple[int, int]]:
        """``(step, mode_index)`` for step 0 and every later step < n_steps where the mode changes."""
        return self.steps(h).switches(n_steps)

    # -- union -------------------------------------------------------------------
    def union(self) -> Digraph:
        """Union of the modes that are ever active; weight = max over modes.

        Tells each agent whom it must be ready to listen to.
        """
        best: dict[tuple[int, int], float] = {}
        for m in self.used_modes:
            for e in self.modes[m].edges:
                key = (e.src, e.dst)
                best[key] = max(best.get(key, 0.0), e.weight)
        names = [self.modes[m].name or f"#{m}" for m in self.used_modes]
        name = names[0] if len(names) == 1 else "union(" + ", ".join(names) + ")"
        return Digraph(self.nodes, tuple(Edge(s, d, w) for (s, d), w in best.items()), name)

    def in_neighbours_union(self, i: int) -> tuple[tuple[int, float], ...]:
        """``(j, max a_ij)`` for every agent j that i hears in some active mode."""
        return self.union().in_neighbours(i)


# -- constructors -----------------------------------------------------------------
def fixed(g: Digraph) -> Schedule:
    """One graph forever."""
    return Schedule((g,), (0,), switch_times=(0.0,))


def periodic(modes: Sequence[Digraph], dwell: float, sequence: Sequence[int] | None = None) -> Schedule:
    """Cycle ``sequence`` (default 0, 1, ..., len(modes)-1), each mode held ``dwell``."""
    modes = tuple(modes)
    seq = tuple(range(len(modes))) if sequence is None else tuple(sequence)
    return Schedule(modes, seq, dwell=dwell)


def at_times(modes: Sequence[Digraph], times: Sequence[float], sequence: Sequence[int]) -> Schedule:
    """Explicit switching: mode ``sequence[k]`` from ``times[k]`` on.

    ``times`` is either the start times (same length as ``sequence``, first
    0) or the switching instants only (one shorter: ``sequence[0]`` runs from
    t = 0 until ``times[0]``).  The last mode stays on forever.
    """
    times = tuple(times)
    sequence = tuple(sequence)
    if len(times) == len(sequence) - 1:
        times = (0.0,) + times
    return Schedule(tuple(modes), sequence, switch_times=times)


# -- checks -----------------------------------------------------------------------
@dataclass(frozen=True)
class ScheduleReport:
    """Result of :func:`check_schedule`: ``problems`` empty means usable."""

    mode_reports: tuple[GraphReport, ...]
    used_modes: tuple[int, ...]
    every_mode_strongly_connected: bool
    union_strongly_connected: bool
    balanced: bool
    problems: tuple[str, ...]
    notes: tuple[str, ...]

    @property
    def ok(self) -> bool:
        return not self.problems

    def lines(self) -> list[str]:
        out = ["schedule: " + ("usable" if self.ok else "NOT usable")]
        out += ["  " + n for n in self.notes]
        out += ["  problem: " + p for p in self.problems]
        return out


def check_schedule(s: Schedule, *, allow_unbalanced: bool = False) -> ScheduleReport:
    """Check Remark rem:switch: balanced modes and (joint) strong connectivity."""
    reports = tuple(check_graph(g) for g in s.modes)
    used = s.used_modes
    problems: list[str] = []
    notes: list[str] = []
    for k in range(len(s.modes)):
        if k not in used:
            notes.append(f"{s.mode_label(k)} is never active (not in the sequence); it is not checked")

    balanced = all(reports[k].balanced for k in used)
    for k in used:
        if not reports[k].balanced:
            if allow_unbalanced:
                notes.append(f"{s.mode_label(k)} is not balanced (allowed): the limit is not the average")
            else:
                problems += balance_problems(reports[k], s.mode_label(k))
    if allow_unbalanced and not balanced and len(used) > 1:
        notes.append("predicted_limit applies to one fixed graph; with switching unbalanced modes the limit depends on the switching")

    every_sc = all(reports[k].strongly_connected for k in used)
    union = s.union()
    union_report = check_graph(union)
    if every_sc:
        notes.append("every active mode is strongly connected")
    elif s.is_periodic:
        if union_report.strongly_connected:
            for k in used:
                if not reports[k].strongly_connected:
                    notes.append(f"{s.mode_label(k)} alone is not strongly connected; the union over one period is")
        else:
            problems.append(
                "the union of the modes over one period is not strongly connected (Remark rem:switch needs "
                "every mode, or at least the union over one period, to be strongly connected)"
            )
            problems += connectivity_problems(union_report, "the union over one period")
    else:
        assert s.switch_times is not None
        last = s.sequence[-1]
        since = s.switch_times[-1]
        if reports[last].strongly_connected:
            for pos, k in enumerate(s.sequence[:-1]):
                if not reports[k].strongly_connected:
                    notes.append(
                        f"{s.mode_label(k)} (active on [{_fmt(s.switch_times[pos])}, {_fmt(s.switch_times[pos + 1])})) "
                        f"alone is not strongly connected; acceptable: it acts for a finite time only and the "
                        f"final {s.mode_label(last)} is strongly connected"
                    )
        else:
            problems.append(
                f"{s.mode_label(last)} is active forever from t = {_fmt(since)} and is not strongly connected; "
                f"earlier modes act only for a finite time, so their union cannot restore consensus"
            )
            problems += connectivity_problems(reports[last], s.mode_label(last))

    return ScheduleReport(
        mode_reports=reports,
        used_modes=used,
        every_mode_strongly_connected=every_sc,
        union_strongly_connected=union_report.strongly_connected,
        balanced=balanced,
        problems=tuple(problems),
        notes=tuple(notes),
    )


def require_schedule(s: Schedule, *, allow_unbalanced: bool = False, what: str = "schedule") -> ScheduleReport:
    """:func:`check_schedule`, raising GraphError listing every problem."""
    report = check_schedule(s, allow_unbalanced=allow_unbalanced)
    raise_if(report.problems, GraphError, header=f"{what} cannot be used for output average consensus")
    return report

