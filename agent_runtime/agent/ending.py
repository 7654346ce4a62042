"""The clean end: an agent leaves only once its out-neighbours have every message of its they need.

After its last step an agent declares ``done/<i>`` and waits until each
out-neighbour has declared its own (it then has every final message of this
agent) or has left, at most ``stage_timeout``.  An agent that leaves a run in
progress (open membership) waits instead until each neighbour took the step
after its last one without it.
"""
from __future__ import annotations

import logging
import time
from collections.abc import Sequence

from agent_runtime.agent.link import Link
from agent_runtime.agent.receive import Receiver
from agent_runtime.contract import keys
from agent_runtime.contract.protocol import FaultKind
from agent_runtime.core.errors import AgentFault
from agent_runtime.core.membership import EdgeBook

log = logging.getLogger("consensus.agent")


def finish_done(agent_id: int, out_neighbours: Sequence[int], link: Link, receiver: Receiver,
                stage_timeout: float) -> None:
    """Declare ``done/<i>``; return once every out-neighbour is done or gone (at most ``stage_timeout``)."""
    link.declare_token(keys.done_key(link.env.run, agent_id))
    deadline = time.monotonic() + stage_timeout
    waiting = set(out_neighbours)
    presence = receiver.presence
    while True:
        waiting -= presence.done | presence.gone
        if not waiting:
            return
        if time.monotonic() > deadline:
            log.warning("agent %d: out-neighbours %s did not confirm the final step within %g s; leaving",
                        agent_id, sorted(waiting), stage_timeout)
            return
        try:
            receiver.wait_any(0.05)
        except AgentFault as fault:
            if fault.kind != FaultKind.CONFLICT:  # stopped, or a neighbour gone: nothing is missing
                log.warning("%s (after the last step)", fault)
                return
            log.error("%s (after the last step: the run cannot be trusted)", fault)


def finish_leave(agent_id: int, leave: int, neighbours: Sequence[int], book: EdgeBook, receiver: Receiver,
                 stage_timeout: float) -> None:
    """After its last step: leave once each neighbour took its step ``leave`` without it (or is gone)."""
    deadline = time.monotonic() + stage_timeout
    waiting = {o for o in neighbours if book.live(agent_id, o, leave - 1, 3)}
    while waiting and time.monotonic() < deadline:
        waiting = {o for o in waiting if receiver.slots.get(o, leave, 0) is None and o not in receiver.presence.gone}
        try:
            receiver.wait_any(0.05)
        except AgentFault as fault:
            log.warning("%s (after its last step)", fault)
            return
