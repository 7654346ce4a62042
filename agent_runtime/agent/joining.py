"""Open membership on the agent's side (docs/membership.md): edge lives, departures, joins, leaves.

Used only with ``on_departure = "continue"``.  The agent keeps an
``EdgeBook`` of its in-edges (which lives when), the flows the kernel
integrates per edge, and its own window of steps.  This module owns:

* departures: an in-neighbour gone from (step, stage) on ends its edge
  there (its flow leaves z_i at the end of that step);
* the join handshake: a joiner's ``join`` gets an ``offer`` of a step far
  enough ahead; the joiner ``answer``s (accepts or declines) and both ends
  start the edge at stage 0 of that step; a decline gets a new offer;
* a scheduled joiner waiting for the run to come near its first step;
* a leave on request (SIGTERM, ``consensus leave``): the last step is
  announced ``LEAVE_AHEAD`` steps ahead;
* which stage messages are this agent's business now (``expects``);
* the repeats of this step's values and the wait notices that keep the
  lockstep going while members come and go.
"""
from __future__ import annotations

import logging
import time
from collections.abc import Sequence

from agent_runtime.agent.link import Link
from agent_runtime.agent.receive import Receiver
from agent_runtime.agent.state import Phase, Position
from agent_runtime.agent.telemetry import Events
from agent_runtime.contract.protocol import HELLO_STEP, EventKind, FaultKind, MemberKind, MemberMessage, StageMessage
from agent_runtime.core.errors import AgentFault
from agent_runtime.core.membership import EdgeBook

log = logging.getLogger("consensus.agent")

OFFER_AHEAD = 25  # steps ahead of its own at which a member offers a joiner an edge
LEAVE_AHEAD = 2  # steps ahead at which an agent told to leave announces its last one
JOIN_PERIOD = 0.1  # s between a joiner's requests
JOIN_READ = 0.002  # s between a joiner's reads of its rings while it waits for an offer


class Membership:
    """One agent's open-membership bookkeeping and handshakes."""

    def __init__(self, *, agent_id: int, n_steps: int, in_neighbours: Sequence[int], book: EdgeBook,
                 window: list, link: Link, receiver: Receiver, position: Position, events: Events,
                 stage_timeout: float, barrier_timeout: float) -> None:
        self.i = agent_id
        self.n_steps = n_steps
        self.in_neighbours = tuple(in_neighbours)
        self.book = book
        self.window = window  # [first, last] steps this agent computes; last may move (a leave)
        self.flows: dict[int, dict[int, object]] = {}
        self.link = link
        self.receiver = receiver
        self.position = position
        self.events = events
        self.stage_timeout = stage_timeout
        self.barrier_timeout = barrier_timeout
        self.offers: dict[int, int] = {}  # joiner -> the step this agent offered it
        self.answers: dict[tuple[int, int], bool] = {}  # (neighbour, offered step) -> accepted
        self.leave_requested = False
        self.leave_signalled = False
        self.run_in_progress = False  # seen at the barrier: the others already step (this one joins)
        self.run_step = 0  # the latest step seen from a neighbour while at the barrier
        self.joined_late = False
        self.sent: list[tuple[int, int, list[float]]] = []  # the stage values published in the current step
        self.held_up: dict[int, float] = {}  # in-neighbour -> when it last said it waits for its own

    # --- what arrives ----------------------------------------------------------------
    def expects(self, j: int, msg: StageMessage) -> bool:
        """Is a stage message of j one this agent can use now (or soon)? Others are ignored, not counted."""
        phase = self.position.phase
        window = self.receiver.slots.window
        if msg.is_hello:  # only the barrier needs hellos; a restarted neighbour's must not conflict
            return phase is Phase.BARRIER
        if phase is Phase.BARRIER or phase is Phase.WAITING:
            self.run_step = max(self.run_step, msg.step)
            if phase is Phase.BARRIER and msg.step > window:
                self.run_in_progress = True  # the others already step: this agent must join
                return False
            if phase is Phase.WAITING and msg.step < self.window[0]:
                return False  # before its first step: not this joiner's business
        if j in self.offers and msg.step >= self.offers[j]:
            return True  # a joiner's first values, ahead of the step its edge starts at
        return self.book.is_open(j, self.position.step) and msg.step >= self.position.step - window

    def on_message(self, j: int, msg: MemberMessage) -> None:
        step = self.position.step
        stepping = self.position.phase is Phase.STEPPING
        if msg.kind is MemberKind.DROP and msg.target == self.i:
            lives = self.book.lives.get(j, [])
            # not a drop of an earlier life of ours, nor one from a neighbour whose edge this agent has ended
            # (it is no member here now: each end takes the edge's whole flow out, the sums stay exact)
            ended = bool(lives) and lives[-1].end is not None and lives[-1].end[0] <= step
            if lives and lives[-1].start <= (msg.step, msg.stage) and not ended:
                raise AgentFault(f"agent {self.i}: dropped by agent {j} at step {msg.step} stage {msg.stage} "
                                 "(it found this agent silent); leaving the run", FaultKind.DROPPED, j)
        elif (msg.kind is MemberKind.JOIN and stepping and j in self.in_neighbours
              and not self.book.is_open(j, step)):
            if j not in self.offers:
                self.offer(j)
        elif msg.kind is MemberKind.OFFER and msg.target == self.i:
            ok = (msg.step <= self.n_steps and not self.book.is_open(j, step)
                  and (self.window[0] is None or msg.step >= self.window[0]) and (not stepping or step < msg.step))
            if ok:
                if self.window[0] is None:
                    self.window[0] = msg.step
                self.book.start(j, msg.step)
            self.link.put_z(self.link.z_writer.member(MemberKind.ANSWER, msg.step, j, stage=1 if ok else 0))
        elif msg.kind is MemberKind.WAIT:
            self.held_up[j] = time.monotonic()  # j is blocked on its own in-neighbour: not silent itself
        elif msg.kind is MemberKind.ANSWER and msg.target == self.i:
            self.answers[(j, msg.step)] = msg.accepted

    # --- departures ------------------------------------------------------------------
    def depart(self, j: int, step: int, stage: int, why: str) -> None:
        """In-neighbour j is gone from (step, stage) on: its flow leaves z_i at the end of that step."""
        if not self.book.end(j, step, stage):
            return
        self.receiver.gone_at.pop(j, None)
        text = (f"agent {self.i}: in-neighbour agent {j} left at step {step} stage {stage} "
                f"(t = {self.position.t(step):g}): {why}; its flow is subtracted at the end of step {step} and "
                "the run goes on")
        log.info("%s", text)
        self.events.send(EventKind.LEFT, step, text, neighbour=j)  # the step it left at, not this agent's

    def drop(self, j: int, step: int, stage: int) -> None:
        """j was silent for the stage timeout: tell it so (a slow neighbour must not go on with us), end its edge."""
        self.link.put_z(self.link.z_writer.member(MemberKind.DROP, step, j, stage=stage))
        self.depart(j, step, stage, f"silent for {self.stage_timeout:g} s: dropped")

    def notify_waiting(self, j: int, step: int, stage: int) -> None:
        """Tell the out-neighbours that this agent waits for j's (step, stage): they hold off dropping it."""
        self.link.put_z(self.link.z_writer.member(MemberKind.WAIT, step, j, stage=stage))

    def repeat_sent(self) -> None:
        """Publish again the values of this step sent so far: a joiner that subscribed late gets them."""
        for sent in self.sent:
            self.link.put_z(self.link.z_writer.stage(*sent))

    # --- before each step ------------------------------------------------------------
    def before_step(self, k: int) -> None:
        self.read_idle_rings(k)
        if self.leave_requested:
            self.leave_now(k)
        if self.offers:
            self.settle_offers(k)

    def read_idle_rings(self, k: int) -> None:
        """The keys of in-neighbours that are not live now (departed, not yet joined): nobody blocks on them,
        so their join requests and early values are taken here, once per step."""
        for j in self.in_neighbours:
            if not self.book.live(self.i, j, k, 0):
                self.receiver.read_idle(j)

    def leave_now(self, k: int) -> None:
        """SIGTERM or `consensus leave` with open membership: announce the last step, leave after it."""
        self.leave_requested = False
        leave = min(k + LEAVE_AHEAD, self.n_steps)
        if leave <= self.window[0] or leave - 1 >= self.window[1]:
            return
        self.window[1] = leave - 1
        self.link.put_z(self.link.z_writer.abort(leave, FaultKind.LEFT, None))
        log.info("agent %d: leaving: step %d is this agent's last", self.i, leave - 1)

    def offer(self, j: int) -> None:
        """Offer joiner j an edge from a step far enough ahead of this agent's own (if the run lasts that long)."""
        start = max(self.position.step, self.window[0]) + OFFER_AHEAD
        if start <= self.window[1]:
            self.offers[j] = start
            self.link.put_z(self.link.z_writer.member(MemberKind.OFFER, start, j))
            log.info("agent %d: agent %d wants to join: offered an edge from step %d", self.i, j, start)

    def settle_offers(self, k: int) -> None:
        """At the step this agent offered a joiner, wait for its answer: the edge starts on both ends, or not."""
        for joiner, start in list(self.offers.items()):
            if start != k:
                continue
            deadline = time.monotonic() + self.stage_timeout
            while (joiner, start) not in self.answers and time.monotonic() < deadline:
                self.receiver.wait_on(joiner, deadline - time.monotonic())  # its answer comes on its key
            del self.offers[joiner]
            answer = self.answers.pop((joiner, start), None)
            if answer:
                self.book.start(joiner, start)
                text = (f"agent {self.i}: agent {joiner} joined: their edge starts at step {start} "
                        f"(t = {self.position.t(start):g})")
                log.info("%s", text)
                self.events.send(EventKind.JOINED, self.position.step, text, neighbour=joiner)
            elif answer is False:  # declined: it entered later than this step (another neighbour's offer came first)
                self.offer(joiner)

    # --- entering --------------------------------------------------------------------
    def wait_for_the_run(self, first: int) -> None:
        """A scheduled joiner: start only when the neighbours are near its first step (its values must not be
        so far ahead that they would be refused); give up if the run makes no progress for a stage timeout."""
        self.position.phase = Phase.WAITING
        self.position.step = first  # the neighbours' values for its first steps are kept against it, not refused
        self.run_step = max(self.run_step, 0)
        progress_at, seen = time.monotonic(), self.run_step
        patience = self.stage_timeout + self.barrier_timeout
        log.info("agent %d: scheduled to join at step %d: waiting for the run to come near it", self.i, first)
        while self.run_step < first - self.receiver.slots.window // 2:
            self.receiver.wait_any(0.05)
            if self.run_step > seen:
                progress_at, seen = time.monotonic(), self.run_step
            elif time.monotonic() - progress_at > patience:
                raise AgentFault(f"agent {self.i}: waiting to join at step {first}, the run made no progress "
                                 f"for {patience:g} s (last step seen {self.run_step})", FaultKind.SILENT)
        log.info("agent %d: the run is at step %d: joining at step %d", self.i, self.run_step, first)
        self.position.step = first

    def join(self) -> None:
        """Join a run in progress: ask the neighbours, take the first offered step, start there."""
        scheduled = self.window[0]
        if scheduled > self.run_step + OFFER_AHEAD:  # a scheduled joiner in time: it enters as planned
            log.info("agent %d: the run is at step %d: joining at its scheduled step %d", self.i, self.run_step,
                     scheduled)
            return  # the stepping waits for the run to come near that step
        self.joined_late = True
        self.window[0] = None
        self.book.lives.clear()  # its scheduled edges are gone by now: each one starts where it is offered
        deadline = time.monotonic() + self.barrier_timeout
        log.info("agent %d: the run is in progress: asking its neighbours %s to join", self.i,
                 list(self.in_neighbours))
        ask_at = 0.0
        while self.window[0] is None:
            if (now := time.monotonic()) >= ask_at:
                self.link.put_z(self.link.z_writer.member(MemberKind.JOIN, HELLO_STEP, self.i))
                ask_at = now + JOIN_PERIOD
            # the neighbours step meanwhile: their stage values fill this agent's rings, which drop the oldest,
            # so an offer among them must be read within a few of their steps (read every 0.1 s, the offer was
            # pushed out in about half the rejoins at 200 steps/s, and the offerer waited a stage timeout)
            self.receiver.wait_any(JOIN_READ)
            if time.monotonic() > deadline:
                raise AgentFault(f"agent {self.i}: no neighbour offered to let it join within "
                                 f"{self.barrier_timeout:g} s in run {self.link.env.run!r}", FaultKind.BARRIER)
        self.position.step = self.window[0]

    def record(self) -> dict:
        """For the result file: the steps computed and every in-edge's lives."""
        return {"first": self.window[0], "last": self.window[1], "joined": self.joined_late,
                "edges": self.book.records()}
