"""The few mutable facts every part of the agent reads: where the stepping thread is."""
from __future__ import annotations

import enum
from dataclasses import dataclass


class Phase(enum.Enum):
    BARRIER = "barrier"  # at the start barrier
    WAITING = "waiting"  # a scheduled joiner waiting for the run to come near its first step
    STEPPING = "stepping"
    FINISHED = "finished"


@dataclass
class Position:
    """The step the stepping thread is at (or about to take), and its phase; ``h`` turns steps into times."""

    h: float
    step: int = 0
    phase: Phase = Phase.BARRIER

    def t(self, step: int | None = None) -> float:
        return (self.step if step is None else step) * self.h
