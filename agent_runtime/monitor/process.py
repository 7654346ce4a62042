"""The monitor: subscribes to a run's telemetry and events, keeps every step exactly once.

No rerun import here: the monitor hands checked batches to a ``Sink`` (the
Rerun ``Recording`` in ``recording.py``), so the bookkeeping can be read and
tested apart from the viewer.

The monitor is only an observer.  It joins the start barrier from the other
side: it declares its liveliness token ``monitor/<digest>`` only after a
telemetry hello arrived from every agent, and agents do not step before they
see that token, so the recording can hold every step of every agent.

What it believes (see :class:`TelemetryLedger`): exactly one row per
(agent, step).  A batch that overlaps rows already recorded is an agent's
resend when identical and a conflict when not; a batch from a second incarnation of
an agent id, or with a sequence number that does not increase, is refused.
"Complete" means every step of every agent, exactly once, and no conflict;
"clean" that nothing was rejected as well (a refused message means someone
else spoke on the run's keys: the monitor then exits 1, by hand as under
``consensus run``).
The monitor stops when the recording is complete and every agent's token is
gone (its last words come before), or when every agent that is not complete
has finished, failed or left and nothing arrived for a while; it never waits
for a message forever.
"""
from __future__ import annotations

import logging
import time
from collections.abc import Callable
from dataclasses import dataclass
from typing import Protocol

import numpy as np

from agent_runtime.contract import keys, protocol
from agent_runtime.contract.presence import Change, Presence
from agent_runtime.contract.protocol import (Event, EventKind, FaultKind, MonitorStatus, MonitorSummary, Reject,
                                             TelemetryBatch, ids_text, rows_text)
from agent_runtime.contract.run_options import RunOptions
from agent_runtime.contract.zenoh_options import ZenohOptions
from agent_runtime.core.errors import AgentFault, ConsensusError, WireError
from agent_runtime.core.scenario import ScenarioSpec
from agent_runtime.monitor.ledger import TelemetryLedger
from agent_runtime.transport.inbox import Empty, Inbox, InboxKind
from agent_runtime.transport.zenoh_session import open_session

log = logging.getLogger("consensus.monitor")

QUIET_LINGER = 1.0  # s without news, once every unfinished agent is gone, before the monitor gives up
LAST_WORDS = 1.0  # s after an agent's token vanished for its last event to arrive (another route)


def failure_text(err: BaseException) -> str:
    """What stopped the monitor, for its summary: our own errors in their words, anything else with its type."""
    if isinstance(err, (ConsensusError, AgentFault, ConnectionError)):
        return str(err)
    return f"{type(err).__name__}: {err}"


class Sink(Protocol):
    def log_report(self, agent_id: int, report: str) -> None: ...
    def log_graph(self, t: float, nodes, edges, label: str) -> None: ...
    def log_steps(self, agent_id: int, t, y, z, u, V, gamma_v, target=None) -> None: ...
    def log_network(self, t, max_abs_error, sum_drift) -> None: ...
    def log_switch(self, t: float, name: str) -> None: ...
    def log_in_flight(self, t, in_flight) -> None: ...  # timing async only
    def log_event(self, t: float, level: str, text: str) -> None: ...
    def close(self) -> str | None: ...  # what failed (a live viewer that went away), or None


#: builds the sink when the monitor starts, before any agent reports: (target, reports by agent id) -> Sink
SinkFactory = Callable[[np.ndarray, dict[int, str]], Sink]

_LEVEL = {EventKind.FAULT: "error", EventKind.WARNING: "warning", EventKind.REJECTED: "warning",
          EventKind.STOPPED: "warning", EventKind.MONITOR_LOST: "warning"}


@dataclass(frozen=True)
class MonitorConfig:
    """What the monitor process needs besides the scenario."""

    run_id: str
    zenoh: ZenohOptions = ZenohOptions()
    barrier_timeout: float = RunOptions.barrier_timeout  # the run's defaults, stated in run_options.py
    stage_timeout: float = RunOptions.stage_timeout
    summary_path: str | None = None
    role_entries: tuple[tuple[str, str], ...] = ()  # TLS entries of a secure bundle
    #: open membership: a new process on a departed agent's keys is its rejoin (secure, or --allow-insecure-rejoin)
    rejoin: bool = False
    #: the recording made before the start barrier: a live viewer (and the launcher, waiting for its ready file)
    #: must have it before any agent starts.  A file alone is made once the agents step instead, taking the
    #: Rerun import (~0.8 s) off the start's path; it holds the same rows either way (the inbox keeps them).
    recording_first: bool = True

    @classmethod
    def of(cls, opts: RunOptions, *, summary_path: str | None = None,
           role_entries: tuple[tuple[str, str], ...] = (), recording_first: bool = True) -> "MonitorConfig":
        """The monitor's part of a run's shared options."""
        return cls(run_id=opts.run_id, zenoh=opts.zenoh, barrier_timeout=opts.barrier_timeout,
                   stage_timeout=opts.stage_timeout, summary_path=summary_path, role_entries=tuple(role_entries),
                   rejoin=bool(opts.secure) or opts.insecure_rejoin, recording_first=recording_first)


class Monitor:
    def __init__(self, spec: ScenarioSpec, cfg: MonitorConfig, sink_factory: SinkFactory) -> None:
        self.spec = spec
        self.cfg = cfg
        self.env = protocol.Envelope(cfg.run_id, spec.digest)
        self.sink_factory = sink_factory
        self.summary = MonitorSummary(run=cfg.run_id, expected_rows=spec.most_steps + 1,
                                      target=spec.target().tolist())
        self.ledger = TelemetryLedger(spec, rejoin=cfg.rejoin)
        self.inbox = Inbox()
        self.reports: dict[int, str] = {}
        self.presence = Presence(spec.ids, spec.digest)  # what the agents' liveliness tokens say
        self.vanished: dict[int, float] = {}  # agent -> when its liveliness token vanished
        self.said_over: set[int] = set()  # agents that said why they stopped (fault, stop, left)
        self.done: set[int] = set()  # agents that said they are done
        self._heard: set[int] = set()  # agents whose telemetry reached the monitor
        self.sink: Sink | None = None
        self._reported: set[int] = set()  # agents whose design report went to the sink
        self.counted: dict[str, int] = {}
        self._switches = list(spec.schedule.switch_steps(spec.h, spec.n_steps + 1))
        self._members_shown: tuple[int, ...] = tuple(spec.ids)
        self._next_switch = 0  # index into _switches of the next graph to log

    # --- session ---------------------------------------------------------------------
    def _open(self) -> None:
        import zenoh

        self.session = s = open_session(self.cfg.zenoh, self.cfg.role_entries)
        run, env, inbox = self.env.run, self.env, self.inbox
        m, every = self.ledger.m, self.spec.telemetry_every
        ids = frozenset(self.spec.ids)

        def on_telemetry(sample) -> None:
            j = keys.key_agent(str(sample.key_expr))
            if j not in ids:
                return  # not an agent of this scenario: ignored
            try:
                inbox.put_message(j, protocol.decode_telemetry(sample.payload.to_bytes(), env, key_sender=j, m=m,
                                                               max_rows=every))
            except WireError as err:
                inbox.reject(j, err)

        def on_event(sample) -> None:
            j = keys.key_agent(str(sample.key_expr))
            if j not in ids:
                return
            try:
                inbox.put_message(j, protocol.decode_event(sample.payload.to_bytes(), env, key_sender=j))
            except WireError as err:
                inbox.reject(j, err)

        def on_token(sample) -> None:
            tok = keys.parse_token(str(sample.key_expr), run)
            if tok is not None:  # read by the main thread's Presence (ids and digest checked there)
                inbox.put(InboxKind.TOKEN, tok, sample.kind == zenoh.SampleKind.PUT)

        self.tel_sub = s.declare_subscriber(keys.telemetry_all(run), on_telemetry)
        self.ev_sub = s.declare_subscriber(keys.event_all(run), on_event)
        self.tok_sub = s.liveliness().declare_subscriber(keys.tokens_all(run), on_token, history=True)

    # --- what arrives ------------------------------------------------------------------
    def _handle(self, item) -> bool:
        """Apply one inbox item; True if it was news (telemetry or an event)."""
        kind = item[0]
        if kind is InboxKind.MESSAGE:
            msg = item[2]
            if isinstance(msg, Event):
                self._take_event(msg)
            elif msg.is_hello:
                try:
                    self.ledger.pin(msg.sender, msg.incarnation)
                except WireError as err:
                    self._count(err.reason, str(err))
                    return True
                self._heard.add(msg.sender)
            else:  # an agent that already steps has passed the barrier too
                self._heard.add(msg.sender)
                self._take_batch(msg)
            return True
        if kind is InboxKind.TOKEN:
            _, tok, appeared = item
            change = self.presence.update(tok, appeared)
            if appeared and tok.agent in self.vanished and tok.agent in self.presence.alive:
                del self.vanished[tok.agent]  # back after a cut (timing async goes on through one)
            if change is Change.GONE:
                j = tok.agent
                self.vanished.setdefault(j, time.monotonic())
                # a done token means it finished every step: its end is no departure
                if self.ledger.open and j not in self.done and j not in self.presence.finished:
                    self.ledger.departed(j, self.ledger.last_row(j) + 1, "its process ended")
                    self._log_network()
            return False
        if kind is InboxKind.REJECTED:
            _, j, err = item
            log.warning("monitor: rejected a message on the keys of agent %d: %s (further rejections for this "
                        "reason are only counted)", j, err)
        return False

    def _count(self, reason: Reject, text: str) -> None:
        n = self.counted.get(str(reason), 0) + 1
        self.counted[str(reason)] = n
        if n == 1:
            log.warning("monitor: %s (further '%s' refusals are only counted)", text, reason)

    def _take_batch(self, batch: TelemetryBatch) -> None:
        try:
            self.ledger.add(batch)
        except WireError as err:
            self._count(err.reason, str(err))
            return
        self._log_network()

    def _take_event(self, ev: Event) -> None:
        try:  # its incarnation, and the next number on event/<i> (a conflict is named in the summary)
            self.ledger.check_event(ev)
        except WireError as err:
            self._count(err.reason, str(err))
            return
        if ev.kind == EventKind.STARTED and ev.report is not None:
            self.reports[ev.sender] = ev.report
        if ev.kind in (EventKind.FAULT, EventKind.STOPPED) or (ev.kind == EventKind.LEFT and ev.neighbour is None):
            self.said_over.add(ev.sender)
        if ev.kind == EventKind.LEFT and ev.neighbour is None:
            self.ledger.left(ev.sender, ev.step)
        elif ev.kind == EventKind.LEFT and ev.neighbour in self.ledger.index:
            self.ledger.departed(ev.neighbour, ev.step, f"reported by agent {ev.sender}")
            self._log_network()
        if ev.kind == EventKind.DONE:
            self.done.add(ev.sender)
        self._event(ev.t, _LEVEL.get(ev.kind, "info"), ev.text, ev.kind)

    def _event(self, t: float, level: str, text: str, kind: EventKind) -> None:
        self.summary.add_event(f"t={t:g} {kind}: {text.splitlines()[0] if text else ''}")
        self._recording().log_event(t, level, text)

    # --- barrier ----------------------------------------------------------------------
    def _barrier(self) -> None:
        deadline = time.monotonic() + self.cfg.barrier_timeout
        # the lockstep starts without its scheduled joiners; in async every agent is at the barrier (a joiner waits
        # there for its own time), so every hello is needed
        need = {i for i in self.spec.ids
                if not self.ledger.open or self.ledger.is_async or self.spec.window(i)[0] == 0}
        while not need <= self._heard:
            if time.monotonic() > deadline:
                raise AgentFault(f"monitor: start barrier timed out after {self.cfg.barrier_timeout:g} s in run "
                                 f"{self.env.run!r}: no telemetry hello from agents "
                                 f"{ids_text(need - self._heard)}", FaultKind.BARRIER)
            try:
                self._handle(self.inbox.get(0.05))
            except Empty:
                pass
        self.token = self.session.liveliness().declare_token(keys.monitor_key(self.env.run, self.env.digest))
        log.info("monitor: every agent reaches the monitor; declared %s", keys.monitor_key(self.env.run,
                                                                                          self.env.digest))

    # --- the recording ----------------------------------------------------------------
    def _make_sink(self) -> None:
        """The recording: before the barrier for a live viewer (it shows the run from its start), else once the
        agents step (``MonitorConfig.recording_first``)."""
        try:
            self.sink = self.sink_factory(self.ledger.target, dict(self.reports))
        except ConsensusError as err:  # a viewer that cannot take the recording: no agent has started yet
            self.summary.viewer_error = str(err)
            raise
        self._forward_reports()

    def _recording(self) -> Sink:
        """The sink, made now if it is not yet (``MonitorConfig.recording_first``)."""
        if self.sink is None:
            self._make_sink()
        return self.sink

    def _forward_reports(self) -> None:
        """Design reports arrive with the agents' start events, after the recording began: log each once."""
        for i in sorted(set(self.reports) - self._reported):
            self._recording().log_report(i, self.reports[i])
            self._reported.add(i)

    def _log_rows(self, i: int, steps: np.ndarray, targets: np.ndarray | None) -> None:
        led, a = self.ledger, self.ledger.index[i]
        V = led.V[steps, a]
        gv = led.gv[steps, a]
        self._recording().log_steps(i, steps * led.h_of[i], led.y[steps, a], led.z[steps, a], led.u[steps, a],
                                    None if np.isnan(V).all() else V, None if np.isnan(gv).all() else gv,
                                    target=targets)

    def _log_network(self) -> None:
        """Every step all expected members reported: their rows, the network figures, switches, membership."""
        rows = self.ledger.complete_rows()
        upto = self.ledger.done_upto
        while self._next_switch < len(self._switches) and self._switches[self._next_switch][0] < max(upto, 1):
            self._log_switch(*self._switches[self._next_switch])
            self._next_switch += 1
        if rows is None:
            return
        for i, (steps, targets) in sorted(rows.agents.items()):
            # closed membership: every target is the run's average, already its own line
            self._log_rows(i, steps, targets if self.ledger.open else None)
        if self.ledger.open and not self.ledger.is_async:  # async: each agent's rows at its own times
            self._log_membership(rows.t)
        if not len(rows.t):  # timing async: agents' rows, no grid time every agent reached yet
            return
        if self.ledger.is_async:  # the sum differs from its entry value by the mass in flight (docs/async.md)
            self._recording().log_network(rows.t, rows.max_abs_error, -rows.drift)
            self._recording().log_in_flight(rows.t, rows.drift)
        else:
            self._recording().log_network(rows.t, rows.max_abs_error, rows.drift)
        self.summary.max_abs_error_final = float(rows.max_abs_error[-1])
        self.summary.sum_drift_max = max(float(rows.drift.max()), self.summary.sum_drift_max or 0.0)

    def _log_membership(self, t: np.ndarray) -> None:
        """The graph view follows the members: logged again whenever they change."""
        for tk in t:
            k = int(round(tk / self.spec.h))
            members = tuple(self.ledger.members_at(k))
            if members == self._members_shown:
                continue
            self._members_shown = members
            g = self.spec.schedule.union()
            edges = [(e.src, e.dst, e.weight) for e in g.edges if e.src in members and e.dst in members]
            comps = self.ledger.components_at(k)
            label = " | ".join("{" + ", ".join(map(str, c)) + "}" for c in comps)
            self._recording().log_graph(k * self.spec.h, list(members), edges, f"members {label}")

    def _log_switch(self, k: int, mode: int) -> None:
        """The graph becomes ``mode`` at step k: logged when the run gets there, not before."""
        g = self.spec.schedule.modes[mode]
        name = g.name or f"mode {mode}"
        t = k * self.spec.h
        self._recording().log_graph(t, g.nodes, [(e.src, e.dst, e.weight) for e in g.edges], name)
        if self._next_switch > 0:
            previous = self.spec.schedule.modes[self._switches[self._next_switch - 1][1]]
            self._recording().log_switch(t, name)
            self._event(t, "info", f"switch at step {k}: {previous.name or 'previous'} -> {name}", EventKind.SWITCH)

    @property
    def over(self) -> set[int]:
        """Agents that will send nothing more: they said why (fault, stop, left) or their token vanished."""
        return self.said_over | set(self.vanished)

    # --- the loop -------------------------------------------------------------------------
    def _finished(self, quiet_since: float) -> bool:
        quiet = time.monotonic() - quiet_since
        if self.ledger.complete:
            # Every step is in: wait for every agent's last words, which it sends before its session (and its
            # token) goes, and which may come up to LAST_WORDS after the token's end (another route).  Not
            # only for a "done": a forged "done" with a copied incarnation would otherwise end the recording
            # before the real events that contradict it arrive (seen under load: the forgery went unnamed).
            now = time.monotonic()
            silent = {j for j, at in self.vanished.items() if now - at > LAST_WORDS}
            return silent >= set(self.spec.ids) or quiet > self.cfg.stage_timeout
        unfinished = {i for i in self.spec.ids if not self.ledger.agent_complete(i)}
        # An agent that did not say why it is over (its token vanished, or it said it is done) may have sent
        # its last rows and words before its token went: they travel on other keys and may come later (seen
        # at N = 64 under load), so it gets the stage timeout of quiet, not a moment.
        unexplained = unfinished - self.said_over
        if unfinished <= self.over and quiet > (self.cfg.stage_timeout if unexplained else QUIET_LINGER):
            if unexplained:
                log.warning("monitor: agents %s ended without their last rows within %g s: the recording is "
                            "incomplete", sorted(unexplained), self.cfg.stage_timeout)
            return True
        # an agent frozen or cut off while the others left: its neighbours stop within the stage timeout
        return bool(self.over) and quiet > 2 * self.cfg.stage_timeout + QUIET_LINGER

    def run(self) -> MonitorSummary:
        """Record the run; the summary file is written however it ends, with what stopped it (``error``)."""
        try:
            if self.cfg.recording_first:
                self._make_sink()
            self._open()
            self._barrier()
            self._recording()
            quiet_since = time.monotonic()
            while not self._finished(quiet_since):
                try:
                    if self._handle(self.inbox.get(0.05)):
                        quiet_since = time.monotonic()
                except Empty:
                    pass
                self._forward_reports()
        except Exception as err:  # whatever stopped it goes into the summary: the launcher reads it from there
            self.summary.status, self.summary.error = MonitorStatus.FAILED, failure_text(err)
            raise
        finally:
            self._finish()
        return self.summary

    def _finish(self) -> None:
        rows = self.ledger.rows_per_agent()
        s = self.summary
        s.rows = {str(i): n for i, n in rows.items()}
        s.expected = {str(i): n for i, n in self.ledger.expected_rows().items()}
        s.conflicts = list(self.ledger.conflicts)
        rejected = dict(self.inbox.rejected_by_reason())
        for reason, n in self.counted.items():
            rejected[reason] = rejected.get(reason, 0) + n
        s.rejected = rejected
        s.complete = self.ledger.complete and not s.conflicts
        s.clean = s.complete and not s.rejected  # anything refused: someone else spoke on the run's keys
        s.membership = list(self.ledger.membership_log)
        if self.ledger.resent_rows:  # identical rows again: an agent resent after its route to us came back
            log.info("monitor: %d row(s) came again, identical, in resent batches (taken once)",
                     self.ledger.resent_rows)
        if self.ledger.open and not self.ledger.is_async:
            last = min(self.spec.n_steps, max(self.ledger.done_upto - 1, 0))
            targets = self.ledger.targets_at(last)
            s.components = [{"members": comp, "target": targets[comp[0]].tolist(),
                             "max_abs_error": max(float(np.abs(self.ledger.y[last, self.ledger.index[i]]
                                                               - targets[i]).max()) for i in comp)}
                            for comp in self.ledger.components_at(last)]
        if s.status is not MonitorStatus.FAILED:
            s.status = (MonitorStatus.COMPLETE if s.clean else
                        MonitorStatus.REJECTED if s.complete else MonitorStatus.INCOMPLETE)
        if self.sink is None and not self.cfg.recording_first:  # stopped before it: the file exists all the same
            try:
                self._make_sink()
            except ConsensusError:
                pass
        if self.sink is not None:
            t_end = self.spec.n_steps * self.spec.h
            if s.clean:
                self.sink.log_event(t_end, "info", "run complete: every step of every agent recorded exactly once")
            elif s.complete:
                self.sink.log_event(t_end, "warning", f"recording {s.verdict()}")
            else:
                why = f"conflicts: {s.conflicts}" if s.conflicts else f"rows per agent {rows_text({str(i): n for i, n in rows.items()})}"
                self.sink.log_event(t_end, "warning", f"recording incomplete: {why}")
            for i, steps in sorted(self.ledger.leftover_rows().items()):
                self._log_rows(i, steps, None)  # steps that never completed: logged as they are
            self._forward_reports()
            s.viewer_error = self.sink.close() or s.viewer_error
        s.write(self.cfg.summary_path)
        session = getattr(self, "session", None)
        if session is not None:
            try:
                session.close()
            except Exception:
                pass
