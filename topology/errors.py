"""The root of the project's error family, at its lowest layer.

Every error is a ``ValueError`` subclass carrying the full list of problems
found, so that a user fixes an input in one pass instead of one error at a
time.  It lives here, in the package that imports nothing of ours, so that
``topology`` can raise it and every other package can extend it
(``agent_runtime.core.errors`` re-exports these and adds the rest of the family).
"""
from __future__ import annotations

from collections.abc import Iterable, Sequence


class ConsensusError(ValueError):
    """Base class: a list of problems, rendered one per line."""

    def __init__(self, problems: str | Sequence[str], *, header: str | None = None) -> None:
        if isinstance(problems, str):
            problems = [problems]
        self.problems: tuple[str, ...] = tuple(problems)
        self.header = header
        super().__init__(self._render())

    def _render(self) -> str:
        if len(self.problems) == 1 and not self.header:
            return self.problems[0]
        head = self.header or f"{len(self.problems)} problems"
        return head + ":\n" + "\n".join(f"  - {p}" for p in self.problems)


class ShapeError(ConsensusError):
    """A matrix or vector has the wrong shape or is not finite."""


class GraphError(ConsensusError):
    """A graph or switching schedule is unusable (connectivity, balance, ...)."""


def raise_if(problems: Iterable[str], cls: type[ConsensusError], header: str | None = None) -> None:
    """Raise ``cls`` listing every problem, if there is any."""
    problems = list(problems)
    if problems:
        raise cls(problems, header=header)
