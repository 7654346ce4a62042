"""One family of exceptions for the whole project.

The root (``ConsensusError``, a ``ValueError`` listing every problem found),
``ShapeError``, ``GraphError`` and ``raise_if`` are defined in
``topology.errors`` (the lowest layer, which imports nothing of ours) and
re-exported here.  ``AgentFault`` is the runtime family (a neighbour died, a
stage timed out, a conflicting message) and is a ``RuntimeError`` because
nothing the user typed is wrong.
"""
from __future__ import annotations

from topology.errors import ConsensusError, GraphError, ShapeError, raise_if

__all__ = ["AgentFault", "AssumptionError", "ConsensusError", "DesignError", "GraphError", "ScenarioError",
           "ShapeError", "WireError", "raise_if"]


class AssumptionError(ConsensusError):
    """A plant breaks an assumption of the paper (minimality, zero at s = 0)."""


class DesignError(ConsensusError):
    """A gain cannot be designed, or a given gain does not do its job."""


class ScenarioError(ConsensusError):
    """A scenario file is malformed: names the file and the key."""


class WireError(ConsensusError):
    """A message that arrived is malformed, foreign or out of order.

    ``reason`` is a :class:`agent_runtime.contract.protocol.Reject` member: receivers
    count and classify by it, never by the text.
    """

    def __init__(self, reason, detail: str) -> None:
        self.reason = reason
        super().__init__(detail)


class ViewerError(ConsensusError):
    """The real Rerun viewer failed: it crashed, did not answer, or reported a broken view."""


class ViewerUnavailable(ViewerError):
    """This machine cannot run the real Rerun viewer (no usable graphics adapter, no executable)."""


class AgentFault(RuntimeError):
    """A running agent had to stop: a neighbour died or went silent, a conflict, a signal.

    ``kind`` is a :class:`agent_runtime.contract.protocol.FaultKind` member and
    ``culprit`` the agent it names (None when it names none); both travel in
    the fault event and the result file, so nobody parses the text.
    """

    def __init__(self, text: str, kind=None, culprit: int | None = None) -> None:
        super().__init__(text)
        self.kind = kind
        self.culprit = culprit
