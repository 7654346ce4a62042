"""The replay of an asynchronous run: each agent's recorded inputs reproduce its trajectory bit for bit.

Pure.  There is no centralized reference for an asynchronous run (no two runs deliver the same
messages at the same moments), but each agent's own trajectory is a function of its initial state
and the neighbour values it used: its record says, for every step and settle, which message
(sender, incarnation, sequence) of each neighbour it held.  Feeding exactly those messages to a
fresh ``AsyncAgent`` and stepping it reproduces what the agent computed, to the last bit, because
the replay runs the very code the agent ran.

* ``replay_agent``: one agent, its neighbours' messages looked up in what they published;
* ``replay_network``: every agent from the records alone: the messages an agent used are rebuilt
  by replaying their senders first, in causal order (a message is used after it was sent), so a
  record that names a message no one published, or that goes back, is found and named.
"""
from __future__ import annotations

from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass

import numpy as np

from agent_runtime.core.async_flows import AsyncAgent, AsyncRecord, AsyncSetup, FlowMessage, Receipt, Used, Value
from agent_runtime.core.errors import ConsensusError

MessageOf = Callable[[int, int, int], FlowMessage | None]  # (sender, incarnation, sequence) -> its message


class ReplayError(ConsensusError):
    """A record that cannot be replayed: it names a message nobody sent, or one that goes back."""


@dataclass(frozen=True)
class Replayed:
    """What the replay computed for one agent."""

    id: int
    states: np.ndarray  # (steps + 1, size): s_i after k steps
    published: tuple[FlowMessage, ...]
    settle_z: tuple[Value, ...]
    final_z: Value


def same_bits(a: np.ndarray, b: np.ndarray) -> bool:
    """Equal to the last bit (shape, every float's bytes: -0.0 and 0.0 differ, NaN equals itself)."""
    a, b = np.asarray(a, dtype=float), np.asarray(b, dtype=float)
    return a.shape == b.shape and a.tobytes() == b.tobytes()


class _Replayer:
    """One agent replayed entry by entry (its steps, then its settles)."""

    def __init__(self, setup: AsyncSetup, s0: np.ndarray, record: AsyncRecord) -> None:
        if record.agent != setup.id:
            raise ReplayError(f"the record of agent {record.agent} was given for agent {setup.id}")
        if len(record.steps) > setup.n_steps - setup.first:
            raise ReplayError(f"agent {setup.id}: its record has {len(record.steps)} steps, more than its "
                              f"{setup.n_steps - setup.first}")
        self.agent = AsyncAgent(setup, s0)
        self.entries = [(True, u) for u in record.steps] + [(False, u) for u in record.settles]
        self.at = 0
        self.states = [self.agent.s.copy()]
        self.settle_z: list[Value] = []

    @property
    def done(self) -> bool:
        return self.at == len(self.entries)

    def missing(self, message_of: MessageOf) -> tuple[int, int, int] | None:
        """The first message the next entry uses that is not available yet (None: all are)."""
        for used in self.entries[self.at][1]:
            if message_of(*used) is None:
                return used
        return None

    def advance(self, message_of: MessageOf) -> None:
        is_step, used = self.entries[self.at]
        if not is_step and not self.agent.stopped:
            raise ReplayError(f"agent {self.agent.setup.id}: its record settles after {self.agent.k} of its "
                              f"{self.agent.setup.n_steps} steps")
        _feed(self.agent, used, message_of)
        if is_step:
            self.agent.step()
            self.states.append(self.agent.s.copy())
        else:
            self.agent.settle()
            self.settle_z.append(self.agent.z)
        self.at += 1

    def result(self) -> Replayed:
        return Replayed(id=self.agent.setup.id, states=np.array(self.states), published=tuple(self.agent.published),
                        settle_z=tuple(self.settle_z), final_z=self.agent.z)


def _feed(agent: AsyncAgent, used: Used, message_of: MessageOf) -> None:
    """Make the agent's inbox hold exactly ``used``: a neighbour it held and no longer uses was dropped."""
    named = {j for j, _, _ in used}
    for j in [j for j in agent.held if j not in named]:
        agent.drop(j)
    for j, inc, seq in used:
        msg = message_of(j, inc, seq)
        if msg is None:
            raise ReplayError(f"agent {agent.setup.id}, step {agent.k}: its record names message {seq} of agent "
                              f"{j} (incarnation {inc}), which was not published")
        receipt = agent.receive(msg)
        if receipt not in (Receipt.NEW, Receipt.DUPLICATE):
            raise ReplayError(f"agent {agent.setup.id}, step {agent.k}: its record names message {seq} of agent "
                              f"{j} (incarnation {inc}), which it could not have used ({receipt.value})")


def replay_agent(setup: AsyncSetup, s0: np.ndarray, record: AsyncRecord, message_of: MessageOf) -> Replayed:
    """Agent ``setup.id`` from its initial state and its record, its neighbours' messages from ``message_of``."""
    r = _Replayer(setup, s0, record)
    while not r.done:
        r.advance(message_of)
    return r.result()


def published_lookup(published: Mapping[int, Sequence[FlowMessage]],
                     incarnations: Mapping[int, int] | None = None) -> MessageOf:
    """``message_of`` over what each agent published (its messages by sequence)."""
    def message_of(j: int, inc: int, seq: int) -> FlowMessage | None:
        msgs = published.get(j, ())
        first = msgs[0].seq if msgs else 0  # a scheduled joiner's messages begin at the step it entered at
        if (incarnations or {}).get(j, inc) != inc or not 0 <= seq - first < len(msgs):
            return None
        msg = msgs[seq - first]
        return msg if msg.incarnation == inc and msg.seq == seq else None
    return message_of


def replay_network(setups: Mapping[int, AsyncSetup], s0: Mapping[int, np.ndarray],
                   records: Mapping[int, AsyncRecord]) -> dict[int, Replayed]:
    """Every agent from its initial state and its record alone, in causal order; ``ReplayError`` if impossible."""
    missing = sorted(set(setups) - set(records))
    if missing:
        raise ReplayError(f"no record for agent(s) {missing}")
    replayers = {i: _Replayer(setups[i], s0[i], records[i]) for i in sorted(setups)}
    message_of = published_lookup({i: r.agent.published for i, r in replayers.items()},
                                  {i: setups[i].incarnation for i in setups})
    while not all(r.done for r in replayers.values()):
        progress = False
        for r in replayers.values():
            while not r.done and r.missing(message_of) is None:
                r.advance(message_of)
                progress = True
        if not progress:
            stuck = [(i, r.agent.k, r.missing(message_of)) for i, r in replayers.items() if not r.done]
            raise ReplayError([f"agent {i}, step {k}: waits for message {seq} of agent {j} (incarnation {inc}), "
                               f"which its sender's record never publishes before it needs it"
                               for i, k, (j, inc, seq) in stuck],
                              header=f"the records of {len(stuck)} agent(s) cannot be replayed in causal order")
    return {i: r.result() for i, r in replayers.items()}
