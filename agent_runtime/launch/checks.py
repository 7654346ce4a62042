"""One check of a run's verdict, typed (``verdict.py`` computes them; ``async_checks.py`` those of timing async)."""
from __future__ import annotations

import enum
from collections.abc import Mapping
from dataclasses import dataclass, field
from typing import Any


class CheckKind(enum.StrEnum):
    AGENT = "agent"
    MESSAGES = "messages"
    COMPONENT = "component"
    INVARIANT = "invariant"
    RECORDING = "recording"
    VIEWER = "viewer"
    REFERENCE = "reference"
    FLOWS = "flows"  # timing async: target, drift after the flush, in flight, counters
    REPLAY = "replay"  # timing async: every trajectory from its recorded inputs, bit for bit


@dataclass(frozen=True)
class Check:
    """One check of a run: what it is about, its figures, the lines it shows, and why it failed (if it did)."""

    kind: CheckKind
    name: str  # what it is about: "agent 3", "component [1, 2]", "recording runs/r.rrd", ...
    figures: Mapping[str, Any] = field(default_factory=dict)
    shown: tuple[str, ...] = ()  # its lines in the summary, above FAILED
    failures: tuple[str, ...] = ()  # why it failed, one entry per cause; empty when it passed

    @property
    def passed(self) -> bool:
        return not self.failures


__all__ = ["Check", "CheckKind"]
