"""The monitor's ledger: exactly one telemetry row per (agent, step), and what became complete.

Pure (no I/O, no Zenoh): the monitor process (``process.py``) feeds it checked
batches and hands what it returns to the recording.
"""
from __future__ import annotations

import math
from collections import OrderedDict
from dataclasses import dataclass

import numpy as np

from agent_runtime.contract.protocol import Event, Reject, TelemetryBatch, brief
from agent_runtime.core import invariant
from agent_runtime.core.errors import WireError
from agent_runtime.core.membership import component_targets, components, neighbour_map
from agent_runtime.core.scenario import ScenarioSpec


@dataclass
class Life:
    """One stretch of steps an agent computes: [first, last]; ``open_end``: it departed unannounced."""

    first: int
    last: int
    incarnation: int | None = None
    open_end: bool = False


@dataclass
class Rows:
    """Steps that became complete: network figures, and per agent the rows and their targets."""

    t: np.ndarray
    max_abs_error: np.ndarray
    drift: np.ndarray
    agents: dict[int, tuple[np.ndarray, np.ndarray]]  # agent -> (step indices, targets (K, m))


class TelemetryLedger:
    """Exactly one row per (agent, step); pure (no I/O).

    ``add`` refuses, with a ``WireError`` carrying its ``Reject`` reason, a
    batch that repeats rows already held with other values (``OVERLAP`` and
    a named conflict; identical rows under a new sequence number are an
    agent's resend, counted in ``resent_rows``), a batch from another
    incarnation or with a sequence number that does not increase, times that
    are not k h, or rows beyond the horizon.  ``complete_rows`` hands out the
    steps that every member has now reported, with max_i |e_i| and the drift
    of the invariant sum (``invariant.py``).

    Open membership (docs/membership.md): each agent has lives, stretches of
    steps it computes (its scheduled window at first); a planned leave ends
    one at the step announced, a departure noticed by a neighbour ends it at
    whatever arrived (``open_end``), and a batch of a new incarnation after a
    departure opens a new one (a restart), if ``rejoin`` (secure mode, or
    ``--allow-insecure-rejoin``; refused as ``REJOIN`` otherwise).  The target
    of member i at step k is the weighted average of the entry values
    z_j(first) of the members of its connected component at k; the drift is
    that of each component's sum.

    Every message of agent j (hellos, batches, events) goes through
    :meth:`admit` first: one incarnation per life.  Events have their own
    sequence on ``event/<j>`` (:meth:`check_event`): a number not above the
    last is a duplicate when it is the same event again and a conflict when
    not (a gap that older numbers fill later is never one writer's counter).
    """

    def __init__(self, spec: ScenarioSpec, *, rejoin: bool = False) -> None:
        self.spec = spec
        self.ids = spec.ids
        self.index = {i: n for n, i in enumerate(self.ids)}
        self.m = spec.agents[0].plant.m
        # timing async: each agent its own h and number of steps (rows keyed by (agent, own step))
        self.is_async = spec.is_async
        self.h_of = {i: spec.h_of(i) for i in self.ids}
        self.n_of = {i: spec.n_steps_of(i) for i in self.ids}
        n = max(self.n_of.values()) + 1
        self.y = np.full((n, len(self.ids), self.m), np.nan)
        self.z = np.full_like(self.y, np.nan)
        self.u = np.full_like(self.y, np.nan)
        self.V = np.full((n, len(self.ids)), np.nan)
        self.gv = np.full_like(self.V, np.nan)
        self.have = np.zeros((n, len(self.ids)), dtype=bool)
        self.q = spec.consensus_weights()
        self.target = spec.target()
        self.z0 = spec.initial_outputs()  # z_i(0) = y_i(0) = C_i x_i(0), also a joiner's entry value
        self.open = spec.open_membership
        self.lives: dict[int, list[Life]] = {i: [Life(*(spec.async_window(i) if self.is_async else spec.window(i)))]
                                             for i in self.ids}
        self.neighbours = neighbour_map(spec)
        self.done_upto = min(life.first for lives in self.lives.values() for life in lives)
        self.last_seq: dict[int, int] = {}
        self.conflicts: list[str] = []
        self.membership_log: list[str] = []
        self.rejoin = rejoin
        self.pending: dict[int, int] = {}  # agent -> the incarnation of its next life, heard before its first rows
        self.earlier: dict[int, set[int]] = {i: set() for i in self.ids}  # incarnations of lives that ended
        self.events: dict[tuple[int, int], OrderedDict[int, Event]] = {}  # (agent, incarnation) -> events by number
        # timing async: the network's figures on the grid of the largest step (every h_i divides it, or the
        # nearest row before), each agent's rows handed out as they come
        self.grid_h = max(self.h_of.values())
        self.grid_n = int(round(spec.t_final / self.grid_h)) + 1
        self.grid_done = 0
        self.rows_done = {i: 0 for i in self.ids}
        self.w = np.array([spec.weight(i) for i in self.ids])
        self.resent_rows = 0  # rows that came again, identical, in a resent batch

    # --- who is expected when ---------------------------------------------------------------
    @property
    def incarnation(self) -> dict[int, int]:
        """The incarnation pinned for each agent's current life."""
        return {i: lives[-1].incarnation for i, lives in self.lives.items() if lives[-1].incarnation is not None}

    def life_over(self, j: int) -> bool:
        """Has agent j's current life ended (a departure seen, or its announced last step recorded)?"""
        life = self.lives[j][-1]
        return life.open_end or (life.last < self.n_of[j] and self.last_row(j) >= life.last)

    def admit(self, j: int, incarnation: int, what: str = "telemetry", text: str = "") -> None:
        """Is a message of ``incarnation`` agent j's?  The first one pins it; a restart's begins a new life.

        Raises ``WireError``: ``INCARNATION`` for a life that ended (counted) or a second incarnation while
        j's life goes on (a conflict, named), ``REJOIN`` for a new process after j left when a rejoin is not
        allowed (plain TCP: nothing proves it is j).
        """
        life = self.lives[j][-1]
        if life.incarnation is None:
            life.incarnation = incarnation
            return
        if incarnation == life.incarnation or incarnation == self.pending.get(j):
            return
        if incarnation in self.earlier[j]:
            raise self._refuse(Reject.INCARNATION, f"{what} of an earlier life of agent {j} ({incarnation:x}) after "
                               "a new one began")
        if self.open and j not in self.pending and self.life_over(j):
            if not self.rejoin:
                raise self._refuse(Reject.REJOIN, f"{what} of a new process on agent {j}'s keys ({incarnation:x}) "
                                   f"after agent {j} left: refused: on plain TCP nothing proves that it is agent {j} "
                                   "(a rejoin needs --secure; --allow-insecure-rejoin accepts one at that risk)")
            self.pending[j] = incarnation  # its first rows open its new life
            return
        pinned = self.pending.get(j, life.incarnation)
        raise self._refuse(Reject.INCARNATION, f"{what} from two incarnations of agent {j} ({pinned:x} and "
                           f"{incarnation:x}): two processes claim id {j}, or an injector" + text, conflict=True)

    def pin(self, sender: int, incarnation: int) -> None:
        """A telemetry hello: the incarnation of agent ``sender`` (``admit``, raising ``WireError``)."""
        self.admit(sender, incarnation)

    def check_event(self, ev: Event) -> None:
        """Is this event agent j's next?  Raises ``WireError``: another incarnation (``admit``), the same event
        again (``DUPLICATE``), or a number not above the last for another event (``SEQUENCE``, a conflict)."""
        j = ev.sender
        self.admit(j, ev.incarnation, "events", f": {brief(ev.text)}")
        seen = self.events.setdefault((j, ev.incarnation), OrderedDict())
        last = next(reversed(seen), -1)
        if ev.seq > last:
            seen[ev.seq] = ev
            if len(seen) > 4096:
                seen.popitem(last=False)
            return
        if seen.get(ev.seq) == ev:
            raise self._refuse(Reject.DUPLICATE, f"agent {j} event number {ev.seq} ({ev.kind}) again")
        latest = seen[last]
        raise self._refuse(Reject.SEQUENCE, f"events of agent {j} out of order: number {ev.seq} ({ev.kind}: "
                           f"{brief(ev.text)}) after number {last} ({latest.kind}: {brief(latest.text)}): a gap, then "
                           f"older numbers: two processes claim id {j}, or an injector, and one of the two is forged",
                           conflict=True)

    def last_row(self, i: int) -> int:
        rows = np.flatnonzero(self.have[:, self.index[i]])
        return int(rows[-1]) if rows.size else -1

    def left(self, i: int, leave_step: int) -> None:
        """Agent i announced its departure: its last step is leave_step - 1 (async: the state it published last
        is that of its step leave_step, on its own clock)."""
        last = leave_step if self.is_async else leave_step - 1
        life = self.lives[i][-1]
        if last <= life.last and not life.open_end:
            how = "as scheduled" if last == life.last else "announced"
            life.last = max(last, life.first - 1)
            self.membership_log.append(f"agent {i} left at t = {leave_step * self.h_of[i]:g} (step {leave_step}, "
                                       f"{how})")

    def departed(self, i: int, step: int, why: str) -> None:
        """A neighbour saw agent i go at ``step`` (a crash, a stop, a drop): what arrived is all there is."""
        life = self.lives[i][-1]
        if life.open_end or step > life.last:
            return
        life.last, life.open_end = step, True
        self.membership_log.append(f"agent {i} left at t = {step * self.spec.h:g} (step {step}): {why}")

    def _expected(self, i: int, k: int) -> bool:
        for life in self.lives[i]:
            if life.first <= k <= life.last:
                return not life.open_end or k <= self.last_row(i)
        return False

    def _settled(self, k: int) -> bool:
        """Were the members the same at k - 2, k - 1 and k (so every departure's flow is out of z at k)?"""
        now = self.members_at(k)
        return all(self.members_at(b) == now for b in (k - 1, k - 2) if b >= 0)

    def members_at(self, k: int) -> list[int]:
        return [i for i in self.ids if any(life.first <= k <= life.last for life in self.lives[i])]

    def components_at(self, k: int) -> list[list[int]]:
        """The connected components of the union graph among the members at step k."""
        return components(self.neighbours, self.members_at(k))

    def targets_at(self, k: int) -> dict[int, np.ndarray]:
        """Each member's target at step k: its component's weighted average of entry values."""
        if not self.open:
            return {i: self.target for i in self.members_at(k)}
        return component_targets(self.spec, self.components_at(k))

    # --- rows ----------------------------------------------------------------------------------
    def _refuse(self, reason: Reject, text: str, conflict: bool = False) -> WireError:
        if conflict:
            self.conflicts.append(text)
        return WireError(reason, f"{reason}: {text}")

    def add(self, batch: TelemetryBatch) -> None:
        j, rows, k0 = batch.sender, batch.rows, batch.k0
        self.admit(j, batch.incarnation)
        life = self.lives[j][-1]
        scheduled_entry = life.first > 0 and k0 == life.first and len(self.lives[j]) == 1
        if batch.incarnation == self.pending.get(j):
            if k0 <= self.last_row(j):
                raise self._refuse(Reject.OVERLAP, f"agent {j}'s new life (incarnation {batch.incarnation:x}) sends "
                                   f"rows from step {k0}, its earlier life reached step {self.last_row(j)}: two "
                                   f"processes claim id {j}, or an injector", conflict=True)
            del self.pending[j]
            self.earlier[j].add(life.incarnation)
            life = Life(k0, self.spec.n_steps, batch.incarnation)  # a restart: a new life
            self.lives[j].append(life)
            self.last_seq.pop(j, None)
            self.membership_log.append(f"agent {j} joined at t = {k0 * self.spec.h:g} (step {k0})")
        if batch.seq <= self.last_seq.get(j, -1):
            raise self._refuse(Reject.SEQUENCE, f"agent {j} batch sequence number {batch.seq} after "
                               f"{self.last_seq[j]} (a replay or a second writer)")
        n = self.n_of[j] + 1
        if k0 < 0 or k0 + rows > n:
            raise self._refuse(Reject.OUT_OF_RANGE, f"agent {j} rows {k0}..{k0 + rows - 1} outside steps 0..{n - 1}")
        h = self.h_of[j]
        if any(t != (k0 + r) * h for r, t in enumerate(batch.t)):
            raise self._refuse(Reject.FIELD, f"agent {j} batch from step {k0}: times are not k h")
        a = self.index[j]
        m = self.m
        y = np.asarray(batch.y).reshape(rows, m)
        z = np.asarray(batch.z).reshape(rows, m)
        u = np.asarray(batch.u).reshape(rows, m)
        held = self.have[k0:k0 + rows, a]
        if held.any():
            same = (np.array_equal(self.y[k0:k0 + rows, a][held], y[held])
                    and np.array_equal(self.z[k0:k0 + rows, a][held], z[held])
                    and np.array_equal(self.u[k0:k0 + rows, a][held], u[held]))
            if same:
                # the agent resends what the monitor may have missed while its route was gone, under a new
                # sequence number (agent/telemetry.TelemetryStream): the rows held are the same, the others are
                # taken; the same sequence again was refused above
                self.resent_rows += int(held.sum())
            else:
                raise self._refuse(Reject.OVERLAP, f"conflicting telemetry for agent {j} at steps {k0}.."
                                   f"{k0 + rows - 1}: two processes claim its id, or an injector", conflict=not same)
        self.last_seq[j] = batch.seq
        self.y[k0:k0 + rows, a] = y
        self.z[k0:k0 + rows, a] = z
        self.u[k0:k0 + rows, a] = u
        if batch.V is not None:
            self.V[k0:k0 + rows, a] = batch.V
        if batch.gv is not None:
            self.gv[k0:k0 + rows, a] = batch.gv
        self.have[k0:k0 + rows, a] = True
        if scheduled_entry:  # its first rows, checked and kept
            self.membership_log.append(f"agent {j} joined at t = {k0 * h:g} (step {k0}, as scheduled)")
        if k0 == life.first and not np.allclose(y[0], self.z0[a], rtol=1e-12, atol=1e-300):
            self.conflicts.append(f"agent {j} reports y({k0 * h:g}) = {y[0].tolist()} at its entry, the scenario "
                                  f"gives {self.z0[a].tolist()}: it does not run this scenario's initial state")

    def complete_rows(self) -> Rows | None:
        """The steps every expected member has reported since the last call, with their figures, or None."""
        if self.is_async:
            return self._async_rows()
        if self._fixed_network():
            return self._fixed_rows()
        upto = self.done_upto
        n = self.have.shape[0]
        while upto < n and all(self.have[upto, self.index[i]] for i in self.ids if self._expected(i, upto)):
            upto += 1
        if upto == self.done_upto:
            return None
        steps = range(self.done_upto, upto)
        self.done_upto = upto
        err = np.zeros(len(steps))
        drift = np.zeros(len(steps))
        per_agent: dict[int, tuple[list[int], list[np.ndarray]]] = {}
        for r, k in enumerate(steps):
            targets = self.targets_at(k)
            present = [i for i in targets if self.have[k, self.index[i]]]
            if present:
                err[r] = max(float(np.abs(self.y[k, self.index[i]] - targets[i]).max()) for i in present)
            # a departure's flows leave z at the end of its step: no invariant sum in between (the rows still count)
            if not self.open or self._settled(k):
                for comp in (self.components_at(k) if self.open else [self.members_at(k)]):
                    idx = [self.index[i] for i in comp if self.have[k, self.index[i]]]
                    if len(idx) == len(comp) and idx:
                        drift[r] = max(drift[r], float(invariant.drift(self.q[idx], self.z[k, idx], self.z0[idx])))
            for i in present:
                ks, ts = per_agent.setdefault(i, ([], []))
                ks.append(k)
                ts.append(targets[i])
        return Rows(t=np.asarray(steps, dtype=float) * self.spec.h, max_abs_error=err, drift=drift,
                    agents={i: (np.asarray(ks), np.asarray(ts)) for i, (ks, ts) in per_agent.items()})

    def _fixed_network(self) -> bool:
        """The lockstep with every agent in one life over every step (no membership): each row is expected of all."""
        last = self.have.shape[0] - 1
        return not self.open and all(len(lives) == 1 and lives[0].first == 0 and lives[0].last == last
                                     and not lives[0].open_end for lives in self.lives.values())

    def _fixed_rows(self) -> Rows | None:
        """``complete_rows`` of a fixed network, as array operations over the new rows (the loop of the general
        case cost the monitor a core's tenth at 2000 rows/s): the same figures, every agent present in each."""
        a = self.done_upto
        full = self.have[a:].all(axis=1)
        b = a + (len(full) if full.all() else int(np.argmin(full)))
        if b == a:
            return None
        self.done_upto = b
        # the columns are the agents in id order (``index``), the order members_at gives the loop
        err = np.abs(self.y[a:b] - self.target).max(axis=(1, 2))
        drift = invariant.drift(self.q, self.z[a:b], self.z0)
        steps = np.arange(a, b)
        targets = np.tile(self.target, (b - a, 1))
        return Rows(t=steps.astype(float) * self.spec.h, max_abs_error=err, drift=drift,
                    agents={i: (steps, targets) for i in self.ids})

    def _row_at(self, i: int, t: float) -> int:
        """Agent i's row at time t of the grid: its step at t, or the last before it."""
        return min(int(np.floor(t / self.h_of[i] + 1e-9)), self.n_of[i])

    def _async_rows(self) -> Rows | None:
        """Timing async: each agent's rows contiguous from its last handed out; the network's figures at the grid
        times every agent has reached: max_i |y_i - target| and (as ``drift``) the mass in flight, (sum w_i
        z_i(0) - sum w_i z_i) / sum w_i |z_i(0)| (``math.fsum``, signed, the largest channel)."""
        per_agent: dict[int, tuple[np.ndarray, np.ndarray]] = {}
        for i, a in self.index.items():
            col, at = self.have[:, a], self.rows_done[i]
            upto = at
            while upto <= self.n_of[i] and col[upto]:
                upto += 1
            if upto > at:
                per_agent[i] = (np.arange(at, upto), np.tile(self.target, (upto - at, 1)))
                self.rows_done[i] = upto
        g0, g = self.grid_done, self.grid_done
        while g < self.grid_n and all(self._row_at(i, g * self.grid_h) < self.rows_done[i]
                                      or not self._expected(i, self._row_at(i, g * self.grid_h)) for i in self.ids):
            g += 1
        self.grid_done = g
        self.done_upto = min(self.rows_done.values())
        if not per_agent and g == g0:
            return None
        ts = np.arange(g0, g) * self.grid_h
        err, flight = np.zeros(len(ts)), np.zeros(len(ts))
        wz0 = [self.w[n] * self.z0[n] for n in range(len(self.ids))]
        scale = max(math.fsum(abs(float(v[c])) for v in wz0) for c in range(self.m)) or 1.0
        for r, t in enumerate(ts):
            # the members at t (a departure's rows end where they arrived): its survivors' sum is their own
            ks = {n: k for n, i in enumerate(self.ids) if self.have[(k := self._row_at(i, t)), n]}
            if not ks:
                continue
            err[r] = max(float(np.abs(self.y[k, n] - self.target).max()) for n, k in ks.items())
            flight[r] = max((math.fsum([float(wz0[n][c]) for n in ks]
                                       + [-self.w[n] * float(self.z[k, n, c]) for n, k in ks.items()])
                             for c in range(self.m)), key=abs) / scale
        return Rows(t=ts, max_abs_error=err, drift=flight, agents=per_agent)

    def leftover_rows(self) -> dict[int, np.ndarray]:
        """Rows held but never handed out (steps that never completed): logged at the end as they are."""
        if self.is_async:
            return {i: np.flatnonzero(self.have[self.rows_done[i]:, n]) + self.rows_done[i]
                    for i, n in self.index.items() if self.have[self.rows_done[i]:, n].any()}
        return {i: np.flatnonzero(self.have[self.done_upto:, n]) + self.done_upto for i, n in self.index.items()
                if self.have[self.done_upto:, n].any()}

    def expected_rows(self) -> dict[int, int]:
        """Per agent, the rows its lives call for (a departure unannounced: up to what arrived)."""
        out = {}
        for i, lives in self.lives.items():
            last_row = self.last_row(i)
            out[i] = sum(max(0, (min(life.last, last_row) if life.open_end else life.last) - life.first + 1)
                         for life in lives)
        return out

    def rows_per_agent(self) -> dict[int, int]:
        return {i: int(self.have[:, n].sum()) for i, n in self.index.items()}

    def _life_complete(self, i: int, life: Life) -> bool:
        col = self.have[:, self.index[i]]
        last = min(life.last, self.last_row(i)) if life.open_end else life.last
        return last < life.first or bool(col[life.first:last + 1].all())

    def agent_complete(self, i: int) -> bool:
        """Every step of each of its lives is here (up to what arrived, for a departure unannounced)."""
        lives = self.lives[i]
        inside = np.zeros(self.have.shape[0], dtype=bool)
        for life in lives:
            inside[life.first:life.last + 1] = True
        stray = self.have[:, self.index[i]] & ~inside
        return all(self._life_complete(i, life) for life in lives) and not stray.any()

    @property
    def complete(self) -> bool:
        return all(self.agent_complete(i) for i in self.ids)
