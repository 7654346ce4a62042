"""Every Zenoh key expression of the runtime, built in one place.

| key expression                          | who writes      | who reads               | what                           |
|-----------------------------------------|-----------------|-------------------------|--------------------------------|
| consensus/<run>/z/<i>                   | agent i         | i's out-neighbours      | stage values of z_i (lockstep) |
| consensus/<run>/telemetry/<i>           | agent i         | the monitor             | batches of y, z, u, V per step |
| consensus/<run>/event/<i>               | agent i         | the monitor, launcher   | start, fault, end              |
| consensus/<run>/alive/<i>/<digest>      | agent i (token) | every agent, monitor    | liveliness + scenario digest   |
| consensus/<run>/monitor/<digest>        | monitor (token) | every agent             | the monitor is listening       |

Agents subscribe to ``z/<j>`` of each in-neighbour j separately, never to
``z/*``: a wildcard would deliver every agent's traffic to every agent
(O(N^2) work, see the shared notes).
"""
from __future__ import annotations

import re

PREFIX = "consensus"
_RUN_ID = re.compile(r"^[A-Za-z0-9_.-]+$")


def check_run_id(run_id: str) -> str:
    """A run id is one chunk of a key expression: letters, digits, ``_ . -``."""
    if not _RUN_ID.match(run_id):
        raise ValueError(f"run id {run_id!r} must be letters, digits, '_', '.' or '-' "
                         "(it is one chunk of a Zenoh key expression)")
    return run_id


def run_id_from(name: str) -> str:
    """A valid run id made from a free-form name (scenario name or file stem)."""
    return "".join(c if c.isalnum() or c in "_.-" else "-" for c in name) or "run"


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


def alive_all(run: str) -> str:
    return f"{PREFIX}/{run}/alive/**"


def monitor_key(run: str, digest: str) -> str:
    return f"{PREFIX}/{run}/monitor/{digest}"


def monitor_all(run: str) -> str:
    return f"{PREFIX}/{run}/monitor/*"


def parse_alive(key: str) -> tuple[int, str] | None:
    """``consensus/<run>/alive/<i>/<digest>`` -> (i, digest), None if not of that form."""
    parts = key.split("/")
    if len(parts) != 5 or parts[2] != "alive":
        return None
    try:
        return int(parts[3]), parts[4]
    except ValueError:
        return None


def parse_last_id(key: str) -> int | None:
    """The agent id in the last chunk of ``.../telemetry/<i>`` or ``.../event/<i>``."""
    try:
        return int(key.rsplit("/", 1)[1])
    except (IndexError, ValueError):
        return None
