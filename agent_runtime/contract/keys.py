"""Every Zenoh key expression of the runtime, built and parsed in one place.

| key expression                          | who writes      | who reads               | what                                |
|-----------------------------------------|-----------------|-------------------------|-------------------------------------|
| consensus/<run>/z/<i>                   | agent i         | i's out-neighbours      | stage values of z_i, hellos, abort  |
| consensus/<run>/telemetry/<i>           | agent i         | the monitor, launcher   | batches of y, z, u, V per step      |
| consensus/<run>/event/<i>               | agent i         | the monitor, launcher   | typed events (start, fault, done)   |
| consensus/<run>/alive/<i>/<digest>      | agent i (token) | every agent, monitor    | presence + scenario digest          |
| consensus/<run>/ready/<i>               | agent i (token) | every agent             | a hello came from every in-neighbour|
| consensus/<run>/done/<i>                | agent i (token) | i's in-neighbours       | i has every final message it needs  |
| consensus/<run>/monitor/<digest>        | monitor (token) | every agent             | the monitor is listening            |

Agents subscribe to ``z/<j>`` of each in-neighbour j separately, never to
``z/*``: a wildcard would deliver every agent's traffic to every agent
(O(N^2) work, see the shared notes), and the access-control policy of secure
mode allows exactly these keys.
"""
from __future__ import annotations

import enum
import re
from dataclasses import dataclass

PREFIX = "consensus"
MAX_RUN_ID = 64
_RUN_ID = re.compile(r"^[A-Za-z0-9_][A-Za-z0-9_.-]*$")


def check_run_id(run_id: str) -> str:
    """A run id is one chunk of a key expression and one file name: letters, digits, ``_ . -``.

    It may not start with ``.`` or ``-`` (no hidden files, no option look-alikes,
    no ``..``) and has at most ``MAX_RUN_ID`` characters.
    """
    problems = []
    if not isinstance(run_id, str) or not _RUN_ID.match(run_id):
        problems.append("must be letters, digits, '_', '.' or '-', not starting with '.' or '-' "
                        "(it is one chunk of a Zenoh key expression and a file name)")
    elif len(run_id) > MAX_RUN_ID:
        problems.append(f"has {len(run_id)} characters, at most {MAX_RUN_ID} are allowed")
    if problems:
        shown = run_id if len(str(run_id)) <= 80 else str(run_id)[:77] + "..."
        raise ValueError(f"run id {shown!r} " + "; ".join(problems))
    return run_id


def run_id_from(name: str) -> str:
    """A valid run id made from a free-form name (scenario name or file stem)."""
    cleaned = "".join(c if (c.isascii() and c.isalnum()) or c in "_.-" else "-" for c in name).lstrip(".-")
    return cleaned[:MAX_RUN_ID - 24] or "run"  # room for the launcher's -<time>-<random> suffix


def z_key(run: str, agent: int) -> str:
    return f"{PREFIX}/{run}/z/{agent}"


def telemetry_key(run: str, agent: int) -> str:
    return f"{PREFIX}/{run}/telemetry/{agent}"


def telemetry_all(run: str) -> str:
    return f"{PREFIX}/{run}/telemetry/*"


def event_key(run: str, agent: int) -> str:
    return f"{PREFIX}/{run}/event/{agent}"


def event_all(run: str) -> str:
    return f"{PREFIX}/{run}/event/*"


def alive_key(run: str, agent: int, digest: str) -> str:
    return f"{PREFIX}/{run}/alive/{agent}/{digest}"


def ready_key(run: str, agent: int) -> str:
    return f"{PREFIX}/{run}/ready/{agent}"


def done_key(run: str, agent: int) -> str:
    return f"{PREFIX}/{run}/done/{agent}"


def monitor_key(run: str, digest: str) -> str:
    return f"{PREFIX}/{run}/monitor/{digest}"


def tokens_all(run: str) -> str:
    """Every liveliness token of a run (what the monitor and the launcher watch, and agents with open membership)."""
    return f"{PREFIX}/{run}/**"


def agent_tokens(run: str, agent: int) -> str:
    """Every token of one agent (alive, ready, done): what a lockstep agent watches of each neighbour."""
    return f"{PREFIX}/{run}/*/{agent}/**"


def monitor_tokens(run: str) -> str:
    """The monitor's token, whatever digest it announces."""
    return f"{PREFIX}/{run}/monitor/*"


class TokenKind(enum.StrEnum):
    ALIVE = "alive"
    READY = "ready"
    DONE = "done"
    MONITOR = "monitor"


@dataclass(frozen=True)
class Token:
    """A parsed liveliness token: its kind, the agent (0 for the monitor) and the digest if any."""

    kind: TokenKind
    agent: int
    digest: str | None


def parse_token(key: str, run: str) -> Token | None:
    """A token key of run ``run`` -> ``Token``; None for anything else (ignored, never trusted)."""
    parts = key.split("/")
    if len(parts) < 4 or parts[0] != PREFIX or parts[1] != run:
        return None
    kind, rest = parts[2], parts[3:]
    try:
        if kind == TokenKind.MONITOR and len(rest) == 1:
            return Token(TokenKind.MONITOR, 0, rest[0])
        if kind == TokenKind.ALIVE and len(rest) == 2:
            return Token(TokenKind.ALIVE, _agent_id(rest[0]), rest[1])
        if kind in (TokenKind.READY, TokenKind.DONE) and len(rest) == 1:
            return Token(TokenKind(kind), _agent_id(rest[0]), None)
    except ValueError:
        return None
    return None


def key_agent(key: str) -> int | None:
    """The agent id in the last chunk of ``.../telemetry/<i>``, ``.../event/<i>`` or ``.../z/<i>``."""
    try:
        return _agent_id(key.rsplit("/", 1)[1])
    except (IndexError, ValueError):
        return None


def _agent_id(chunk: str) -> int:
    if not chunk.isdigit() or len(chunk) > 10:  # no signs, no spaces, no 10**400
        raise ValueError(chunk)
    return int(chunk)
