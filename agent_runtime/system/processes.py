"""Small process-level helpers: free TCP ports on the loopback interface, children that die with us,
stopping children, each with its process group, and who a process is (so that a signal meant for
one of our children never reaches a stranger).

Their own module so that every part of the project (the launcher, an agent,
the viewer, the tests, the benchmarks) can use them without importing the launcher.
"""
from __future__ import annotations

import ctypes
import os
import signal
import socket
import subprocess
import sys
import time
from collections.abc import Iterable
from dataclasses import dataclass
from pathlib import Path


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


#: ``LO-HI``: the ports ``free_listen_ports`` picks from (default: 10000 to the kernel's ephemeral range).  Two
#: runs started at once on one machine pick at random from the same range and may both take a port in the
#: seconds before their agents bind it; give each its own range and they cannot.
LISTEN_PORTS_ENV = "CONSENSUS_LISTEN_PORTS"


def listen_port_range(environ=os.environ) -> tuple[int, int]:
    """The ports ``[lo, hi)`` listeners are picked from: ``CONSENSUS_LISTEN_PORTS=LO-HI``, else 10000 up to the
    kernel's ephemeral range (where outgoing connections take ports).  A malformed value: ValueError naming it."""
    text = environ.get(LISTEN_PORTS_ENV)
    if not text:
        return 10000, ephemeral_range()[0]
    try:
        lo, hi = (int(x) for x in text.split("-"))
    except ValueError:
        lo = hi = -1
    if not 1024 <= lo < hi <= 65536:
        raise ValueError(f"{LISTEN_PORTS_ENV}={text!r}: expected LO-HI with 1024 <= LO < HI <= 65536, "
                         "for example 20000-24000")
    return lo, hi


def free_listen_ports(n: int, *, host: str = "127.0.0.1", attempts: int = 20) -> list[int]:
    """n distinct TCP ports that were free a moment ago, from ``listen_port_range`` (below the ephemeral range).

    For listeners that bind later (an agent's direct session, after its
    design): a port from ``free_port`` lies in the ephemeral range, where any
    outgoing connection made meanwhile (a neighbour dialing, another test) may
    take it first; seen here at 16 agents.  Below that range only listeners
    compete.  Falls back to ``free_port`` when the range leaves no room.
    """
    import random

    first, lo = listen_port_range()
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


def tcp_listeners(port: int, net: str = "/proc/net") -> set[str] | None:
    """Inodes of the TCP sockets (v4 and v6) in LISTEN state on ``port``, from the tables in ``net`` (this
    network namespace's, or another process's as ``/proc/<pid>/net``); None where ``/proc`` cannot say."""
    found: set[str] | None = None
    for name in ("tcp", "tcp6"):
        try:
            lines = Path(net, name).read_text().splitlines()[1:]
        except OSError:
            continue
        found = found or set()
        for line in lines:
            f = line.split()  # sl local_address rem_address st tx:rx tr:when retrnsmt uid timeout inode
            if len(f) > 9 and f[3] == "0A" and int(f[1].rsplit(":", 1)[1], 16) == port:
                found.add(f[9])
    return found


def tcp_listening(port: int) -> bool | None:
    """Whether a TCP socket of this network namespace listens on ``port`` (``/proc/net/tcp``, ``tcp6``); None
    where ``/proc`` cannot say (not Linux)."""
    found = tcp_listeners(port)
    return None if found is None else bool(found)


def wait_listening(port: int, proc: subprocess.Popen, timeout: float, period: float = 0.005) -> bool:
    """Until ``proc`` listens on ``port`` (True), or it exited or ``timeout`` s passed (False).  A client that
    dials a port nobody listens on yet waits out zenoh's retry period (250 ms, doubling) before it tries again."""
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline and proc.poll() is None:
        up = tcp_listening(port)
        if up is None or up:
            return bool(up)
        time.sleep(period)
    return False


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


def memory_mb(pid: int | str = "self") -> tuple[float | None, float | None]:
    """(RSS, PSS) of a process in MB (Linux ``/proc``; None where unknown).

    PSS (proportional set size) splits each shared page among the processes that map it: forked
    agents share their fork server's pages, which RSS counts in full in each of them.
    """
    def field(path: str, name: str) -> float | None:
        try:
            for line in Path(path).read_text().splitlines():
                if line.startswith(name):
                    return int(line.split()[1]) / 1024.0
        except (OSError, ValueError, IndexError):
            pass
        return None
    return field(f"/proc/{pid}/status", "VmRSS:"), field(f"/proc/{pid}/smaps_rollup", "Pss:")


def process_age() -> float | None:
    """Seconds since this process began (fork or exec alike: its start time in ``/proc``), None if unknown.

    Not the import time of a module: a forked agent imported its modules in the fork server, long before.
    """
    try:
        stat = Path("/proc/self/stat").read_bytes()
        start_ticks = int(stat[stat.rindex(b")") + 2:].split()[19])
        return time.clock_gettime(time.CLOCK_BOOTTIME) - start_ticks / os.sysconf("SC_CLK_TCK")
    except (OSError, ValueError, IndexError, AttributeError):
        return None


@dataclass(frozen=True)
class ProcessIdentity:
    """Who a process is, beyond its pid (which the kernel hands to a new process once it ends).

    ``start`` is its start time in clock ticks after boot (field 22 of ``/proc/<pid>/stat``) and
    ``boot`` the kernel's boot id: together with the pid they name one process for ever (a pid is
    reused only after its process ended, which changes ``start``; the tick count restarts at a
    reboot, which changes ``boot``).  ``argv`` is its command line, what it was started as.
    ``shown``: what ``/proc`` shows instead, for a process forked without exec (``launch/forks.py``:
    its fork server's command line); None when it shows ``argv``.
    """

    pid: int
    start: int
    boot: str
    argv: tuple[str, ...]
    shown: tuple[str, ...] | None = None

    def with_argv(self, argv, shown=None) -> ProcessIdentity:
        """The same process, with the command line it was started with (what ``/proc`` shows once exec is done);
        for a child forked without exec, ``shown`` is what ``/proc`` shows (its fork server's command line)."""
        return ProcessIdentity(self.pid, self.start, self.boot, tuple(argv), tuple(shown) if shown else None)

    @property
    def proc_argv(self) -> tuple[str, ...]:
        """The command line ``/proc`` should show for this process."""
        return self.shown if self.shown is not None else self.argv

    def to_json(self) -> dict:
        out = {"pid": self.pid, "start": self.start, "boot": self.boot, "argv": list(self.argv)}
        if self.shown is not None:
            out["shown"] = list(self.shown)
        return out

    @classmethod
    def from_json(cls, data: object) -> ProcessIdentity:
        """From ``to_json``; ``ValueError`` for anything else (the file is read, never trusted)."""
        if not (isinstance(data, dict) and isinstance(data.get("pid"), int) and isinstance(data.get("start"), int)
                and isinstance(data.get("boot"), str) and isinstance(data.get("argv"), list)
                and all(isinstance(a, str) for a in data["argv"]) and data["pid"] > 0):
            raise ValueError(f"not a process identity: {str(data)[:120]}")
        shown = data.get("shown")
        if shown is not None and not (isinstance(shown, list) and all(isinstance(a, str) for a in shown)):
            raise ValueError(f"not a process identity (shown): {str(data)[:120]}")
        return cls(data["pid"], data["start"], data["boot"], tuple(data["argv"]),
                   tuple(shown) if shown is not None else None)


def _boot_id() -> str:
    return Path("/proc/sys/kernel/random/boot_id").read_text().strip()


def process_identity(pid: int) -> ProcessIdentity | None:
    """The identity of the process that has ``pid`` now, or None when there is none (Linux ``/proc``)."""
    try:
        stat = Path(f"/proc/{pid}/stat").read_bytes()
        argv = Path(f"/proc/{pid}/cmdline").read_bytes()
        boot = _boot_id()
    except OSError:
        return None
    # the command name (field 2) is in parentheses and may hold anything: count fields after the last ')'
    fields = stat[stat.rindex(b")") + 2:].split()
    if fields[0] in (b"Z", b"X"):  # it ended (a zombie waits for its parent): nothing to signal
        return None
    # Empty for a kernel thread, and for a moment during exec (seen here: just after Popen returned):
    # the launcher records the command line it started instead (``with_argv``).
    args = tuple(a.decode(errors="replace") for a in argv.split(b"\0")[:-1])
    return ProcessIdentity(pid, int(fields[19]), boot, args)


def signal_process(expected: ProcessIdentity, sig: int) -> str | None:
    """Send ``sig`` to the process ``expected`` names if it is still that process; else say why not (nothing sent).

    The process is pinned first (a pidfd, where the kernel has them), then its identity is compared
    in full, then the signal goes through the pinned handle: a pid reused in between cannot get it.
    """
    fd = None
    try:
        fd = os.pidfd_open(expected.pid)
    except ProcessLookupError:
        return f"pid {expected.pid} is not running"
    except (AttributeError, OSError):
        fd = None  # no pidfds here: compare, then signal by pid (a window of microseconds)
    try:
        now = process_identity(expected.pid)
        if now is None:
            return f"pid {expected.pid} is not running"
        if (now.boot, now.start) != (expected.boot, expected.start):
            return (f"pid {expected.pid} is another process now (it started at tick {now.start}"
                    f"{'' if now.boot == expected.boot else ' of another boot'}, the recorded one at tick "
                    f"{expected.start}): the recorded process has ended")
        if now.argv != expected.proc_argv:
            shown = " ".join(now.argv)
            return (f"pid {expected.pid} runs {shown[:80]!r}{'...' if len(shown) > 80 else ''}, not the recorded "
                    "command line")
        if fd is not None:
            signal.pidfd_send_signal(fd, sig)
        else:
            os.kill(expected.pid, sig)
        return None
    except ProcessLookupError:
        return f"pid {expected.pid} is not running"
    except PermissionError:
        return f"not allowed to signal pid {expected.pid} (another user's process)"
    finally:
        if fd is not None:
            os.close(fd)


def pin_own_code(environ=os.environ) -> None:
    """Make this process's ``agent_runtime`` the one its children import.

    Children start with ``python -P`` (``contract.run_options.module_argv``): their working directory is
    not searched, so a folder holding another checkout cannot shadow this code.  If this process found
    the package there itself (``python -m agent_runtime.cli`` inside an uninstalled checkout), that
    folder goes first on the children's ``PYTHONPATH``: exactly this code, no other.
    """
    root = Path(__file__).resolve().parents[2]
    first = sys.path[0] if sys.path else None
    if first is None or Path(first or os.getcwd()).resolve() != root:
        return  # found through PYTHONPATH or the installed package: a -P child finds it the same way
    current = [p for p in environ.get("PYTHONPATH", "").split(os.pathsep) if p]
    if not current or Path(current[0]).resolve() != root:
        environ["PYTHONPATH"] = os.pathsep.join([str(root), *current])


__all__ = ["ProcessIdentity", "die_with_parent", "free_port", "memory_mb", "pin_own_code", "process_age",
           "process_identity", "signal_process", "stop_process_groups"]

