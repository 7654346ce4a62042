"""One agent as its own OS process: the orchestrator of the parts in this package.

The agent knows its own plant and design, its in-neighbours and their
weights, and the step h.  It steps with the lockstep kernel
(``core.lockstep.run_lockstep``) through a :class:`ZenohExchange`: per stage
it publishes its stage value of z_i on ``z/<i>`` and takes the same stage of
every in-neighbour of the union graph.  The parts:

=================  ==================================================================
``link``           the Zenoh session, publishers, one ring per in-neighbour, tokens,
                   the watchdog that bounds every wait
``receive``        decode and check what arrives, put it in its slot, count refusals
``streams``        one writer, one counter per key: incarnations, sequence numbers, new lives
``slots``          stage values by (sender, step, stage), each taken once
``presence``       what the liveliness tokens say (``contract/presence.py``, which the
                   monitor and the launcher use too)
``barrier``        the start barrier
``departure``      waiting for a value, and the policy for a neighbour that cannot
                   deliver it: stop, or continue without it
``joining``        open membership: edge lives, departures, the join handshake, leaves
``exchange``       what the kernel sees
``telemetry``      rows and events for the monitor
``ending``         the clean end
``own_design``     this agent's design, by its design process or from the cache
``main``           the process entry: signals, the result file, exit codes
=================  ==================================================================

Faults stop the agent with an ``AgentFault`` whose kind and culprit travel
in the fault event, the abort message to its out-neighbours and the result.
"""
from __future__ import annotations

import logging
import os
import time
from dataclasses import dataclass

import numpy as np

from agent_runtime.agent.barrier import start_barrier
from agent_runtime.agent.departure import ContinueOnDeparture, StopOnDeparture, Waiting
from agent_runtime.agent.ending import finish_done, finish_leave
from agent_runtime.agent.exchange import ZenohExchange
from agent_runtime.agent.joining import Membership
from agent_runtime.agent.link import Link
from agent_runtime.agent.receive import Receiver, Rejections
from agent_runtime.agent.slots import StageSlots
from agent_runtime.agent.state import Phase, Position
from agent_runtime.agent.telemetry import TELEMETRY_KEEP, Backlog, Events, TelemetryStream
from agent_runtime.contract import protocol
from agent_runtime.contract.exit_codes import ExitCode
from agent_runtime.contract.presence import Presence
from agent_runtime.contract.protocol import AgentResult, AgentStatus, EventKind, FaultKind
from agent_runtime.contract.run_options import RunOptions, rejoin_note
from agent_runtime.core.control_law import LocalDynamics
from agent_runtime.core.errors import AgentFault
from agent_runtime.core.lockstep import Member, run_lockstep
from agent_runtime.core.membership import plan_from_scenario
from agent_runtime.core.network import initial_state, member
from agent_runtime.core.scenario import ScenarioSpec
from agent_runtime.system.processes import memory_mb, process_age
from agent_runtime.transport.inbox import Inbox, InboxKind

log = logging.getLogger("consensus.agent")



@dataclass(frozen=True)
class AgentConfig:
    """One agent process: the run's shared options, which agent, where its result goes."""

    run: RunOptions
    agent_id: int
    result: str | None = None
    steps_log: str | None = None  # timing async: where the step log goes (contract/async_log.py)


class Stopped(AgentFault):
    """SIGTERM or SIGINT: the launcher (or the user) stops the run."""


class Agent:
    """The stepping process of agent ``i``: builds its parts, then runs barrier, steps and the clean end."""

    def __init__(self, cfg: AgentConfig, spec: ScenarioSpec, dyn: LocalDynamics, report: str) -> None:
        self.cfg = cfg
        self.opts = opts = cfg.run
        self.spec = spec
        self.dyn = dyn
        self.report = report
        self.i = i = cfg.agent_id
        self.env = protocol.Envelope(opts.run_id, spec.digest)
        union = spec.schedule.union()
        self.union_in = tuple(j for j, _ in union.in_neighbours(i))
        self.union_out = tuple(sorted(e.dst for e in union.edges if e.src == i))
        self.member: Member = member(spec, i, dyn)
        self.switches = dict(spec.schedule.switch_steps(spec.h, spec.n_steps + 1))
        self.window = list(spec.window(i))  # [first, last] steps this agent computes; last may move (a leave)
        self.result = AgentResult(agent=i)
        self.position = Position(spec.h)
        self.inbox = Inbox()  # token changes, stop requests: what is not a stage message
        window = len(spec.agents) + 2
        # lockstep: an agent needs only its neighbours' tokens (and the monitor's); open membership follows all
        self.neighbourhood = frozenset({i, *self.union_in, *self.union_out})
        self.link = Link(opts, self.env, protocol.Origin.new(i), i, self.union_in,
                         ring_depth=4 * window + 64,  # every stage a neighbour can be ahead, and hellos
                         inbox=self.inbox, union={j: tuple(k for k, _ in union.in_neighbours(j)) for j in spec.ids},
                         watch=None if spec.open_membership else self.neighbourhood)
        self.events = Events(self.link.event_writer, self.link.put_event, spec.h)
        self.rejections = Rejections(i, opts.run_id, self.position, self.events)
        self.receiver = Receiver(agent_id=i, env=self.env, m=dyn.m, secure=bool(opts.secure), scenario=opts.scenario,
                                 monitor_wanted=opts.monitor and opts.telemetry, link=self.link, inbox=self.inbox,
                                 slots=StageSlots(self.union_in, window=window, repeats=spec.open_membership),
                                 presence=Presence(spec.ids, spec.digest), position=self.position,
                                 events=self.events, rejections=self.rejections,
                                 rejoin=bool(opts.secure) or opts.insecure_rejoin)
        waiting = dict(agent_id=i, receiver=self.receiver, link=self.link, position=self.position,
                       stage_timeout=opts.stage_timeout, describe_transport=opts.zenoh.describe)
        self.membership: Membership | None = None
        self.telemetry: TelemetryStream | None = None
        self.waiting: Waiting
        if spec.open_membership:
            self.membership = Membership(agent_id=i, n_steps=spec.n_steps, in_neighbours=self.union_in,
                                         book=plan_from_scenario(spec).books[i], window=self.window, link=self.link,
                                         receiver=self.receiver, position=self.position, events=self.events,
                                         stage_timeout=opts.stage_timeout, barrier_timeout=opts.barrier_timeout)
            self.receiver.membership = self.membership
            self.waiting = ContinueOnDeparture(membership=self.membership, **waiting)
        else:
            self.waiting = StopOnDeparture(**waiting)

    @property
    def step(self) -> int:
        return self.position.step

    def _event(self, kind: EventKind, text: str, **fields) -> None:
        self.events.send(kind, self.position.step, text, **fields)

    # --- the phases ----------------------------------------------------------------
    def barrier(self) -> None:
        spec, ms = self.spec, self.membership
        if ms is None:
            # its neighbours: once its out-neighbours are ready (subscribed to it) and its in-neighbours' hellos
            # came, none of its messages of step 0 is lost, and the lockstep holds it to its neighbours' pace
            need = set(self.neighbourhood)
        else:  # open membership: the run starts without its scheduled joiners, who enter at their step
            need = {i for i in spec.ids if spec.window(i)[0] == 0}
        start_barrier(agent_id=self.i, ids=spec.ids, need=need, in_neighbours=self.union_in,
                      out_neighbours=self.union_out, link=self.link,
                      receiver=self.receiver, timeout=self.opts.barrier_timeout,
                      want_monitor=self.opts.monitor and self.opts.telemetry,
                      run_in_progress=(lambda: ms.run_in_progress) if ms is not None else (lambda: False))

    def run_steps(self) -> np.ndarray:
        spec, opts, dyn, ms = self.spec, self.opts, self.dyn, self.membership
        first = self.window[0]
        self.telemetry = tel = (
            TelemetryStream.on_link(self.link, dyn, spec.telemetry_every, spec.n_steps, spec.h, first,
                                    monitor=opts.monitor, backlog=Backlog(TELEMETRY_KEEP), agent_id=self.i)
            if opts.telemetry else None)
        t_start = time.monotonic()
        cpu_start = time.process_time()
        exchange = ZenohExchange(self.i, self.union_in, self.link.z_pub.put, self.link.z_writer,
                                 self.waiting.await_stage, book=ms.book if ms else None, sent=ms.sent if ms else None)
        position, slots = self.position, self.receiver.slots

        def before_step(k: int, mode: int) -> None:
            position.step = k
            if k % 64 == 0:
                slots.forget_before(k)
            if ms is not None:
                ms.before_step(k)
            if opts.realtime:
                delay = t_start + (k - first) * spec.h / opts.realtime - time.monotonic()
                if delay > 0:
                    time.sleep(delay)
            if k == first + 1:
                self.result.launch_to_first_step = process_age()

        def record(k: int, mem: Member, s: np.ndarray, v: np.ndarray) -> None:
            if tel is not None:
                tel.row(k, s, v, final=k == self.window[1])

        extra = {}
        if ms is not None:
            extra = {"links": ms.book, "flows": ms.flows, "windows": {self.i: self.window}}
            if first > 0:  # a joiner: its neighbours' values for its first step must not be too far ahead
                ms.wait_for_the_run(first)
        position.phase = Phase.STEPPING
        final = run_lockstep([self.member], {self.i: initial_state(spec, self.i, dyn)}, h=spec.h,
                             n_steps=spec.n_steps, switches=self.switches, exchange=exchange, record=record,
                             before_step=before_step, **extra)[self.i]
        position.phase = Phase.FINISHED
        elapsed = time.monotonic() - t_start
        self.result.cpu_seconds = time.process_time() - cpu_start
        self.result.rounds = exchange.rounds
        steps = self.window[1] - first + (0 if self.window[1] == spec.n_steps else 1)
        self.result.steps_per_second = steps / elapsed if elapsed > 0 else None
        return final

    def run(self) -> None:
        spec, ms = self.spec, self.membership
        self.link.open()
        try:
            log.info("agent %d: run %r, scenario %s (digest %s), in-neighbours %s, waiting at the start barrier",
                     self.i, self.env.run, self.opts.scenario, self.env.digest, list(self.union_in))
            if ms is not None and (note := rejoin_note(self.opts)):
                log.warning("agent %d: %s", self.i, note)
            self.barrier()
            if ms is not None and ms.run_in_progress:
                ms.join()
            self._event(EventKind.STARTED, f"agent {self.i} started ({self.dyn.controller} feedback)",
                        report=self.report)
            log.info("agent %d: every agent is ready, stepping %d steps of h = %g", self.i, spec.n_steps, spec.h)
            self.result.status = AgentStatus.RUNNING
            self.result.links = self.link.links()  # every neighbour's hello came: the links are up
            self.result.write(self.cfg.result)
            final = self.run_steps()
            self.result.final_state = final.tolist()
            self.result.final_y = self.dyn.output(final).tolist()
            self.result.final_z = self.dyn.abstraction(final).tolist()
            if self.window[1] < spec.n_steps:  # open membership: this agent left the run
                self.position.step = self.window[1] + 1
                self.result.status = AgentStatus.LEFT
                self._event(EventKind.LEFT, f"agent {self.i} left after step {self.window[1]} "
                            f"(t = {self.position.t(self.window[1] + 1):g})")
                neighbours = [o for o in self.union_out if o in self.union_in]
                finish_leave(self.i, self.window[1] + 1, neighbours, ms.book, self.receiver, self.opts.stage_timeout)
            else:
                self.position.step = spec.n_steps
                self.result.status = AgentStatus.DONE
                self._event(EventKind.DONE, f"agent {self.i} done at step {spec.n_steps}")
                finish_done(self.i, self.union_out, self.link, self.receiver, self.opts.stage_timeout)
            if self.telemetry is not None:
                self.telemetry.settle(self.opts.stage_timeout, self.position.step)
            rejected = self.rejections.by_reason()
            if rejected:
                log.warning("agent %d: rejected messages: %s", self.i, rejected)
            log.info("agent %d: done, %d steps, %.0f steps/s", self.i, spec.n_steps,
                     self.result.steps_per_second or 0)
        except AgentFault as fault:
            stopped = isinstance(fault, Stopped)
            self.result.status = AgentStatus.STOPPED if stopped else AgentStatus.FAULT
            self.result.error, self.result.fault, self.result.culprit = str(fault), fault.kind, fault.culprit
            self._event(EventKind.STOPPED if stopped else EventKind.FAULT, str(fault), neighbour=fault.culprit,
                        fault=fault.kind)
            # tell the out-neighbours why, so they name the cause rather than this agent's silence
            self.waiting.send_abort(fault.kind or FaultKind.STOPPED, fault.culprit)
            raise
        finally:
            self.result.step = self.position.step
            self.result.t = self.position.t()
            self.result.rejected = self.rejections.by_reason()
            self.result.conflicts = list(self.receiver.conflicts)
            self.result.rss_mb, self.result.pss_mb = memory_mb()
            if ms is not None:
                self.result.membership = ms.record()
            self.result.write(self.cfg.result)
            self.link.close()

    def stop(self, fault: AgentFault) -> None:
        """Stop from another thread: the stepping thread raises ``fault`` at its next wait."""
        if self.link.session is None:  # not connected yet: nothing to close
            self.result.status, self.result.error, self.result.fault = AgentStatus.STOPPED, str(fault), fault.kind
            self.result.write(self.cfg.result)
            os._exit(ExitCode.INTERRUPTED)
        ms = self.membership
        if ms is not None and self.position.phase is Phase.STEPPING and not ms.leave_signalled:
            ms.leave_signalled = True  # the first signal: leave at a step announced to the neighbours
            self.inbox.put(InboxKind.LEAVE)
            return
        self.inbox.put(InboxKind.STOP, fault)
        self.link.poke()
