"""Waiting for an in-neighbour's stage value, and what a neighbour that cannot deliver it means.

The common case is one blocking wait on the neighbour's ring
(:meth:`Waiting.await_stage`).  When the value does not come, the slow path
checks, in order, what can explain it: the neighbour stopped and said why
(an abort), its liveliness token vanished (re-checked with a liveliness
query before blame), or it was silent for the stage timeout (then: is this
agent itself cut off from the router?).  What that explanation leads to is
the scenario's departure policy:

* :class:`StopOnDeparture` (``on_departure = "stop"``, the default): the
  agent stops with a fault naming the neighbour (and, for a silent one, first
  tells its own out-neighbours and gives the culprit a moment to say whom it
  was waiting for; a key flooded with junk is named as such);
* :class:`ContinueOnDeparture` (``"continue"``, docs/membership.md): the edge
  ends at this stage and the run goes on; a silent neighbour is dropped and
  told so.  While it waits it repeats this step's values (a joiner that
  subscribed late gets them) and tells its out-neighbours it is held up, so a
  chain of waits drops only the silent agent at its head.
"""
from __future__ import annotations

import time
from collections.abc import Callable

from agent_runtime.agent.joining import Membership
from agent_runtime.agent.link import Link
from agent_runtime.agent.receive import Receiver
from agent_runtime.agent.state import Position
from agent_runtime.contract import keys
from agent_runtime.contract.protocol import AbortMessage, FaultKind
from agent_runtime.core.errors import AgentFault

DEATH_GRACE = 0.5  # s to drain what a departed neighbour sent before it counts as dead
ABORT_GRACE = 0.5  # s for a silent in-neighbour's abort to arrive: it may be stuck behind the real culprit
RESEND_PERIOD = 0.5  # s between repeats of this agent's last stage value while it waits (open membership)


def _cause(a: AbortMessage) -> str:
    return f" because of agent {a.culprit}" if a.culprit is not None else ""


class Waiting:
    """What both policies share: the fast path, the checks, the cut-off test."""

    first_wait: float  # how long the common case blocks before the slow path looks around

    def __init__(self, *, agent_id: int, receiver: Receiver, link: Link, position: Position, stage_timeout: float,
                 describe_transport: Callable[[], str]) -> None:
        self.i = agent_id
        self.receiver = receiver
        self.values = receiver.slots.values
        self.link = link
        self.position = position
        self.stage_timeout = stage_timeout
        self.describe_transport = describe_transport

    def await_stage(self, j: int, step: int, stage: int) -> tuple[float, ...] | None:
        """The stage value of in-neighbour j, or None when its edge ended; raises the fault that stops the agent."""
        value = self.values[j].get((step, stage))
        if value is not None:
            return value
        started = time.monotonic()
        r = self.receiver
        if not r.aborted and not r.gone_at:  # the common case: j's next message is the one
            r.wait_on(j, self.first_wait)
            value = self.values[j].get((step, stage))
            if value is not None:
                return value
        return self.await_slow(j, step, stage, started)

    def await_slow(self, j: int, step: int, stage: int, started: float) -> tuple[float, ...] | None:
        raise NotImplementedError

    def _died(self, j: int, now: float, started: float) -> bool:
        gone = self.receiver.gone_at.get(j)
        return gone is not None and now - max(gone, started) > DEATH_GRACE and self.receiver.still_gone(j)

    def _check_cut_off(self, j: int, step: int) -> None:
        if not self.link.router_reachable():
            raise AgentFault(f"agent {self.i}: cut off: no process of run {self.link.env.run!r} answers through "
                             f"the router ({self.describe_transport()}) while waiting for agent {j}'s step "
                             f"{step} (t = {self.position.t(step):g}) for {self.stage_timeout:g} s; stopping",
                             FaultKind.TRANSPORT, None)

    def _deadline(self, j: int, deadline: float) -> float:
        return min(deadline, DEATH_GRACE) if j in self.receiver.gone_at else deadline

    def send_abort(self, kind: FaultKind, culprit: int | None) -> None:
        """Tell the out-neighbours why this agent stops, so they name the cause rather than its silence."""
        try:
            self.link.put_z(self.link.z_writer.abort(self.position.step, kind, culprit))
        except Exception:
            pass


class StopOnDeparture(Waiting):
    """``on_departure = "stop"``: a neighbour that cannot deliver stops this agent, named."""

    def __init__(self, **kw) -> None:
        super().__init__(**kw)
        self.first_wait = self.stage_timeout

    def await_slow(self, j: int, step: int, stage: int, started: float) -> tuple[float, ...]:
        r = self.receiver
        rejected_before = r.rejections.on(j)
        while True:
            value = r.slots.get(j, step, stage)
            if value is not None:
                return value  # a tuple of floats: consensus_input takes it as it is
            now = time.monotonic()
            if j in r.aborted:
                a = r.aborted[j]
                raise AgentFault(f"agent {self.i}: in-neighbour agent {j} stopped at step {a.step} ({a.fault}"
                                 f"{_cause(a)}); stopping at step {step}, t = {self.position.t(step):g}",
                                 FaultKind.ABORTED, j)
            if self._died(j, now, started):
                raise AgentFault(f"agent {self.i}: in-neighbour agent {j} died (its liveliness token disappeared "
                                 f"before its step {step} stage {stage}) at step {step}, "
                                 f"t = {self.position.t(step):g}; stopping", FaultKind.DIED, j)
            waited = now - started
            if waited > self.stage_timeout:
                self._check_cut_off(j, step)
                # Committed to stop: say so at once, since the out-neighbours may be timing out on this
                # agent right now; then give j a moment to say whom it was waiting for.
                self.send_abort(FaultKind.SILENT, j)
                if self._await_abort(j, ABORT_GRACE):
                    continue  # the top of the loop names j and its culprit
                junk = r.rejections.on(j) - rejected_before
                flood = (f"; meanwhile {junk} messages on {keys.z_key(self.link.env.run, j)} were rejected "
                         f"({r.rejections.reasons_on(j)}): that key is flooded") if junk else ""
                raise AgentFault(f"agent {self.i}: in-neighbour agent {j} went silent: no stage value for step "
                                 f"{step} (t = {self.position.t(step):g}) within {self.stage_timeout:g} s{flood}; "
                                 "stopping", FaultKind.FLOOD if junk else FaultKind.SILENT, j)
            r.wait_on(j, self._deadline(j, self.stage_timeout - waited))

    def _await_abort(self, j: int, grace: float) -> bool:
        """Handle the inbox for up to ``grace`` s or until j's abort is in; True if it is."""
        deadline = time.monotonic() + grace
        while j not in self.receiver.aborted and time.monotonic() < deadline:
            self.receiver.wait_on(j, deadline - time.monotonic())
        return j in self.receiver.aborted


class ContinueOnDeparture(Waiting):
    """``on_departure = "continue"``: a neighbour that cannot deliver is a departure; the run goes on."""

    def __init__(self, *, membership: Membership, **kw) -> None:
        super().__init__(**kw)
        self.membership = membership
        self.book = membership.book
        self.first_wait = RESEND_PERIOD  # not longer than a repeat period: a joiner may be waiting for a repeat

    def await_slow(self, j: int, step: int, stage: int, started: float) -> tuple[float, ...] | None:
        r, ms = self.receiver, self.membership
        notices = 0  # times this agent told its out-neighbours that it waits for j
        repeated_at = started
        half = self.stage_timeout / 2
        drained = False
        while True:
            value = r.slots.get(j, step, stage)
            if value is not None:
                return value
            now = time.monotonic()
            if not self.book.live(self.i, j, step, stage):
                return None  # it left while this agent waited (its notice came)
            if j in r.aborted:
                a = r.aborted[j]
                ms.depart(j, step, stage, f"it stopped ({a.fault}{_cause(a)})")
                return None
            if self._died(j, now, started):
                ms.depart(j, step, stage, "crashed (its liveliness token disappeared)")
                return None
            waited = now - started
            # j said it waits for its own in-neighbour: hold off (up to twice the stage timeout in all),
            # so that only the silent agent at the head of a chain of waits is dropped
            held = ms.held_up.get(j, 0.0)
            if held > started and now - started < 2 * self.stage_timeout:
                waited = now - held
            if now - repeated_at > RESEND_PERIOD:
                # a neighbour that subscribed after these values went out (a joiner) gets them again; for
                # those that hold them already they are identical repeats with newer sequence numbers
                repeated_at = now
                ms.repeat_sent()
            if now - started > (notices + 1) * half:  # every half stage timeout
                notices += 1
                ms.notify_waiting(j, step, stage)
            if waited > self.stage_timeout:
                if not drained:  # first what came while this agent itself did not run (stopped, starved)
                    drained = True
                    r.read_idle(j)
                    continue
                self._check_cut_off(j, step)
                ms.drop(j, step, stage)
                return None
            deadline = min(self.stage_timeout - waited, started + (notices + 1) * half - now,
                           repeated_at + RESEND_PERIOD - now)
            r.wait_on(j, self._deadline(j, deadline))
