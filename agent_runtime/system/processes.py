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


def die_with_parent() -> None:
    """In a child between fork and exec: get SIGTERM when the parent dies, even by SIGKILL (Linux)."""
    try:
        ctypes.CDLL("libc.so.6", use_errno=True).prctl(1, signal.SIGTERM)  # PR_SET_PDEATHSIG
    except (OSError, AttributeError):
        pass


__all__ = ["die_with_parent", "free_port"]
