"""Small process-level helpers: free TCP ports on the loopback interface, children that die with us,
and stopping children, each with its process group.

Their own module so that every part of the project (the launcher, an agent,
the viewer, the tests, the benchmarks) can use them without importing the launcher.
"""
from __future__ import annotations

import ctypes
import os
import signal
import socket
import subprocess
import time
from collections.abc import Iterable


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


def _signal_group(proc: subprocess.Popen, sig: int) -> None:
    try:
        os.killpg(proc.pid, sig)
    except (ProcessLookupError, PermissionError):  # the group is gone already
        pass


def stop_process_groups(procs: Iterable[subprocess.Popen], grace: float = 3.0, *, term: bool = True,
                        sweep: bool = False) -> None:
    """Stop each child and the processes of its group; every child is reaped when this returns.

    Each child must lead a process group of its own (``start_new_session=True``),
    so that what it started goes with it.  ``term``: SIGTERM first and give the
    children ``grace`` seconds in all to exit (they may clean up: close a
    recording, write a result); then SIGKILL the groups of those still running.
    ``term=False``: SIGKILL at once.  ``sweep``: SIGKILL every child's group in
    the end, also of children that exited by themselves (members of a group
    may outlive its leader).
    """
    procs = list(procs)
    live = [p for p in procs if p.poll() is None]
    if term:
        for p in live:
            _signal_group(p, signal.SIGTERM)
        deadline = time.monotonic() + grace
        for p in live:
            try:
                p.wait(timeout=max(0.0, deadline - time.monotonic()))
            except subprocess.TimeoutExpired:
                pass
    for p in procs if sweep else live:
        if sweep or p.poll() is None:
            _signal_group(p, signal.SIGKILL)
    for p in live:
        p.wait()


__all__ = ["die_with_parent", "free_port", "stop_process_groups"]
