"""What the lockstep kernel sees of the network: publish my stage value, return my in-neighbours'.

``core.lockstep.run_lockstep`` steps one member (this agent) through an
``Exchange``; this one publishes on ``z/<i>`` and waits through the
departure policy (``departure.py``), which knows what a missing value means.
"""
from __future__ import annotations

from collections.abc import Callable, Mapping, Sequence

import numpy as np

from agent_runtime.contract import protocol
from agent_runtime.core.membership import EdgeBook

#: (j, step, stage) -> j's stage value, or None when j's edge ended there
AwaitStage = Callable[[int, int, int], "tuple[float, ...] | None"]


class ZenohExchange:
    """The lockstep kernel's exchange for one agent over its Zenoh link."""

    def __init__(self, agent_id: int, in_neighbours: Sequence[int], put: Callable[[bytes], None],
                 writer: protocol.Writer, await_stage: AwaitStage, book: EdgeBook | None = None,
                 sent: list | None = None) -> None:
        self.i = agent_id
        self.in_neighbours = tuple(in_neighbours)
        self.put = put
        self.stage_message = writer.stage
        self.await_stage = await_stage
        self.book = book  # open membership: only live edges count
        self.sent = sent  # open membership: this step's values, repeated while the agent waits
        self.rounds = 0

    def exchange(self, step: int, stage: int, own: Mapping[int, np.ndarray]) -> Mapping[int, tuple[float, ...]]:
        value = own[self.i].tolist()
        self.put(self.stage_message(step, stage, value))
        self.rounds += 1
        if self.book is None:
            wait = self.await_stage
            return {j: wait(j, step, stage) for j in self.in_neighbours}
        if stage == 0:
            self.sent.clear()
        self.sent.append((step, stage, value))
        heard = {}
        for j in self.in_neighbours:  # open membership: only live edges, and a departure is no value
            if self.book.live(self.i, j, step, stage):
                got = self.await_stage(j, step, stage)
                if got is not None:
                    heard[j] = got
        return heard
