"""One agent of a run with timing async: its own clock, its own steps, never waiting for a neighbour.

The pure core (``core/async_flows.AsyncAgent``, derived in docs/async.md) does the mathematics;
this module drives it in real time, as the in-process simulator (``core/async_network.py``) does
in virtual time:

* the start: the lockstep's barrier (``barrier.py``), so t = 0 is common up to its spread;
* step k at the agent's own local time k h_i, its clock running at ``clock_rate(f, i)`` of the
  wall clock times the realtime factor (async always paces): until then it takes what arrives
  (``AsyncReceiver``: the newest of each neighbour is kept by sequence), then takes in, steps,
  writes the step log's entry (``contract/async_log.py``) and only then publishes (``FaultySender``:
  the injected faults are applied there), so every message anyone can use is in the log;
* a neighbour gone before its final message: its own word (an abort, "left") ends the edge at once;
  a vanished token does not by itself (a link cut longer than the Zenoh lease vanishes it too): the
  neighbour is kept until it has also been silent for ``--silence-grace`` wall seconds
  (``core/async_silence.SilenceWatch``); a message or its token coming back within the grace was only
  delay.  Then, with ``on_departure = "continue"`` its edge's terms are dropped (``AsyncAgent.drop``,
  exact by construction); with "stop" the agent stops as in the lockstep;
* the end: at its own t_final the bounded flush (retransmit the final message every h_i to the
  neighbours that have not acknowledged it, acknowledge every final received, settle on news),
  then ``done/<i>`` and acknowledgements until every neighbour is done or gone; what could not be
  flushed is reported with its size (``AsyncAgent.unflushed``).
"""
from __future__ import annotations

import logging
import os
import time
from collections import Counter

from agent_runtime.agent.agent import AgentConfig, Stopped
from agent_runtime.agent.async_receive import AsyncReceiver
from agent_runtime.agent.async_send import FaultySender
from agent_runtime.agent.barrier import start_barrier
from agent_runtime.agent.link import Link
from agent_runtime.agent.receive import Rejections
from agent_runtime.agent.slots import StageSlots
from agent_runtime.agent.state import Phase, Position
from agent_runtime.agent.telemetry import TELEMETRY_KEEP, Backlog, Events, TelemetryStream
from agent_runtime.contract import keys, protocol
from agent_runtime.contract.async_log import AsyncLogWriter
from agent_runtime.contract.async_wire import AckPacket, FlowPacket
from agent_runtime.contract.exit_codes import ExitCode
from agent_runtime.contract.presence import Presence
from agent_runtime.contract.protocol import AgentResult, AgentStatus, EventKind, FaultKind
from agent_runtime.contract.run_options import faults_of
from agent_runtime.core.async_faults import clock_rate
from agent_runtime.core.async_flows import AsyncAgent, AsyncSetup, Receipt
from agent_runtime.core.async_silence import SilenceWatch
from agent_runtime.core.control_law import LocalDynamics
from agent_runtime.core.errors import AgentFault
from agent_runtime.core.scenario import ScenarioSpec
from agent_runtime.system.processes import memory_mb, process_age
from agent_runtime.transport.inbox import Inbox, InboxKind

log = logging.getLogger("consensus.agent")

IDLE_SLICE = 0.05  # s: the longest single wait between looks at the rings (tokens and stops wake it at once)
RING_DEPTH = 256  # per neighbour: the ring drops the oldest when full, and only the newest is ever used


class AsyncAgentProcess:
    """The asynchronous agent ``i``: barrier, paced steps, flush, result (the same surface as ``Agent``)."""

    def __init__(self, cfg: AgentConfig, spec: ScenarioSpec, dyn: LocalDynamics, report: str) -> None:
        self.cfg = cfg
        self.opts = opts = cfg.run
        self.spec = spec
        self.dyn = dyn
        self.report = report
        self.i = i = cfg.agent_id
        self.faults = faults_of(opts, spec.ids)
        self.speed = opts.realtime or 1.0
        self.rate = clock_rate(self.faults, i)
        g = spec.schedule.modes[spec.schedule.used_modes[0]]
        self.neighbours = tuple(j for j, _ in g.in_neighbours(i))
        self._neighbour_set = frozenset(self.neighbours)
        self.env = protocol.Envelope(opts.run_id, spec.digest)
        origin = protocol.Origin.new(i)
        self.h = spec.h_of(i)
        self.first, self.last = spec.async_window(i)  # its scheduled join and leave, on its own clock
        self.setup = AsyncSetup(id=i, dynamics=dyn, weight=spec.weight(i), h=self.h, n_steps=spec.n_steps_of(i),
                                neighbours=tuple(g.in_neighbours(i)), incarnation=origin.incarnation,
                                first=self.first)
        a = spec.agent(i)
        self.agent = AsyncAgent(self.setup, dyn.initial_state(a.x0, a.xi0))
        self.result = AgentResult(agent=i)
        self.position = Position(self.h)
        self.inbox = Inbox()
        self.link = Link(opts, self.env, origin, i, self.neighbours, ring_depth=RING_DEPTH, inbox=self.inbox,
                         union={j: tuple(k for k, _ in g.in_neighbours(j)) for j in spec.ids}, block_z=False)
        self.events = Events(self.link.event_writer, self.link.put_event, self.h)
        self.rejections = Rejections(i, opts.run_id, self.position, self.events)
        self.receiver = AsyncReceiver(
            neighbours_of={j: tuple(k for k, _ in g.in_neighbours(j)) for j in self.neighbours},
            h_of={j: spec.h_of(j) for j in self.neighbours},
            agent_id=i, env=self.env, m=dyn.m, secure=bool(opts.secure), scenario=opts.scenario,
            monitor_wanted=opts.monitor and opts.telemetry, link=self.link, inbox=self.inbox,
            slots=StageSlots(self.neighbours, window=4), presence=Presence(spec.ids, spec.digest),
            position=self.position, events=self.events, rejections=self.rejections)
        self.receiver.on_flow = self._on_flow
        self.receiver.on_ack = self._on_ack
        self.sender: FaultySender | None = None
        self.steps_log: AsyncLogWriter | None = None
        self.received: Counter[str] = Counter()  # what became of the flow messages that arrived (Receipt names)
        self.dropped: list[int] = []
        self._handled: set[int] = set()  # neighbours whose departure was acted on
        self.silence = SilenceWatch(opts.silence_grace, self.neighbours, time.monotonic())  # reset at the start
        self.backlog = Backlog(TELEMETRY_KEEP)
        self._t0 = 0.0
        self.late = 0.0  # wall s: the most a step came after its time on the agent's clock
        self.late_at = 0  # at which step

    @property
    def step(self) -> int:
        return self.agent.k

    # --- the clock -------------------------------------------------------------------------
    def _wall(self, local: float) -> float:
        return self._t0 + local / (self.rate * self.speed)

    def _local_now(self) -> float:
        return (time.monotonic() - self._t0) * self.rate * self.speed

    def _idle_until(self, due: float) -> None:
        """Take what arrives until the wall time ``due``; never block on a neighbour."""
        receiver = self.receiver
        while (left := due - time.monotonic()) > 0:
            receiver.wait_any(min(left, IDLE_SLICE))
        receiver.pump()

    # --- what arrives ----------------------------------------------------------------------
    def _on_flow(self, j: int, packet: FlowPacket) -> None:
        msg, agent = packet.message, self.agent
        receipt = agent.receive(msg)
        if receipt is not Receipt.CONFLICT:
            self.silence.heard(j, time.monotonic())
        self.received[receipt.name.lower()] += 1
        if receipt is Receipt.CONFLICT:
            text = agent.conflict_text(msg)
            self.receiver.conflicts.append(text)
            raise AgentFault(text, FaultKind.CONFLICT, j)
        if msg.final and receipt in (Receipt.NEW, Receipt.DUPLICATE):
            self.sender.ack(agent.ack_of(msg), self._local_now())

    def _on_ack(self, j: int, packet: AckPacket) -> None:
        self.silence.heard(j, time.monotonic())
        self.received["acks" if self.agent.receive_ack(packet.ack) else "acks for another life"] += 1

    def _departures(self) -> None:
        """Act on neighbours gone before their final message: drop their edges, or stop (the policy).

        An abort is the neighbour's own word: acted on at once.  A vanished token only starts the watch:
        the neighbour departs when it has been silent for the grace as well (``SilenceWatch``).
        """
        r, agent, watch = self.receiver, self.agent, self.silence
        for j, abort in list(r.aborted.items()):
            if j not in self._handled:
                self._handled.add(j)
                watch.forget(j, time.monotonic())
                self._depart(j, f"it left at its step {abort.step}" if abort.fault == FaultKind.LEFT else
                             f"it stopped ({abort.fault}"
                             + (f" because of agent {abort.culprit})" if abort.culprit is not None else ")"),
                             FaultKind.ABORTED)
        for j in [j for j in r.gone_at if j in self._neighbour_set]:  # any agent's token: only neighbours matter
            if j in self._handled:
                continue
            held = agent.inbox.get(j)
            if (held is not None and held.final) or j in r.presence.finished:  # it finished: nothing left it
                self._handled.add(j)
                watch.forget(j)
                continue
            if j in r.presence.alive:  # its token came back (a cut shorter than the grace): only delay
                watch.token_gone(j, r.gone_at.pop(j))  # both changes may come in one look (the router's late word)
                watch.token_back(j)
                log.info("agent %d: neighbour %d's token is back after %.1f s of silence", self.i, j,
                         watch.silent_for(j, time.monotonic()))
                continue
            watch.token_gone(j, r.gone_at[j])
        now = time.monotonic()
        for j in watch.expired(now):
            silent = watch.silent_for(j, now)
            if r.still_gone(j):
                self._handled.add(j)
                watch.forget(j, now)
                self._depart(j, f"its liveliness token vanished and it has been silent for {silent:.1f} s, "
                             f"beyond the silence grace of {watch.grace:g} s, before its final message",
                             FaultKind.DIED)
            else:  # a liveliness query finds it after all: keep it (still_gone put its token back)
                watch.token_back(j)

    def _depart(self, j: int, why: str, kind: FaultKind) -> None:
        agent = self.agent
        if not self.spec.open_membership:
            raise AgentFault(f"agent {self.i}: neighbour agent {j} is gone at its t = {agent.k * self.h:g}: {why}; "
                             'stopping (on_departure = "stop")', kind, j)
        agent.drop(j)
        self.dropped.append(j)
        text = f"agent {self.i} dropped neighbour {j} at t = {agent.k * self.h:g} (step {agent.k}): {why}"
        log.warning("%s", text)
        self.events.send(EventKind.WARNING, agent.k, text, neighbour=j)
        if agent.stopped:  # its z changed after its last step: a settle records it
            self._settle()

    def _settle(self) -> None:
        used = self.agent.settle()
        if self.steps_log is not None:
            self.steps_log.settle(used, self.agent.z)

    # --- the phases ------------------------------------------------------------------------
    def _steps(self, tel: TelemetryStream | None) -> None:
        agent, sender, steps_log, h = self.agent, self.sender, self.steps_log, self.h
        n = self.setup.n_steps
        def row(k: int) -> None:
            if tel is not None:
                tel.row(k, agent.s, agent.consensus_input(), final=k == n or k == self.last)

        if self.first:  # a scheduled joiner: nothing of it exists for the others before its own time first h
            log.info("agent %d: joins at its t = %g (step %d)", self.i, self.first * h, self.first)
            while time.monotonic() < (due := self._wall(self.first * h)):
                self._idle_until(min(due, time.monotonic() + 1.0))
                self._departures()
        if steps_log is not None:
            steps_log.initial(agent.s)
        sender.flow(agent.message, self.first * h)
        row(self.first)
        started = time.monotonic()
        cpu = time.process_time()
        late = 0.0
        while not agent.stopped and agent.k < self.last:
            due = self._wall((agent.k + 1) * h)
            self._idle_until(due)
            if time.monotonic() - due > late:  # behind its own clock: the machine cannot keep the pace
                late, self.late_at = time.monotonic() - due, agent.k + 1
            self._departures()
            msg = agent.step()
            if steps_log is not None:
                steps_log.step(agent.record.steps[-1], agent.s)  # before the message: anyone's input is logged
            sender.flow(msg, msg.t)
            row(agent.k)
            if agent.k == self.first + 1:
                self.result.launch_to_first_step = process_age()
        elapsed = time.monotonic() - started
        self.result.cpu_seconds = time.process_time() - cpu
        self.result.steps_per_second = (agent.k - self.first) / elapsed if elapsed > 0 else None
        self.late = late

    def _flush(self) -> None:
        """Until every neighbour holds our final and we hold theirs, or the flush timeout of our clock."""
        agent, h = self.agent, self.h
        tick = self.setup.n_steps * h
        end = tick + self.faults.flush_timeout
        while True:
            tick += h
            self._idle_until(self._wall(tick))
            self._departures()
            if agent.has_news():
                self._settle()
            if agent.flushed() or tick >= end - 1e-12:
                return
            waiting = [j for j in self.neighbours if agent.acked.get(j, -1) < agent.k and j not in agent.gone]
            if waiting:
                self.sender.flow(agent.message, tick, waiting)

    def _linger(self) -> None:
        """``done/<i>``, then acknowledge finals until every neighbour is done or gone (the same bound)."""
        self.link.declare_token(keys.done_key(self.env.run, self.i))
        p = self.receiver.presence
        end = self._wall(self.setup.n_steps * self.h + 2 * self.faults.flush_timeout)
        while set(self.neighbours) - p.done - p.gone - set(self.agent.gone) and time.monotonic() < end:
            self.receiver.wait_any(IDLE_SLICE)
            if self.agent.has_news():
                self._settle()

    def _leave(self) -> None:
        """Its scheduled ``leave_at``: say so on ``z/<i>`` (its neighbours drop the edge's terms at once, exact by
        construction) and to the monitor; what it published up to here stays good."""
        agent = self.agent
        text = f"agent {self.i} left at its t = {agent.k * self.h:g} (step {agent.k}), as scheduled"
        self.link.put_z(self.link.z_writer.abort(agent.k, FaultKind.LEFT, None))
        self.result.status = AgentStatus.LEFT
        self.events.send(EventKind.LEFT, agent.k, text)
        log.info("%s", text)

    def run(self) -> None:
        spec, opts, agent = self.spec, self.opts, self.agent
        self.link.open()
        try:
            if self.cfg.steps_log:
                self.steps_log = AsyncLogWriter(self.cfg.steps_log, self.i, self.setup.incarnation, self.dyn.size,
                                                self.dyn.m)
            log.info("agent %d: run %r (timing async, h = %g, %d steps, clock rate %.6f, %s), neighbours %s",
                     self.i, self.env.run, self.h, self.setup.n_steps, self.rate, self.faults.describe(),
                     list(self.neighbours))
            start_barrier(agent_id=self.i, ids=spec.ids, need=set(spec.ids), in_neighbours=self.neighbours,
                          out_neighbours=self.neighbours,  # undirected: the same
                          link=self.link, receiver=self.receiver, timeout=opts.barrier_timeout,
                          want_monitor=opts.monitor and opts.telemetry)
            self._t0 = time.monotonic()
            self.silence = SilenceWatch(opts.silence_grace, self.neighbours, self._t0)  # silences count from t = 0
            self.position.phase = Phase.STEPPING
            self.sender = FaultySender(self.i, self.neighbours, self.faults, self.link.z_writer, self.link.put_z,
                                       self.speed)
            self.events.send(EventKind.STARTED, 0, f"agent {self.i} started ({self.dyn.controller} feedback, "
                             f"timing async, h = {self.h:g})", report=self.report)
            self.result.status = AgentStatus.RUNNING
            self.result.links = self.link.links()  # every neighbour's hello came: the links are up
            self.result.write(self.cfg.result)
            tel = (TelemetryStream.on_link(self.link, self.dyn, spec.telemetry_every, self.setup.n_steps, self.h,
                                           self.first, monitor=opts.monitor, backlog=self.backlog, agent_id=self.i)
                   if opts.telemetry else None)
            self._steps(tel)
            self.position.phase = Phase.FINISHED
            if agent.k < self.setup.n_steps:  # a scheduled leave: no flush, its neighbours drop its edges
                self._leave()
                if tel is not None:
                    tel.settle(opts.stage_timeout, agent.k)
                return
            self._flush()
            self._linger()
            if tel is not None:
                tel.settle(opts.stage_timeout, agent.k)
            self.result.status = AgentStatus.DONE
            c = self.sender.counts
            self.events.send(EventKind.DONE, agent.k, f"agent {self.i} done at step {agent.k} (t = {agent.k * self.h:g}"
                             f"): sent {c['sent']} copies, {c['lost']} lost, {c['delayed']} delayed, "
                             f"{c['retransmitted']} in the flush; received {self.received['new']} new, "
                             f"{self.received['superseded']} superseded"
                             + ("" if agent.flushed() else f"; NOT FLUSHED {agent.unflushed()}"))
        except AgentFault as fault:
            stopped = isinstance(fault, Stopped)
            self.result.status = AgentStatus.STOPPED if stopped else AgentStatus.FAULT
            self.result.error, self.result.fault, self.result.culprit = str(fault), fault.kind, fault.culprit
            self.events.send(EventKind.STOPPED if stopped else EventKind.FAULT, agent.k, str(fault),
                             neighbour=fault.culprit, fault=fault.kind)
            try:
                self.link.put_z(self.link.z_writer.abort(agent.k, fault.kind or FaultKind.STOPPED, fault.culprit))
            except Exception:
                pass
            raise
        finally:
            left = self.sender.drain(self.faults.delay_ms[1] / 1000.0 / self.speed + 0.5) if self.sender else 0
            if self.steps_log is not None:
                self.steps_log.close()
            self._fill_result(left)
            self.result.write(self.cfg.result)
            self.link.close()

    def _fill_result(self, undelivered: int) -> None:
        agent, r = self.agent, self.result
        r.step = agent.k
        r.t = agent.k * self.h
        r.final_state = agent.s.tolist()
        r.final_y = self.dyn.output(agent.s).tolist()
        r.final_z = list(agent.z)
        r.rejected = self.rejections.by_reason()
        r.conflicts = list(self.receiver.conflicts)
        r.rss_mb, r.pss_mb = memory_mb()
        counters = Counter(self.sender.counts if self.sender else {})
        counters.update(self.received)
        counters.update(self.receiver.counts)
        counters["undelivered"] = undelivered
        if self.backlog.resends:
            counters["telemetry resent"] = self.backlog.resent
        r.asynchronous = {
            "h": self.h, "steps": agent.k, "n_steps": self.setup.n_steps, "rate": self.rate,
            "late_s": self.late, "late_at": self.late_at,
            "incarnation": self.setup.incarnation, "flushed": agent.flushed(),
            "unflushed": {str(j): size for j, size in agent.unflushed().items()}, "dropped": list(self.dropped),
            "silence": self.silence.summary(time.monotonic()),
            "counters": dict(counters),
            "links": {str(j): dict(c) for j, c in (self.sender.per_link.items() if self.sender else ())}}

    def stop(self, fault: AgentFault) -> None:
        """From the signal thread: the stepping thread raises ``fault`` at its next look at the inbox."""
        if self.link.session is None:
            self.result.status, self.result.error, self.result.fault = AgentStatus.STOPPED, str(fault), fault.kind
            self.result.write(self.cfg.result)
            os._exit(ExitCode.INTERRUPTED)
        self.inbox.put(InboxKind.STOP, fault)

