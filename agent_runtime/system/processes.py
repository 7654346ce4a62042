"""Small process-level helpers: free TCP ports on the loopback interface, children that die with us.

Their own module so that every part of the project (the launcher, an agent,
the viewer's screenshot, the tests) can use them without importing the launcher.
"""
from __future__ import annotations

import ctypes
import signal
import socket


def free_port() -> int:
    """A TCP port on 127.0.0.1 that was free a moment ago (the OS picks it: bind to port 0).

    Another process may take it before the caller binds it; good enough for
    tests and for a viewer started right away.
    """
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def ephemeral_range() -> tuple[int, int]:
    """The ports the kernel hands out to outgoing connections and to ``bind(port 0)`` (Linux; else a default)."""
    try:
        lo, hi = (int(x) for x in open("/proc/sys/net/ipv4/ip_local_port_range").read().split())
        return lo, hi
    except (OSError, ValueError):
        return 32768, 60999


def free_listen_ports(n: int, *, host: str = "127.0.0.1", attempts: int = 20) -> list[int]:
    """n distinct TCP ports that were free a moment ago, below the kernel's ephemeral range.

    For listeners that bind later (an agent's direct session, after its
    design): a port from ``free_port`` lies in the ephemeral range, where any
    outgoing connection made meanwhile (a neighbour dialing, another test) may
    take it first; seen here at 16 agents.  Below that range only listeners
    compete.  Falls back to ``free_port`` when the range leaves no room.
    """
    import random

    lo, _ = ephemeral_range()
    first = 10000
    if lo - first < 4 * n:
        return [free_port() for _ in range(n)]
    picked: list[int] = []
    pool = random.sample(range(first, lo), min(lo - first, 4 * n + 64 * attempts))
    for port in pool:
        if len(picked) == n:
            break
        with socket.socket() as s:
            try:
                s.bind((host, port))
            except OSError:
                continue
        picked.append(port)
    if len(picked) < n:
        raise OSError(f"found only {len(picked)} of {n} free ports between {first} and {lo} on {host}")
    return picked


def die_with_parent() -> None:
    """In a child between fork and exec: get SIGTERM when the parent dies, even by SIGKILL (Linux)."""
    try:
        ctypes.CDLL("libc.so.6", use_errno=True).prctl(1, signal.SIGTERM)  # PR_SET_PDEATHSIG
    except (OSError, AttributeError):
        pass


__all__ = ["die_with_parent", "free_port"]
