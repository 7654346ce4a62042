"""The start barrier: no message of step 0 is lost, whatever order the processes start in.

  1. subscribe to every in-neighbour, then declare ``alive/<i>/<digest>`` (the link does both);
  2. publish hellos (step -1) on ``z/<i>`` and ``telemetry/<i>``;
  3. once a hello came from every in-neighbour, declare ``ready/<i>``;
  4. start when every agent it needs is ready (and the monitor's token is there).

In the lockstep an agent needs its neighbours: once its out-neighbours are
ready (each subscribed to it: its hello came) none of its messages of step 0
is lost, and the rounds then hold it to their pace.  It watches only their
tokens (``Link.watch``): with every agent watching all 3N tokens of the run a
256-agent start spent a quarter of its CPU forwarding and reading them.  The
monitor still declares its token only once every agent's telemetry hello came,
so a watched run starts when all of it is there.  A barrier that gives up asks
once for every token of the run, to name who is missing.

With open membership an agent watches every token: the run starts without its
scheduled joiners (they enter at their step), and an agent that finds the
others already stepping leaves the barrier to join the run in progress
(``joining.py``).
"""
from __future__ import annotations

import time
from collections.abc import Collection, Sequence

from agent_runtime.agent.link import Link
from agent_runtime.agent.receive import Receiver
from agent_runtime.contract import keys
from agent_runtime.contract.protocol import FaultKind, ids_text
from agent_runtime.core.errors import AgentFault

HELLO_PERIOD = 0.02  # s between the first barrier hellos
#: s between later hellos: the period grows by half each time up to this.  Every agent's telemetry hello
#: crosses the router to the monitor (and the launcher's progress): at 0.02 s, 256 agents sent 25 600
#: messages/s through it while the rest of them were still trying to connect.
HELLO_MAX = 0.25
REFRESH_PERIOD = 0.5  # s before the first liveliness query at the barrier (a pushed token can be missed under load)
#: s between later queries: the period doubles up to this.  Each query is answered with every token of the run,
#: 2N of them, so N agents asking every 0.5 s cost the router O(N^2) replies per second (262 000 at N = 256).
REFRESH_MAX = 8.0
#: missing agents up to which a query asks for their ready tokens one by one, not for every token of the run
REFRESH_FEW = 8


def start_barrier(*, agent_id: int, ids: Sequence[int], need: Collection[int], in_neighbours: Sequence[int],
                  out_neighbours: Sequence[int], link: Link, receiver: Receiver, timeout: float, want_monitor: bool,
                  run_in_progress=lambda: False) -> None:
    """Return when every agent of ``need`` is ready and the monitor is there (or the run is already going).

    Raises an ``AgentFault`` (``BARRIER``) naming what is missing after ``timeout`` seconds, or
    (``ABORTED``) as soon as an in-neighbour gave up.

    The hellos stop once no one needs them: an out-neighbour declares its ready token only after a
    hello of each of its in-neighbours came, so once every out-neighbour of ``need`` is ready, this
    agent's hellos have all arrived; and the monitor declares its token only after every agent's
    telemetry hello came.  A long wait at the barrier (a large run still starting) then costs the
    waiting agents no messages, only tokens.
    """
    ready_declared = False
    deadline = time.monotonic() + timeout
    refresh_period = REFRESH_PERIOD
    next_refresh = time.monotonic() + refresh_period
    need = set(need)
    in_set = {j for j in in_neighbours if j in need}
    run = link.env.run
    p = receiver.presence
    hello_period = HELLO_PERIOD
    seen_at_refresh = 0
    out_set = {j for j in out_neighbours if j in need}
    first = True
    next_hello = time.monotonic()
    while True:
        # hellos by the clock, not per wake-up: every token of the run wakes this loop (3N of them), and a
        # hello per wake-up sent 83 000 telemetry hellos through the router during a 256-agent start
        if time.monotonic() >= next_hello:
            if first or not out_set <= p.ready:
                link.put_z(link.z_writer.hello())
            if want_monitor and (first or not p.monitor):
                link.put_telemetry(link.tel_writer.telemetry_hello())
            first = False
            next_hello = time.monotonic() + hello_period
            hello_period = min(1.5 * hello_period, HELLO_MAX)
        receiver.wait_any(max(0.0, next_hello - time.monotonic()))
        if not ready_declared and receiver.slots.hello >= in_set:
            link.declare_token(keys.ready_key(run, agent_id))
            ready_declared = True
        for j, a in receiver.aborted.items():  # an in-neighbour gave up before the start: so must we
            raise AgentFault(f"agent {agent_id}: in-neighbour agent {j} gave up at the start barrier ({a.fault}"
                             + (f" because of agent {a.culprit}" if a.culprit is not None else "")
                             + f") in run {run!r}: " + _why(agent_id, ids, in_neighbours, link, receiver, want_monitor)
                             + "; stopping", FaultKind.ABORTED, j)
        if run_in_progress():
            return  # the others already step: this agent joins (joining.Membership.join)
        if p.ready >= need and (p.monitor or not want_monitor):
            return
        now = time.monotonic()
        if now > next_refresh:
            seen = len(p.alive) + len(p.ready)
            wanted = refresh_keys(run, need - p.ready, p.monitor or not want_monitor, link.env.digest,
                                  progressed=seen > seen_at_refresh,
                                  few=REFRESH_FEW if link.watch is None else len(need))
            if wanted:
                link.refresh_tokens(wanted)
            seen_at_refresh = seen
            refresh_period = min(2 * refresh_period, REFRESH_MAX)
            next_refresh = now + refresh_period
        if now > deadline:
            raise AgentFault(f"agent {agent_id}: start barrier timed out after {timeout:g} s in run {run!r}: "
                             + _why(agent_id, ids, in_neighbours, link, receiver, want_monitor), FaultKind.BARRIER)


def refresh_keys(run: str, lacking: Collection[int], monitor_seen: bool, digest: str, progressed: bool,
                 few: int = REFRESH_FEW) -> list[str]:
    """What a barrier's liveliness query asks for: the ready tokens it lacks, one by one, up to ``few`` of them;
    every token of the run only when more are lacking and none came since the last query (each such query is
    answered with all 3N tokens: at N = 256, 256 agents asking so loaded the router and the machine until links
    dropped).  An agent that watches only its neighbours passes their number: it never asks for all."""
    if len(lacking) <= few:
        return [keys.ready_key(run, j) for j in sorted(lacking)] + ([] if monitor_seen else
                                                                    [keys.monitor_key(run, digest)])
    return [] if progressed else [keys.tokens_all(run)]


def _why(agent_id: int, ids: Sequence[int], in_neighbours: Sequence[int], link: Link, receiver: Receiver,
         want_monitor: bool) -> str:
    """``missing`` for a barrier that gives up; one that watched only its neighbours first asks who of the whole
    run is there (one liveliness query, 3N replies, once), so that it names the missing agents wherever they are."""
    if link.watch is None:
        return missing(agent_id, ids, in_neighbours, receiver, want_monitor)
    everyone = link.tokens_now(keys.tokens_all(link.env.run), timeout=2.0)
    if everyone is None:  # the query failed: say what its own tokens show
        ids = [j for j in ids if j in link.watch]
    return missing(agent_id, ids, in_neighbours, receiver, want_monitor, everyone)


def missing(agent_id: int, ids: Sequence[int], in_neighbours: Sequence[int], receiver: Receiver,
            want_monitor: bool, everyone: Sequence[keys.Token] | None = None) -> str:
    """What the barrier still waits for, in words; ``everyone``: the run's tokens from a query, beside the watched."""
    p = receiver.presence
    digest = receiver.env.digest
    alive, ready, foreign = set(p.alive), set(p.ready), dict(p.foreign)
    for t in everyone or ():
        if t.agent not in p.ids:  # a token of no agent of the scenario counts for nothing (as in Presence)
            continue
        if t.kind is keys.TokenKind.ALIVE and t.digest == digest:
            alive.add(t.agent)
        elif t.kind is keys.TokenKind.ALIVE:
            foreign.setdefault(t.agent, t.digest)
        elif t.kind is keys.TokenKind.READY:
            ready.add(t.agent)
    parts = []
    absent = sorted(set(ids) - alive)
    if absent:
        parts.append(f"agents {ids_text(absent)} are not present")
    not_ready = sorted(set(ids) - ready - set(absent))
    if not_ready:
        parts.append(f"agents {ids_text(not_ready)} are not ready (no hello from all their in-neighbours)")
    unheard = sorted(set(in_neighbours) - receiver.slots.hello)
    if unheard:
        parts.append(f"no hello reached this agent from its in-neighbours {ids_text(unheard)}")
    for j, other in sorted(foreign.items()):
        parts.append(f"agent {j} runs scenario digest {other}, this agent has {digest}: start every "
                     "agent with the same scenario file and the same options")
    if want_monitor and not p.monitor:
        parts.append("the monitor is not present (start `consensus monitor`, or pass --no-monitor)")
    return "; ".join(parts) or "unknown (every token was seen)"
