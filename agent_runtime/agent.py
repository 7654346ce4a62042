"""One agent as its own OS process: start barrier, lockstep RK4 over Zenoh, telemetry, clean end.

The agent knows its own plant and design, its in-neighbours and their
weights, and the step h.  It steps with the lockstep kernel
(``lockstep.run_lockstep``) through a :class:`ZenohExchange`: per stage it
publishes its stage value of z_i on ``z/<i>`` and takes the same stage of
every in-neighbour of the union graph.

Waiting (why nothing can hang it): each in-neighbour's stage messages land
in a bounded ``RingChannel`` (Zenoh's delivery thread never blocks on it: when
full it drops the oldest), and the stepping thread takes them itself with a
blocking ``recv()``, as the bare lockstep does (no Python callback, no extra
thread hop on the hot path).  Token changes and stop signals go into an
:class:`Inbox`; whoever puts there, and a watchdog at every wait's deadline,
wakes the blocked ``recv()`` with a session-local message into that ring,
which cannot fill.  So a flood may slow a run or, if it pushes real messages
out of the ring, stop it with an error naming the flooded key; it never blocks
it, and every wait has a deadline.

What it takes from the wire (defence in depth, with or without TLS):
  * each stage value once per (sender, step, stage) (:class:`StageSlots`):
    an identical duplicate is ignored, a different value for a slot already
    filled, or a second incarnation of the same id, is a ``CONFLICT`` fault
    naming the sender;
  * only steps inside a window around its own (bounded memory);
  * tokens only of scenario ids and of this run's digest; a token's
    disappearance only for a token seen appearing.

Start barrier (no message of step 0 is lost, whatever the start order):
  1. subscribe to every in-neighbour, then declare ``alive/<i>/<digest>``;
  2. publish hellos (step -1) on ``z/<i>`` and ``telemetry/<i>``;
  3. once a hello came from every in-neighbour, declare ``ready/<i>``;
  4. start when every agent is ready (and the monitor's token is there).

Clean end: after its last step the agent declares ``done/<i>`` and leaves
only once each out-neighbour has declared its own (it then has every final
message of this agent) or has left, waiting at most ``stage_timeout``.

Faults stop the agent with an ``AgentFault`` whose kind and culprit travel
in the fault event, the abort message to its out-neighbours and the result.
"""
from __future__ import annotations

import logging
import os
import secrets
import signal
import subprocess
import threading
import time
from collections import Counter
from collections.abc import Iterable, Mapping
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from agent_runtime import keys, protocol
from agent_runtime.control_law import LocalDynamics
from agent_runtime.design_cache import DesignRefused, cached_design
from agent_runtime.errors import AgentFault, ConsensusError, WireError
from agent_runtime.inbox import Empty, Inbox
from agent_runtime.lockstep import Member, run_lockstep
from agent_runtime.network import initial_state, member
from agent_runtime.ports import die_with_parent
from agent_runtime.membership import EdgeBook, plan_from_scenario
from agent_runtime.protocol import (HELLO_STEP, AbortMessage, AgentResult, AgentStatus, EventKind, FaultKind,
                                    MemberMessage, Reject, StageMessage)
from agent_runtime.run_options import RunOptions, design_argv
from agent_runtime.scenario import ScenarioSpec, load_scenario
from agent_runtime.zenoh_session import open_session

log = logging.getLogger("consensus.agent")

_LAUNCH_TIME = time.monotonic()  # about the process start: the module is imported first thing
HELLO_PERIOD = 0.02  # s between barrier hellos
WATCH_PERIOD = 0.05  # s between the watchdog's looks at the deadline of the stepping thread's wait
REFRESH_PERIOD = 0.5  # s between liveliness queries at the barrier (a pushed token can be missed under load)
DEATH_GRACE = 0.5  # s to drain what a departed neighbour sent before it counts as dead
DESIGN_TIMEOUT = 300.0  # s for the design process of one agent
ROUTER_QUERY_TIMEOUT = 2.0  # s for the router to answer the liveliness query of a waiting agent
ABORT_GRACE = 0.5  # s for a silent in-neighbour's abort to arrive: it may be stuck behind the real culprit
OFFER_AHEAD = 25  # steps ahead of its own at which a member offers a joiner an edge
LEAVE_AHEAD = 2  # steps ahead at which an agent told to leave announces its last one
JOIN_PERIOD = 0.1  # s between a joiner's requests
RESEND_PERIOD = 0.5  # s between repeats of this agent's last stage value while it waits (open membership)
CLOSE_WAIT = 2.0  # s to let the session close; over a dead link zenoh's own close times out after 10 s


@dataclass(frozen=True)
class AgentConfig:
    """One agent process: the run's shared options, which agent, where its result goes."""

    run: RunOptions
    agent_id: int
    result: str | None = None


def _design_process(cfg: AgentConfig, digest: str) -> tuple[dict, str]:
    """Run the design in a child process (see ``design_worker``), keep only its numbers."""
    try:
        proc = subprocess.run(design_argv(cfg.run, cfg.agent_id), capture_output=True, timeout=DESIGN_TIMEOUT,
                              preexec_fn=die_with_parent)
    except subprocess.TimeoutExpired:
        raise ConsensusError(f"agent {cfg.agent_id}: the design process did not finish within "
                             f"{DESIGN_TIMEOUT:g} s") from None
    said = proc.stderr.decode(errors="replace").strip()
    if proc.returncode == 2:  # the worker's own verdict on this plant and these options
        raise DesignRefused(f"agent {cfg.agent_id}: design failed:\n{said}", said)
    if proc.returncode != 0:
        raise ConsensusError(f"agent {cfg.agent_id}: design failed:\n{said}")
    try:
        return protocol.unpack_design(proc.stdout, digest)
    except WireError as err:
        raise ConsensusError(f"agent {cfg.agent_id}: the design process answered badly: {err}") from None


def compute_design(cfg: AgentConfig, spec: ScenarioSpec) -> tuple[LocalDynamics, str]:
    """This agent's design from its own plant: by its design process, or shared by an agent with the same plant."""
    if cfg.run.design_cache is None:
        dynamics, report = _design_process(cfg, spec.digest)
        return LocalDynamics.from_dict(dynamics), report
    agent = spec.agent(cfg.agent_id)
    got = cached_design(cfg.run.design_cache, agent.id, agent.plant, agent.options,
                        lambda: _design_process(cfg, spec.digest), timeout=DESIGN_TIMEOUT)
    if got.computed:
        log.info("agent %d: design computed (design key %s)", agent.id, got.key[:16])
    else:
        log.info("agent %d: design shared by %s (the same plant and design options, design key %s)", agent.id,
                 got.origin, got.key[:16])
    return LocalDynamics.from_dict(got.dynamics), got.report


def rss_mb() -> float | None:
    try:
        for line in Path("/proc/self/status").read_text().splitlines():
            if line.startswith("VmRSS:"):
                return int(line.split()[1]) / 1024.0
    except OSError:
        pass
    return None


# ---------------------------------------------------------------------------- pure bookkeeping


class Offer:
    """What :meth:`StageSlots.offer` made of a message."""

    ACCEPTED = "accepted"
    DUPLICATE = "duplicate"
    CONFLICT = "conflict"
    STALE = "stale"
    AHEAD = "ahead"


class StageSlots:
    """Stage values by (sender, step, stage): each taken once; duplicates ignored; conflicts named.

    Pure (no I/O, no threads).  ``window`` bounds how far ahead of the
    receiver's own step a value is kept, and how long a used value is
    remembered to recognise a later duplicate or conflict.
    """

    def __init__(self, senders: Iterable[int], window: int, *, repeats: bool = False) -> None:
        self.window = window
        self.repeats = repeats  # open membership: senders repeat their value while they wait (a joiner missed it)
        self.values: dict[int, dict[tuple[int, int], tuple[float, ...]]] = {j: {} for j in senders}
        self.incarnation: dict[int, int] = {}
        self.last_seq: dict[int, int] = {}
        self.hello: set[int] = set()
        self.conflict: str | None = None  # the first conflict, named

    def offer(self, msg: StageMessage, current_step: int) -> str:
        j = msg.sender
        pinned = self.incarnation.setdefault(j, msg.incarnation)
        if pinned != msg.incarnation:
            self.conflict = (f"messages from two incarnations of agent {j} ({pinned:x} and {msg.incarnation:x}): "
                             f"two processes claim id {j}, or an injector")
            return Offer.CONFLICT
        newer = msg.seq > self.last_seq.get(j, -1)
        if msg.is_hello:
            self.hello.add(j)
            if newer:
                self.last_seq[j] = msg.seq
            return Offer.ACCEPTED if newer else Offer.DUPLICATE
        slot = (msg.step, msg.stage)
        held = self.values[j].get(slot)
        if held is not None:
            if held == msg.z:
                if newer and self.repeats:  # its sender repeating itself while it waits: harmless
                    self.last_seq[j] = msg.seq
                    return Offer.ACCEPTED
                return Offer.DUPLICATE  # the same message again, or a replay
            self.conflict = (f"conflicting values for agent {j} at step {msg.step} stage {msg.stage}: "
                             f"two processes claim id {j}, or an injector")
            return Offer.CONFLICT
        if msg.step < current_step - self.window:
            return Offer.STALE
        if msg.step > current_step + self.window:
            return Offer.AHEAD
        if not newer:  # an older sequence number for a slot never seen: a second writer
            self.conflict = (f"agent {j} sent step {msg.step} stage {msg.stage} with sequence number {msg.seq} after "
                             f"{self.last_seq[j]}: two processes claim id {j}, or an injector")
            return Offer.CONFLICT
        self.last_seq[j] = msg.seq
        self.values[j][slot] = msg.z
        return Offer.ACCEPTED

    def get(self, j: int, step: int, stage: int) -> tuple[float, ...] | None:
        return self.values[j].get((step, stage))

    def renew(self, j: int, incarnation: int) -> None:
        """A new life of the edge from j (open membership): pin its incarnation afresh, forget its values."""
        self.incarnation[j] = incarnation
        self.last_seq.pop(j, None)
        self.values[j] = {}

    def forget_before(self, step: int) -> None:
        """Drop remembered values older than the window behind ``step``."""
        horizon = step - self.window
        for held in self.values.values():
            for slot in [s for s in held if s[0] < horizon]:
                del held[slot]


class Presence:
    """What the liveliness tokens say; pure: fed (token, appeared) pairs by whoever listens.

    Tokens of ids outside the scenario are ignored, never a reason to refuse;
    agent and monitor tokens count only with this run's digest; a
    disappearance counts only for a token seen appearing.
    """

    def __init__(self, ids: Iterable[int], digest: str) -> None:
        self.ids = frozenset(ids)
        self.digest = digest
        self.alive: set[int] = set()
        self.ready: set[int] = set()
        self.done: set[int] = set()
        self.monitor = False
        self.monitor_lost = False
        self.gone: set[int] = set()
        self.foreign: dict[int, str] = {}  # id -> another digest announced for it

    def update(self, tok: keys.Token, appeared: bool) -> str | None:
        """Apply one token change; return what it means for the caller ("gone", "foreign", ...) or None."""
        if tok.kind == keys.TokenKind.MONITOR:
            if tok.digest != self.digest:
                return None
            if appeared:
                self.monitor = True
                return None
            if self.monitor:
                self.monitor, self.monitor_lost = False, True
                return "monitor lost"
            return None
        if tok.agent not in self.ids:
            return None
        if tok.kind == keys.TokenKind.ALIVE:
            if tok.digest != self.digest:
                if appeared and self.foreign.get(tok.agent) != tok.digest:
                    self.foreign[tok.agent] = tok.digest
                    return "foreign"
                return None
            if appeared:
                self.alive.add(tok.agent)
                self.gone.discard(tok.agent)
                return None
            if tok.agent in self.alive:
                self.alive.discard(tok.agent)
                self.gone.add(tok.agent)
                return "gone"
            return None
        held = self.ready if tok.kind == keys.TokenKind.READY else self.done
        if appeared:
            held.add(tok.agent)
        else:
            held.discard(tok.agent)
        return None


# ---------------------------------------------------------------------------- the agent


class Stopped(AgentFault):
    """SIGTERM or SIGINT: the launcher (or the user) stops the run."""


class Agent:
    """The stepping process of agent ``i``: owns its state, its session, its loop."""

    def __init__(self, cfg: AgentConfig, spec: ScenarioSpec, dyn: LocalDynamics, report: str) -> None:
        self.cfg = cfg
        self.opts = cfg.run
        self.spec = spec
        self.dyn = dyn
        self.report = report
        self.i = cfg.agent_id
        self.env = protocol.Envelope(self.opts.run_id, spec.digest)
        self.origin = protocol.Origin.new(self.i)
        union = spec.schedule.union()
        self.union_in = tuple(j for j, _ in union.in_neighbours(self.i))
        self.union_out = tuple(sorted(e.dst for e in union.edges if e.src == self.i))
        self.member: Member = member(spec, self.i, dyn)
        self.switches = dict(spec.schedule.switch_steps(spec.h, spec.n_steps + 1))
        self.result = AgentResult(agent=self.i)
        self.inbox = Inbox()  # token changes, stop requests: what is not a stage message
        self.rejected: Counter[tuple[int, Reject]] = Counter()  # (the key's agent, reason) -> count
        self._wake = b"WAKE" + secrets.token_bytes(12)  # never a stage message (no "CZ" magic)
        self._waiting_on: int | None = None  # the in-neighbour whose ring the stepping thread blocks on
        self._wait_deadline = 0.0
        self._stopped = threading.Event()
        self.slots = StageSlots(self.union_in, window=len(spec.agents) + 2, repeats=spec.open_membership)
        self.presence = Presence(spec.ids, spec.digest)
        self.step = 0
        self._gone_at: dict[int, float] = {}  # in-neighbour -> when its token disappeared
        self._aborted: dict[int, AbortMessage] = {}  # in-neighbour -> the abort it sent
        self.session = None
        # Open membership (docs/membership.md): which in-edges live when, their flows, this agent's steps.
        self.open_membership = spec.open_membership
        self.window = list(spec.window(self.i))  # [first, last] steps this agent computes; last may move
        self.book: EdgeBook | None = plan_from_scenario(spec).books[self.i] if self.open_membership else None
        self.flows: dict[int, dict[int, object]] | None = {} if self.open_membership else None
        self.phase = "barrier"
        self._offers: dict[int, int] = {}  # joiner -> the step this agent offered it
        self._answers: dict[tuple[int, int], bool] = {}  # (neighbour, offered step) -> accepted
        self._leave_requested = False
        self._leave_signalled = False
        self._run_in_progress = False  # seen at the barrier: the others already step (this one joins)
        self._run_step = 0  # the latest step seen from a neighbour while at the barrier
        self.joined_late = False
        self._sent: list[tuple[int, int, list[float]]] = []  # the stage values published in the current step
        self._held_up: dict[int, float] = {}  # in-neighbour -> when it last said it waits for its own

    def _t(self, step: int) -> float:
        return step * self.spec.h

    # --- output --------------------------------------------------------------------
    def _event(self, kind: EventKind, text: str, step: int | None = None, **fields) -> None:
        """An event at ``step`` (default: the current one) to the monitor."""
        k = self.step if step is None else step
        try:
            self.event_pub.put(self.event_writer.event(kind, k, self._t(k), text, **fields))
        except Exception:  # the event is a courtesy to the monitor; never let it mask the cause
            pass

    def _count(self, j: int, reason: Reject, text: str) -> None:
        """Count a refused message on j's key; the first of each reason is reported (bounded text)."""
        self.rejected[(j, reason)] += 1
        if sum(n for (_, r), n in self.rejected.items() if r == reason) == 1:
            self._note_rejection(j, text)

    def _rejected_on(self, j: int) -> int:
        return sum(n for (key, _), n in self.rejected.items() if key == j)

    def _reasons_on(self, j: int) -> str:
        return ", ".join(f"{n} {r}" for (key, r), n in sorted(self.rejected.items(), key=str) if key == j)

    def _note_rejection(self, j: int, text: str) -> None:
        msg = (f"agent {self.i}: rejected a message on {keys.z_key(self.env.run, j)} at step {self.step}: {text} "
               "(further rejections for this reason are only counted)")
        log.warning("%s", msg)
        self._event(EventKind.REJECTED, msg, neighbour=j)

    # --- session -------------------------------------------------------------------
    def open(self) -> None:
        import zenoh

        role_entries = ()
        if self.opts.secure:
            from agent_runtime.security import agent_role, load_bundle

            role_entries = load_bundle(Path(self.opts.secure)).config_entries(agent_role(self.i))
        self.session = s = open_session(self.opts.zenoh, role_entries)
        block = zenoh.CongestionControl.BLOCK
        run = self.env.run
        self.z_pub = s.declare_publisher(keys.z_key(run, self.i), congestion_control=block, express=self.opts.express)
        self.tel_pub = s.declare_publisher(keys.telemetry_key(run, self.i), congestion_control=block)
        self.event_pub = s.declare_publisher(keys.event_key(run, self.i), congestion_control=block)
        self.z_writer = protocol.Writer(self.env, self.origin)
        self.tel_writer = protocol.Writer(self.env, self.origin)
        self.event_writer = protocol.Writer(self.env, self.origin)
        depth = 4 * self.slots.window + 64  # every stage a neighbour can be ahead, and hellos
        self.rings = {j: s.declare_subscriber(keys.z_key(run, j), zenoh.handlers.RingChannel(depth))
                      for j in self.union_in}
        self._local = zenoh.Locality.SESSION_LOCAL
        live = s.liveliness()
        self._tok_sub = live.declare_subscriber(keys.tokens_all(run), self._on_token, history=True)
        self._alive_tok = live.declare_token(keys.alive_key(run, self.i, self.env.digest))

    def _poke(self) -> None:
        """Wake the stepping thread if it blocks on a ring (from any thread): a message only it can see."""
        j = self._waiting_on
        if j is not None:
            try:
                self.session.put(keys.z_key(self.env.run, j), self._wake, allowed_destination=self._local)
            except Exception:  # a closing session: the stepping thread is leaving anyway
                pass

    def _watchdog(self) -> None:
        """Wake the stepping thread when the deadline of its wait has passed."""
        while not self._stopped.wait(WATCH_PERIOD):
            if self._waiting_on is not None and time.monotonic() >= self._wait_deadline:
                self._poke()

    def _on_token(self, sample) -> None:
        import zenoh

        tok = keys.parse_token(str(sample.key_expr), self.env.run)
        if tok is not None:
            self.inbox.put("token", tok, sample.kind == zenoh.SampleKind.PUT)
            self._poke()

    def _refresh_presence(self) -> None:
        """Ask for the tokens again: a token pushed before a link was up can be missed under load."""
        try:
            for reply in self.session.liveliness().get(keys.tokens_all(self.env.run), timeout=0.2):
                if reply.ok is not None:
                    self._on_token(reply.ok)
        except Exception as exc:  # best effort: the pushed tokens still count
            log.debug("agent %d: liveliness query failed: %s", self.i, exc)

    def _tokens_now(self, key: str, timeout: float) -> list[keys.Token] | None:
        """The tokens on ``key`` that answer a liveliness query now (None if the query failed)."""
        try:
            replies = self.session.liveliness().get(key, timeout=timeout)
            return [t for r in replies if r.ok is not None
                    and (t := keys.parse_token(str(r.ok.key_expr), self.env.run)) is not None]
        except Exception as exc:
            log.debug("agent %d: liveliness query failed: %s", self.i, exc)
            return None

    def _still_gone(self, j: int) -> bool:
        """Ask again before blaming j: a forged token that came and went must not kill a live neighbour."""
        found = self._tokens_now(keys.alive_key(self.env.run, j, self.env.digest), timeout=0.5)
        if found:
            self._gone_at.pop(j, None)
            self.presence.alive.add(j)
            self.presence.gone.discard(j)
            return False
        return True

    def _router_reachable(self) -> bool:
        """Does any other process of the run answer through the router?

        A session sees its own tokens; and a client cut off from its router still answers a liveliness
        query from its liveliness subscriber's copy of the others' tokens until its lease expires (seen
        with zenoh 1.10), the query then ending only at its timeout.  The router's final reply ends it
        before: so only a query that ended early counts as an answer.
        """
        started = time.monotonic()
        found = self._tokens_now(keys.tokens_all(self.env.run), timeout=ROUTER_QUERY_TIMEOUT)
        answered = time.monotonic() - started < 0.9 * ROUTER_QUERY_TIMEOUT
        return found is None or (answered and any(t.agent != self.i for t in found))

    def close(self) -> None:
        """Close the session, waiting at most CLOSE_WAIT: the result is written, a dead link must not keep us."""
        if self.session is None:
            return

        def close_quietly() -> None:
            try:
                self.session.close()
            except Exception:
                pass
        closer = threading.Thread(target=close_quietly, name="close", daemon=True)
        closer.start()
        closer.join(CLOSE_WAIT)

    # --- the inbox ---------------------------------------------------------------------
    def _handle(self, item) -> None:
        """Apply one inbox item to the agent's bookkeeping; raise the fault it implies."""
        kind = item[0]
        if kind == "msg":
            self._take_msg(item[1], item[2])
        elif kind == "token":
            _, tok, appeared = item
            meaning = self.presence.update(tok, appeared)
            if meaning == "gone" and (self.book is None or self.book.is_open(tok.agent, self.step)):
                self._gone_at.setdefault(tok.agent, time.monotonic())
            elif meaning == "foreign":
                text = (f"agent {self.i}: agent {tok.agent} announces scenario digest {tok.digest} in run "
                        f"{self.env.run!r}, this agent has {self.env.digest} ({self.opts.scenario})")
                if self.opts.secure:  # an authenticated token: a real misconfiguration, refuse at once
                    raise AgentFault(f"{text}: refused; start every agent with the same scenario file and the "
                                     "same options", FaultKind.DIGEST, tok.agent)
                # without authentication the token may be forged: it never counts, and a run may still start
                text += ": it does not count until every agent runs the same scenario file with the same options"
                log.warning("%s", text)
                self._event(EventKind.WARNING, text, neighbour=tok.agent)
            elif meaning == "monitor lost" and self.opts.monitor and self.opts.telemetry:
                log.warning("agent %d: the monitor left at step %d (t = %g): carrying on; the recording will "
                            "be incomplete", self.i, self.step, self._t(self.step))
        elif kind == "rejected":
            _, j, err = item
            self._note_rejection(j, str(err))
        elif kind == "stop":
            raise item[1]
        elif kind == "leave":
            self._leave_requested = True

    # --- open membership ------------------------------------------------------------------------
    def _expects(self, j: int, msg: StageMessage) -> bool:
        """Is a stage message of j one this agent can use now (or soon)? Others are ignored, not counted."""
        if msg.is_hello:  # only the barrier needs hellos; a restarted neighbour's must not conflict
            return self.phase == "barrier"
        if self.phase in ("barrier", "waiting"):
            self._run_step = max(self._run_step, msg.step)
            if self.phase == "barrier" and msg.step > self.slots.window:
                self._run_in_progress = True  # the others already step: this agent must join
                return False
            if self.phase == "waiting" and msg.step < self.window[0]:
                return False  # before its first step: not this joiner's business
        if j in self._offers and msg.step >= self._offers[j]:
            return True  # a joiner's first values, ahead of the step its edge starts at
        return self.book.is_open(j, self.step) and msg.step >= self.step - self.slots.window

    def _depart(self, j: int, step: int, stage: int, why: str) -> None:
        """In-neighbour j is gone from (step, stage) on: its flow leaves z_i at the end of that step."""
        if not self.book.end(j, step, stage):
            return
        self._gone_at.pop(j, None)
        text = (f"agent {self.i}: in-neighbour agent {j} left at step {step} stage {stage} (t = {self._t(step):g}): "
                f"{why}; its flow is subtracted at the end of step {step} and the run goes on")
        log.info("%s", text)
        self._event(EventKind.LEFT, text, step=step, neighbour=j)  # the step it left at, not this agent's

    def _membership_message(self, j: int, msg: MemberMessage) -> None:
        if not self.open_membership:
            self._count(j, Reject.TYPE, f"{msg.kind} message without open membership")
            return
        if msg.kind == "drop" and msg.target == self.i:
            lives = self.book.lives.get(j, [])
            if lives and lives[-1].start <= (msg.step, msg.stage):  # not a drop of an earlier life of ours
                raise AgentFault(f"agent {self.i}: dropped by agent {j} at step {msg.step} stage {msg.stage} "
                                 "(it found this agent silent); leaving the run", FaultKind.DROPPED, j)
        elif (msg.kind == "join" and self.phase == "stepping" and j in self.union_in
              and not self.book.is_open(j, self.step)):
            if j not in self._offers:
                self._offer(j)
        elif msg.kind == "offer" and msg.target == self.i:
            started = self.phase == "stepping"
            ok = (msg.step <= self.spec.n_steps and not self.book.is_open(j, self.step)
                  and (self.window[0] is None or msg.step >= self.window[0]) and (not started or self.step < msg.step))
            if ok:
                if self.window[0] is None:
                    self.window[0] = msg.step
                self.book.start(j, msg.step)
                self.slots.renew(j, msg.incarnation)
            self.z_pub.put(self.z_writer.member("answer", msg.step, j, stage=1 if ok else 0))
        elif msg.kind == "wait":
            self._held_up[j] = time.monotonic()  # j is blocked on its own in-neighbour: not silent itself
        elif msg.kind == "answer" and msg.target == self.i:
            self._answers[(j, msg.step)] = msg.stage == 1
            self.slots.renew(j, msg.incarnation)

    def _wait_for_the_run(self, first: int) -> None:
        """A scheduled joiner: start only when the neighbours are near its first step (its values must not be
        so far ahead that they would be refused); give up if the run makes no progress for a stage timeout."""
        self.phase = "waiting"
        self.step = first  # the neighbours' values for its first steps are kept against it, not refused
        self._run_step = max(self._run_step, 0)
        progress_at, seen = time.monotonic(), self._run_step
        log.info("agent %d: scheduled to join at step %d: waiting for the run to come near it", self.i, first)
        while self._run_step < first - self.slots.window // 2:
            self._wait_any(0.05)
            if self._run_step > seen:
                progress_at, seen = time.monotonic(), self._run_step
            elif time.monotonic() - progress_at > self.opts.stage_timeout + self.opts.barrier_timeout:
                raise AgentFault(f"agent {self.i}: waiting to join at step {first}, the run made no progress "
                                 f"for {self.opts.stage_timeout + self.opts.barrier_timeout:g} s (last step seen "
                                 f"{self._run_step})", FaultKind.SILENT)
        log.info("agent %d: the run is at step %d: joining at step %d", self.i, self._run_step, first)
        self.step = first

    def _offer(self, j: int) -> None:
        """Offer joiner j an edge from a step far enough ahead of this agent's own (if the run lasts that long)."""
        start = max(self.step, self.window[0]) + OFFER_AHEAD
        if start <= self.window[1]:
            self._offers[j] = start
            self.z_pub.put(self.z_writer.member("offer", start, j))
            log.info("agent %d: agent %d wants to join: offered an edge from step %d", self.i, j, start)

    def _settle_offers(self, k: int) -> None:
        """At the step this agent offered a joiner, wait for its answer: the edge starts on both ends, or not."""
        for joiner, start in list(self._offers.items()):
            if start != k:
                continue
            deadline = time.monotonic() + self.opts.stage_timeout
            while (joiner, start) not in self._answers and time.monotonic() < deadline:
                self._wait_on(joiner, deadline - time.monotonic())  # its answer comes on its key
            del self._offers[joiner]
            answer = self._answers.pop((joiner, start), None)
            if answer:
                self.book.start(joiner, start)
                text = f"agent {self.i}: agent {joiner} joined: their edge starts at step {start} (t = {self._t(start):g})"
                log.info("%s", text)
                self._event(EventKind.JOINED, text, neighbour=joiner)
            elif answer is False:  # declined: it entered later than this step (another neighbour's offer came first)
                self._offer(joiner)

    def _read_idle_rings(self, k: int) -> None:
        """The keys of in-neighbours that are not live now (departed, not yet joined): nobody blocks on them,
        so their join requests and early values are taken here, once per step."""
        for j in self.union_in:
            if not self.book.live(self.i, j, k, 0):
                ring = self.rings[j]
                while (sample := ring.try_recv()) is not None:
                    self._take(j, sample)

    def _leave_now(self, k: int) -> None:
        """SIGTERM or `consensus leave` with open membership: announce the last step, leave after it."""
        self._leave_requested = False
        leave = min(k + LEAVE_AHEAD, self.spec.n_steps)
        if leave <= self.window[0] or leave - 1 >= self.window[1]:
            return
        self.window[1] = leave - 1
        self.z_pub.put(self.z_writer.abort(leave, FaultKind.LEFT, None))
        log.info("agent %d: leaving: step %d is this agent's last", self.i, leave - 1)

    def join(self) -> None:
        """Join a run in progress: ask the neighbours, take the first offered step, start there."""
        scheduled = self.window[0]
        if scheduled > self._run_step + OFFER_AHEAD:  # a scheduled joiner in time: it enters as planned
            log.info("agent %d: the run is at step %d: joining at its scheduled step %d", self.i, self._run_step,
                     scheduled)
            return  # run_steps waits for the run to come near that step
        self.joined_late = True
        self.window[0] = None
        self.book.lives.clear()  # its scheduled edges are gone by now: each one starts where it is offered
        deadline = time.monotonic() + self.opts.barrier_timeout
        log.info("agent %d: the run is in progress: asking its neighbours %s to join", self.i, list(self.union_in))
        while self.window[0] is None:
            self.z_pub.put(self.z_writer.member("join", HELLO_STEP, self.i))
            self._wait_any(JOIN_PERIOD)
            if time.monotonic() > deadline:
                raise AgentFault(f"agent {self.i}: no neighbour offered to let it join within "
                                 f"{self.opts.barrier_timeout:g} s in run {self.env.run!r}", FaultKind.BARRIER)
        self.step = self.window[0]

    def _take_msg(self, j: int, msg: StageMessage | AbortMessage | MemberMessage) -> None:
        """A checked message from j's key: a stage value into its slot, an abort noted, membership handled."""
        if type(msg) is AbortMessage:
            if msg.incarnation == self.slots.incarnation.get(j, msg.incarnation):
                if self.open_membership and msg.fault == FaultKind.LEFT:
                    self._depart(j, msg.step, 0, "left as it announced")
                    return
                self.presence.gone.add(j)
                self._aborted[j] = msg
            return
        if type(msg) is MemberMessage:
            self._membership_message(j, msg)
            return
        if self.open_membership and not self._expects(j, msg):
            return  # a neighbour outside its edge's life: expected around leaves and joins, not junk
        verdict = self.slots.offer(msg, self.step)
        if verdict is Offer.ACCEPTED:
            return
        if verdict is Offer.CONFLICT:
            self.result.conflicts.append(self.slots.conflict)
            raise AgentFault(f"agent {self.i}: {self.slots.conflict}", FaultKind.CONFLICT, j)
        reason = {Offer.STALE: Reject.STALE, Offer.AHEAD: Reject.AHEAD, Offer.DUPLICATE: Reject.DUPLICATE}[verdict]
        self._count(j, reason, f"{reason}: step {msg.step} stage {msg.stage} while at step {self.step}")

    def _take(self, j: int, sample) -> None:
        """One sample from j's ring: decoded and checked here, then applied (or counted as refused)."""
        payload = sample.payload.to_bytes()
        if payload == self._wake:
            return
        try:
            msg = protocol.decode_z(payload, self.env, key_sender=j, m=self.dyn.m)
        except WireError as err:
            self._count(j, err.reason, str(err))
            return
        self._take_msg(j, msg)

    def _pump(self) -> None:
        """Everything already waiting, without blocking: events first, then every neighbour's ring."""
        while not self.inbox.empty():
            self._handle(self.inbox.get(0.0))
        for j, ring in self.rings.items():
            while (sample := ring.try_recv()) is not None:
                self._take(j, sample)

    def _wait_any(self, timeout: float) -> None:
        """Handle what is waiting, then block for an event at most ``timeout`` s (rings drained after)."""
        self._pump()
        try:
            self._handle(self.inbox.get(timeout))
        except Empty:
            pass
        self._pump()

    def _wait_on(self, j: int, timeout: float) -> None:
        """Block on j's ring until a message, an event or ``timeout`` s; then handle what came."""
        ring = self.rings[j]
        sample = ring.try_recv()
        if sample is None:
            self._wait_deadline = time.monotonic() + timeout
            self._waiting_on = j  # from here on a poke lands in this ring
            try:
                if self.inbox.empty():  # an event that came before the flag: no poke will follow
                    sample = ring.recv()
            finally:
                self._waiting_on = None
        if sample is not None:
            self._take(j, sample)
        while not self.inbox.empty():
            self._handle(self.inbox.get(0.0))

    # --- start barrier -------------------------------------------------------------------
    def barrier(self) -> None:
        ready_tok = None
        deadline = time.monotonic() + self.opts.barrier_timeout
        next_refresh = time.monotonic() + REFRESH_PERIOD
        want_monitor = self.opts.monitor and self.opts.telemetry
        # with open membership the run starts without its scheduled joiners: they enter at their step
        need = {i for i in self.spec.ids if not self.open_membership or self.spec.window(i)[0] == 0}
        in_set = {j for j in self.union_in if j in need}
        while True:
            self.z_pub.put(self.z_writer.hello())
            if want_monitor:
                self.tel_pub.put(self.tel_writer.telemetry_hello())
            self._wait_any(HELLO_PERIOD)
            if ready_tok is None and self.slots.hello >= in_set:
                ready_tok = self.session.liveliness().declare_token(keys.ready_key(self.env.run, self.i))
                self._ready_tok = ready_tok
            for j, a in self._aborted.items():  # an in-neighbour gave up before the start: so must we
                raise AgentFault(f"agent {self.i}: in-neighbour agent {j} gave up at the start barrier ({a.fault}"
                                 + (f" because of agent {a.culprit}" if a.culprit is not None else "")
                                 + f") in run {self.env.run!r}: " + self._barrier_missing(want_monitor)
                                 + "; stopping", FaultKind.ABORTED, j)
            p = self.presence
            if self._run_in_progress:
                return  # the others already step: this agent joins (Agent.join)
            if p.ready >= need and (p.monitor or not want_monitor):
                return
            now = time.monotonic()
            if now > next_refresh:
                self._refresh_presence()
                next_refresh = now + REFRESH_PERIOD
            if now > deadline:
                raise AgentFault(f"agent {self.i}: start barrier timed out after {self.opts.barrier_timeout:g} s "
                                 f"in run {self.env.run!r}: " + self._barrier_missing(want_monitor), FaultKind.BARRIER)

    def _barrier_missing(self, want_monitor: bool) -> str:
        p = self.presence
        parts = []
        missing = sorted(set(self.spec.ids) - p.alive)
        if missing:
            parts.append(f"agents {missing} are not present")
        not_ready = sorted(set(self.spec.ids) - p.ready - set(missing))
        if not_ready:
            parts.append(f"agents {not_ready} are not ready (no hello from all their in-neighbours)")
        unheard = sorted(set(self.union_in) - self.slots.hello)
        if unheard:
            parts.append(f"no hello reached this agent from its in-neighbours {unheard}")
        for j, digest in sorted(p.foreign.items()):
            parts.append(f"agent {j} runs scenario digest {digest}, this agent has {self.env.digest}: start every "
                         "agent with the same scenario file and the same options")
        if want_monitor and not p.monitor:
            parts.append("the monitor is not present (start `consensus monitor`, or pass --no-monitor)")
        return "; ".join(parts) or "unknown (every token was seen)"

    # --- the lockstep exchange -------------------------------------------------------------
    def await_stage(self, j: int, step: int, stage: int) -> tuple[float, ...] | None:
        """The stage value of in-neighbour j, or the fault that explains why it cannot come.

        With open membership a neighbour that left, crashed or went silent is a
        departure instead: None, and the edge ends at (step, stage).
        """
        value = self.slots.values[j].get((step, stage))
        if value is not None:
            return value
        started = time.monotonic()
        if not self._aborted and not self._gone_at:  # the common case: j's next message is the one
            # (with open membership not longer than a repeat period: a joiner may be waiting for a repeat)
            self._wait_on(j, RESEND_PERIOD if self.open_membership else self.opts.stage_timeout)
            value = self.slots.values[j].get((step, stage))
            if value is not None:
                return value
        return self._await_slow(j, step, stage, started)

    def _await_slow(self, j: int, step: int, stage: int, started: float) -> tuple[float, ...]:
        """Wait for j's value with every check: a neighbour that stopped, died, went silent or is flooded."""
        rejected_before = self._rejected_on(j)
        notices = 0  # times this agent told its out-neighbours that it waits for j (open membership)
        repeated_at = started
        while True:
            value = self.slots.get(j, step, stage)
            if value is not None:
                return value  # a tuple of floats: consensus_input takes it as it is
            now = time.monotonic()
            if self.open_membership and not self.book.live(self.i, j, step, stage):
                return None  # it left while this agent waited (its notice came)
            if j in self._aborted:
                a = self._aborted[j]
                cause = f" because of agent {a.culprit}" if a.culprit is not None else ""
                if self.open_membership:
                    self._depart(j, step, stage, f"it stopped ({a.fault}{cause})")
                    return None
                raise AgentFault(f"agent {self.i}: in-neighbour agent {j} stopped at step {a.step} ({a.fault}"
                                 f"{cause}); stopping at step {step}, t = {self._t(step):g}", FaultKind.ABORTED, j)
            gone = self._gone_at.get(j)
            if gone is not None and now - max(gone, started) > DEATH_GRACE and self._still_gone(j):
                if self.open_membership:
                    self._depart(j, step, stage, "crashed (its liveliness token disappeared)")
                    return None
                raise AgentFault(f"agent {self.i}: in-neighbour agent {j} died (its liveliness token disappeared "
                                 f"before its step {step} stage {stage}) at step {step}, t = {self._t(step):g}; "
                                 "stopping", FaultKind.DIED, j)
            waited = now - started
            if self.open_membership:
                # j said it waits for its own in-neighbour: hold off (up to twice the stage timeout in all),
                # so that only the silent agent at the head of a chain of waits is dropped
                held = self._held_up.get(j, 0.0)
                if held > started and now - started < 2 * self.opts.stage_timeout:
                    waited = now - held
                if now - repeated_at > RESEND_PERIOD:
                    # a neighbour that subscribed after these values went out (a joiner) gets them again; for
                    # those that hold them already they are identical repeats with newer sequence numbers
                    repeated_at = now
                    for sent in self._sent:
                        self.z_pub.put(self.z_writer.stage(*sent))
                if now - started > (notices + 1) * self.opts.stage_timeout / 2:  # every half stage timeout
                    notices += 1
                    self.z_pub.put(self.z_writer.member("wait", step, j, stage=stage))
            if waited > self.opts.stage_timeout:
                if not self._router_reachable():
                    raise AgentFault(f"agent {self.i}: cut off: no process of run {self.env.run!r} answers through "
                                     f"the router ({self.opts.zenoh.describe()}) while waiting for agent {j}'s step "
                                     f"{step} (t = {self._t(step):g}) for {self.opts.stage_timeout:g} s; stopping",
                                     FaultKind.TRANSPORT, None)
                if self.open_membership:  # drop it, and tell it so: a slow neighbour must not go on with us
                    self.z_pub.put(self.z_writer.member("drop", step, j, stage=stage))
                    self._depart(j, step, stage, f"silent for {self.opts.stage_timeout:g} s: dropped")
                    return None
                # Committed to stop: say so at once, since the out-neighbours may be timing out on this
                # agent right now; then give j a moment to say whom it was waiting for.
                self._send_abort(FaultKind.SILENT, j)
                if self._await_abort(j, ABORT_GRACE):
                    continue  # the top of the loop names j and its culprit
                junk = self._rejected_on(j) - rejected_before
                flood = (f"; meanwhile {junk} messages on {keys.z_key(self.env.run, j)} were rejected "
                         f"({self._reasons_on(j)}): that key is flooded") if junk else ""
                raise AgentFault(f"agent {self.i}: in-neighbour agent {j} went silent: no stage value for step {step} "
                                 f"(t = {self._t(step):g}) within {self.opts.stage_timeout:g} s{flood}; stopping",
                                 FaultKind.FLOOD if junk else FaultKind.SILENT, j)
            deadline = self.opts.stage_timeout - waited
            if self.open_membership:
                deadline = min(deadline, started + (notices + 1) * self.opts.stage_timeout / 2 - now,
                               repeated_at + RESEND_PERIOD - now)
            if gone is not None:
                deadline = min(deadline, DEATH_GRACE)
            self._wait_on(j, deadline)

    def _await_abort(self, j: int, grace: float) -> bool:
        """Handle the inbox for up to ``grace`` s or until j's abort is in; True if it is."""
        deadline = time.monotonic() + grace
        while j not in self._aborted and time.monotonic() < deadline:
            self._wait_on(j, deadline - time.monotonic())
        return j in self._aborted

    def _send_abort(self, kind, culprit) -> None:
        try:
            self.z_pub.put(self.z_writer.abort(self.step, kind, culprit))
        except Exception:
            pass

    # --- stepping ---------------------------------------------------------------------------
    def run_steps(self) -> np.ndarray:
        spec, opts, dyn = self.spec, self.opts, self.dyn
        first = self.window[0]
        tel = (_TelemetryBuffer(dyn, self.tel_writer, spec.telemetry_every, spec.n_steps, spec.h, first)
               if opts.telemetry else None)
        t_start = time.monotonic()
        cpu_start = time.process_time()
        exchange = ZenohExchange(self)

        def before_step(k: int, mode: int) -> None:
            self.step = k
            if k % 64 == 0:
                self.slots.forget_before(k)
            if self.open_membership:
                self._read_idle_rings(k)
                if self._leave_requested:
                    self._leave_now(k)
                if self._offers:
                    self._settle_offers(k)
            if opts.realtime:
                delay = t_start + (k - first) * spec.h / opts.realtime - time.monotonic()
                if delay > 0:
                    time.sleep(delay)
            if k == first + 1:
                self.result.launch_to_first_step = time.monotonic() - _LAUNCH_TIME

        def record(k: int, mem: Member, s: np.ndarray, v: np.ndarray) -> None:
            if tel is not None:
                payload = tel.add(k, s, v, final=k == self.window[1])
                if payload is not None:
                    self.tel_pub.put(payload)

        extra = {}
        if self.open_membership:
            extra = {"links": self.book, "flows": self.flows, "windows": {self.i: self.window}}
            if first > 0:  # a joiner: its neighbours' values for its first step must not be too far ahead
                self._wait_for_the_run(first)
        self.phase = "stepping"
        final = run_lockstep([self.member], {self.i: initial_state(spec, self.i, dyn)}, h=spec.h,
                             n_steps=spec.n_steps, switches=self.switches, exchange=exchange, record=record,
                             before_step=before_step, **extra)[self.i]
        self.phase = "finished"
        elapsed = time.monotonic() - t_start
        self.result.cpu_seconds = time.process_time() - cpu_start
        self.result.rounds = exchange.rounds
        steps = self.window[1] - first + (0 if self.window[1] == spec.n_steps else 1)
        self.result.steps_per_second = steps / elapsed if elapsed > 0 else None
        return final

    def finish(self) -> None:
        """Declare ``done/<i>``; leave once every out-neighbour is done or gone (at most stage_timeout)."""
        self._done_tok = self.session.liveliness().declare_token(keys.done_key(self.env.run, self.i))
        deadline = time.monotonic() + self.opts.stage_timeout
        waiting = set(self.union_out)
        while True:
            waiting -= self.presence.done | self.presence.gone
            if not waiting:
                return
            if time.monotonic() > deadline:
                log.warning("agent %d: out-neighbours %s did not confirm the final step within %g s; leaving",
                            self.i, sorted(waiting), self.opts.stage_timeout)
                return
            try:
                self._wait_any(0.05)
            except AgentFault as fault:
                if fault.kind != FaultKind.CONFLICT:  # stopped, or a neighbour gone: nothing is missing
                    log.warning("%s (after the last step)", fault)
                    return
                log.error("%s (after the last step: the run cannot be trusted)", fault)

    def finish_leave(self, leave: int) -> None:
        """After its last step: leave once each neighbour took its step ``leave`` without it (or is gone)."""
        deadline = time.monotonic() + self.opts.stage_timeout
        waiting = {o for o in self.union_out if o in self.union_in and self.book.live(self.i, o, leave - 1, 3)}
        while waiting and time.monotonic() < deadline:
            waiting = {o for o in waiting if self.slots.get(o, leave, 0) is None and o not in self.presence.gone}
            try:
                self._wait_any(0.05)
            except AgentFault as fault:
                log.warning("%s (after its last step)", fault)
                return

    def run(self) -> None:
        self.open()
        threading.Thread(target=self._watchdog, name="watchdog", daemon=True).start()
        try:
            log.info("agent %d: run %r, scenario %s (digest %s), in-neighbours %s, waiting at the start barrier",
                     self.i, self.env.run, self.opts.scenario, self.env.digest, list(self.union_in))
            self.barrier()
            if self._run_in_progress:
                self.join()
            self._event(EventKind.STARTED, f"agent {self.i} started ({self.dyn.controller} feedback)",
                        report=self.report)
            log.info("agent %d: every agent is ready, stepping %d steps of h = %g", self.i, self.spec.n_steps,
                     self.spec.h)
            self.result.status = AgentStatus.RUNNING
            self.result.write(self.cfg.result)
            final = self.run_steps()
            self.result.final_state = final.tolist()
            self.result.final_y = self.dyn.output(final).tolist()
            self.result.final_z = self.dyn.abstraction(final).tolist()
            if self.window[1] < self.spec.n_steps:  # open membership: this agent left the run
                self.step = self.window[1] + 1
                self.result.status = AgentStatus.LEFT
                self._event(EventKind.LEFT, f"agent {self.i} left after step {self.window[1]} "
                            f"(t = {self._t(self.window[1] + 1):g})")
                self.finish_leave(self.window[1] + 1)
            else:
                self.step = self.spec.n_steps
                self.result.status = AgentStatus.DONE
                self._event(EventKind.DONE, f"agent {self.i} done at step {self.spec.n_steps}")
                self.finish()
            rejected = self._rejected()
            if rejected:
                log.warning("agent %d: rejected messages: %s", self.i, rejected)
            log.info("agent %d: done, %d steps, %.0f steps/s", self.i, self.spec.n_steps,
                     self.result.steps_per_second or 0)
        except AgentFault as fault:
            stopped = isinstance(fault, Stopped)
            self.result.status = AgentStatus.STOPPED if stopped else AgentStatus.FAULT
            self.result.error, self.result.fault, self.result.culprit = str(fault), fault.kind, fault.culprit
            self._event(EventKind.STOPPED if stopped else EventKind.FAULT, str(fault), neighbour=fault.culprit,
                        fault=fault.kind)
            # tell the out-neighbours why, so they name the cause rather than this agent's silence
            self._send_abort(fault.kind or FaultKind.STOPPED, fault.culprit)
            raise
        finally:
            self._stopped.set()
            self.result.step = self.step
            self.result.t = self._t(self.step)
            self.result.rejected = self._rejected()
            self.result.rss_mb = rss_mb()
            if self.book is not None:
                self.result.membership = {"first": self.window[0], "last": self.window[1], "joined": self.joined_late,
                                          "edges": self.book.records()}
            self.result.write(self.cfg.result)
            self.close()

    def _rejected(self) -> dict[str, int]:
        out: Counter[str] = Counter()
        for (_, reason), n in self.rejected.items():
            out[str(reason)] += n
        return dict(out)

    def stop(self, fault: AgentFault) -> None:
        """Stop from another thread: the stepping thread raises ``fault`` at its next wait."""
        if self.session is None:  # not connected yet: nothing to close
            self.result.status, self.result.error, self.result.fault = AgentStatus.STOPPED, str(fault), fault.kind
            self.result.write(self.cfg.result)
            os._exit(130)
        if self.open_membership and self.phase == "stepping" and not self._leave_signalled:
            self._leave_signalled = True  # the first signal: leave at a step announced to the neighbours
            self.inbox.put("leave")
            return
        self.inbox.put("stop", fault)
        self._poke()


class ZenohExchange:
    """The lockstep kernel's exchange for one agent: publish my stage value, await my in-neighbours'."""

    def __init__(self, agent: Agent) -> None:
        self.agent = agent
        self.i = agent.i
        self.union_in = agent.union_in
        self.pub = agent.z_pub
        self.writer = agent.z_writer
        self.rounds = 0

    def exchange(self, step: int, stage: int, own: Mapping[int, np.ndarray]) -> Mapping[int, np.ndarray]:
        value = own[self.i].tolist()
        self.pub.put(self.writer.stage(step, stage, value))
        self.rounds += 1
        book = self.agent.book
        if book is None:
            return {j: self.agent.await_stage(j, step, stage) for j in self.union_in}
        if stage == 0:
            self.agent._sent.clear()
        self.agent._sent.append((step, stage, value))  # repeated while it waits (see Agent._await_slow)
        heard = {}
        for j in self.union_in:  # open membership: only live edges, and a departure is no value
            if book.live(self.i, j, step, stage):
                value = self.agent.await_stage(j, step, stage)
                if value is not None:
                    heard[j] = value
        return heard


class _TelemetryBuffer:
    """Rows of (t, y, z, u, V, gamma(|v|)) waiting to be published as one batch."""

    def __init__(self, dyn: LocalDynamics, writer: protocol.Writer, every: int, n_steps: int, h: float,
                 first: int = 0) -> None:
        self.dyn = dyn
        self.h = h
        self.writer = writer
        self.every = every
        self.n_steps = n_steps
        self.with_v = dyn.controller != "output"
        self._k0 = first  # the step of the first row of the next batch
        self._clear()

    def _clear(self) -> None:
        self.t: list[float] = []
        self.y: list[float] = []
        self.z: list[float] = []
        self.u: list[float] = []
        self.V: list[float] = []
        self.gv: list[float] = []

    def add(self, k: int, s: np.ndarray, v: np.ndarray, final: bool = False) -> bytes | None:
        """Add step k's row; return a packed batch when one is full (or k is this agent's last step)."""
        dyn = self.dyn
        self.t.append(k * self.h)
        self.y.extend(dyn.output(s).tolist())
        self.z.extend(dyn.abstraction(s).tolist())
        self.u.extend(dyn.control(s, v).tolist())
        if self.with_v:
            self.V.append(dyn.simulation_value(s))
            self.gv.append(dyn.gain_of(v))
        if len(self.t) < self.every and k < self.n_steps and not final:
            return None
        payload = self.writer.telemetry(self._k0, self.t, self.y, self.z, self.u, self.V if self.with_v else None,
                                        self.gv if self.with_v else None)
        self._k0 += len(self.t)
        self._clear()
        return payload


STOP_SIGNALS = {signal.SIGTERM, signal.SIGINT}


def _stop_on_signals(agent: Agent) -> None:
    """Deliver SIGTERM/SIGINT to a thread of their own, which wakes the stepping loop.

    A Python signal handler runs only when the main thread returns to the
    interpreter; so the signals are blocked in every thread (``cmd_agent``
    blocks them before any thread exists) and taken with ``sigwait`` here.
    """
    signal.pthread_sigmask(signal.SIG_BLOCK, STOP_SIGNALS)  # in case the caller did not

    def wait() -> None:
        signum = signal.sigwait(STOP_SIGNALS)
        agent.stop(Stopped(f"agent {agent.i}: stopped by {signal.Signals(signum).name} at step {agent.step}",
                           FaultKind.STOPPED))

    threading.Thread(target=wait, name="signals", daemon=True).start()


def run_agent(cfg: AgentConfig) -> int:
    """Entry point of ``consensus agent``: returns the process exit code."""
    result = AgentResult(agent=cfg.agent_id)
    try:
        spec = load_scenario(cfg.run.scenario, controller=cfg.run.controller, t_final=cfg.run.t_final)
        spec.agent(cfg.agent_id)
        dyn, report = compute_design(cfg, spec)
    except ConsensusError as err:
        log.error("%s", err)
        result.status, result.error = AgentStatus.INVALID, str(err)
        result.write(cfg.result)
        return 2
    agent = Agent(cfg, spec, dyn, report)
    _stop_on_signals(agent)
    try:
        agent.run()
        return 0
    except Stopped as stopped:
        log.warning("%s", stopped)
        return 130
    except AgentFault as fault:
        log.error("%s", fault)
        return 3
    except ConnectionError as err:
        log.error("agent %d: %s", cfg.agent_id, err)
        agent.result.status, agent.result.error = AgentStatus.FAULT, str(err)
        agent.result.fault = FaultKind.TRANSPORT
        agent.result.write(cfg.result)
        return 4
