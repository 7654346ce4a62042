"""Helpers for the multi-process tests: real agent processes over real Zenoh on loopback.

One helper per job, so that every test waits the same way for the same thing:

* ``wait_for`` / ``poll_until``: the one poll loop (the only ``time.sleep`` of the process tests);
* ``listening`` / ``wait_listening``: a port that listens (read from ``/proc``, nothing connects to it);
* ``wait_running``: the agents' result files say they passed the start barrier;
* ``wait_present``: the agents' alive tokens answer a liveliness query (they wait at the barrier);
* ``Watch``: a session of the test's own on the run's router: how far each agent has stepped (its
  telemetry) and what it said (its events);
* ``wait_routed``: the router has routed every put a session made so far (Zenoh keeps a link's order);
* ``agent_cmd`` / ``monitor_cmd``: command lines built by ``agent_runtime.contract.run_options``.
"""
from __future__ import annotations

import json
import os
import secrets
import subprocess
import threading
import time
from collections.abc import Callable, Iterable, Mapping, Sequence
from pathlib import Path
from typing import Any, TypeVar

from agent_runtime.contract import keys, protocol
from agent_runtime.contract.protocol import AgentStatus, Event, EventKind
from agent_runtime.contract.run_folder import RunFolder
from agent_runtime.contract.run_options import RunOptions, agent_argv, consensus_argv, monitor_argv
from agent_runtime.contract.zenoh_options import LOOPBACK_ANY_PORT, ZenohOptions
from agent_runtime.core.errors import WireError
from agent_runtime.system.processes import free_port  # noqa: F401  (re-exported for the tests)
from agent_runtime.system.processes import stop_process_groups, tcp_listeners

ROOT = Path(__file__).resolve().parent.parent
SCENARIOS = ROOT / "scenarios"
#: the run folder of processes started with ``Procs`` (their working directory): file names relative to it
HERE = RunFolder.at(".")

POLL = 0.05  # s between two looks at a condition
#: A step well into a run: a fault or an attack made once every agent has reported it comes mid-run, while the
#: agents step (``Watch.wait_under_way``), not at the start barrier.
UNDER_WAY = 100
consensus = consensus_argv  # ``python -P -m agent_runtime.cli ARGS``, as the launcher starts its children
T = TypeVar("T")


# --------------------------------------------------------------------------- waiting


def poll_until(condition: Callable[[], T], timeout: float, *, period: float = POLL) -> T:
    """Look at ``condition()`` every ``period`` s until it is true or ``timeout`` s have passed; its last value."""
    deadline = time.monotonic() + timeout
    while True:
        value = condition()
        left = deadline - time.monotonic()
        if value or left <= 0:
            return value
        time.sleep(min(period, left))


def wait_for(condition: Callable[[], T], what: str | Callable[[], str], timeout: float = 60.0, *,
             period: float = POLL, alive: Mapping[str, subprocess.Popen] | None = None) -> T:
    """Until ``condition()`` is true; its value.

    Fails naming ``what`` (a text, or a function that gives one at the time of
    failure: a log's tail) when ``timeout`` s have passed, or as soon as one of
    the processes ``alive`` has exited while the condition is still false.
    """
    def look() -> T:
        value = condition()
        if not value and alive:
            gone = [f"{name} (exit {p.returncode})" for name, p in alive.items() if p.poll() is not None]
            if gone and not (value := condition()):  # it may have come true just before the exit
                raise AssertionError(f"{_text(what)}: {', '.join(gone)} exited first")
        return value

    value = poll_until(look, timeout, period=period)
    if not value:
        raise AssertionError(f"{_text(what)}: not within {timeout:g} s")
    return value


def _text(what: str | Callable[[], str]) -> str:
    return what() if callable(what) else what


# --------------------------------------------------------------------------- ports


def _listening_inodes(port: int, pid: int | str) -> set[str]:
    """Inodes of the TCP sockets in LISTEN state on ``port`` in the network namespace of ``pid``."""
    return tcp_listeners(port, f"/proc/{pid}/net") or set()


def _family(pid: int) -> list[int]:
    """``pid`` and its descendants (a command may listen through a child, as the ``rerun`` entry point does)."""
    out, todo = [], [pid]
    while todo:
        p = todo.pop()
        out.append(p)
        try:
            todo += [int(c) for c in Path(f"/proc/{p}/task/{p}/children").read_text().split()]
        except OSError:
            pass
    return out


def _socket_inodes(pid: int) -> set[str]:
    inodes = set()
    try:
        fds = os.listdir(f"/proc/{pid}/fd")
    except OSError:
        return inodes
    for fd in fds:
        try:
            link = os.readlink(f"/proc/{pid}/fd/{fd}")
        except OSError:
            continue
        if link.startswith("socket:["):
            inodes.add(link[8:-1])
    return inodes


def listening(port: int, pid: int | None = None) -> bool:
    """Whether a TCP socket listens on ``port``: any in our network namespace, or, given ``pid``, one that
    ``pid`` (or a child of it) holds, in ``pid``'s namespace (``/proc/<pid>/net/tcp``: works across namespaces)."""
    if pid is None:
        return bool(_listening_inodes(port, "self"))
    listen = _listening_inodes(port, pid)
    return bool(listen) and any(listen & _socket_inodes(p) for p in _family(pid))


def endpoint_port(endpoint: str) -> int:
    """The port of a Zenoh endpoint such as ``tcp/127.0.0.1:7447``."""
    return int(endpoint.rsplit(":", 1)[1])


def wait_listening(port: int, proc: subprocess.Popen, name: str, log: Callable[[], str] = lambda: "",
                   timeout: float = 60.0) -> None:
    """Until process ``proc`` (called ``name``) listens on ``port``; fails with ``log()`` if it exits first."""
    wait_for(lambda: listening(port, proc.pid), lambda: f"{name} listening on port {port}\n{log()}", timeout,
             alive={name: proc})


# --------------------------------------------------------------------------- processes


class Procs:
    """Starts processes with logs in a folder and guarantees that none outlives the test."""

    def __init__(self, folder: Path) -> None:
        self.folder = folder
        self.procs: dict[str, subprocess.Popen] = {}

    def start(self, name: str, cmd: Sequence[str]) -> subprocess.Popen:
        log = open(self.folder / f"{name}.log", "wb")
        p = subprocess.Popen(list(cmd), stdout=log, stderr=subprocess.STDOUT, stdin=subprocess.DEVNULL,
                             cwd=self.folder, start_new_session=True)
        self.procs[name] = p
        return p

    def start_router(self, endpoint: str, *extra: str, name: str = "router") -> subprocess.Popen:
        """A ``consensus router`` on ``endpoint``, returned once it listens there."""
        p = self.start(name, router_cmd(endpoint, *extra))
        wait_listening(endpoint_port(endpoint), p, name, lambda: self.log(name))
        return p

    def log(self, name: str) -> str:
        return (self.folder / f"{name}.log").read_text(errors="replace")

    def wait(self, name: str, timeout: float) -> int:
        return self.procs[name].wait(timeout=timeout)

    def wait_all(self, timeout: float) -> dict[str, int]:
        deadline = time.monotonic() + timeout
        return {n: p.wait(timeout=max(0.1, deadline - time.monotonic())) for n, p in self.procs.items()}

    def kill_all(self) -> None:
        stop_process_groups(self.procs.values(), term=False)


# --------------------------------------------------------------------------- result files


def result_path(folder: Path, agent: int) -> Path:
    return RunFolder.at(folder).agent_result(agent)


def result(folder: Path, agent: int) -> dict:
    return json.loads(result_path(folder, agent).read_text())


def status(folder: Path, agent: int) -> AgentStatus | None:
    """What agent ``agent``'s result file says now (None: no file yet); a file is replaced whole, never half."""
    try:
        return AgentStatus(json.loads(result_path(folder, agent).read_text())["status"])
    except (OSError, ValueError, KeyError):
        return None


#: Statuses an agent writes only after the start barrier (one that finished or left has passed it too).
PAST_THE_BARRIER = (AgentStatus.RUNNING, AgentStatus.DONE, AgentStatus.LEFT)


def wait_running(folder: Path, ids: Iterable[int], timeout: float = 120.0,
                 alive: Mapping[str, subprocess.Popen] | None = None,
                 log: Callable[[int], str] = lambda i: "") -> None:
    """Until every agent of ``ids`` has passed the start barrier: its result file says ``running`` (written
    right after the barrier), or already ``done`` or ``left``.  Fails at once if one says it stopped."""
    ids = list(ids)

    def passed() -> bool:
        now = {i: status(folder, i) for i in ids}
        ended = {i: s for i, s in now.items() if s is not None and s not in PAST_THE_BARRIER
                 and s is not AgentStatus.STARTING}
        if ended:
            raise AssertionError(f"agents stopped before the run started: {ended}\n"
                                 + "\n".join(f"agent {i}: {result(folder, i).get('error')}\n{log(i)}" for i in ended))
        return all(s in PAST_THE_BARRIER for s in now.values())

    wait_for(passed, lambda: f"agents {ids} past the start barrier (now "
             f"{ {i: status(folder, i) for i in ids} })\n" + "\n".join(log(i) for i in ids), timeout, alive=alive)


# --------------------------------------------------------------------------- Zenoh, from the test's side


def client(endpoint: str | None = None, entries: Sequence[tuple[str, str]] = ()):
    """A Zenoh client session of the test's own on the router at ``endpoint`` (or where ``entries`` say)."""
    from agent_runtime.transport.zenoh_session import open_session

    connect = (endpoint,) if endpoint else None
    return open_session(ZenohOptions(mode="client", connect=connect, listen=()), entries)


def present(session, run_id: str) -> set[int]:
    """The agents whose alive token of run ``run_id`` answers a liveliness query now."""
    return {t.agent for r in session.liveliness().get(keys.tokens_all(run_id), timeout=1.0)
            if r.ok is not None and (t := keys.parse_token(str(r.ok.key_expr), run_id)) is not None
            and t.kind == keys.TokenKind.ALIVE}


def wait_present(session, run_id: str, ids: Iterable[int], timeout: float = 90.0,
                 alive: Mapping[str, subprocess.Popen] | None = None) -> None:
    """Until the agents ``ids`` wait at the barrier: their alive tokens answer a liveliness query."""
    want = set(ids)
    wait_for(lambda: want <= present(session, run_id),
             lambda: f"agents {sorted(want - present(session, run_id))} at the barrier", timeout, alive=alive)


def wait_matching(publisher, what: str, timeout: float = 30.0) -> None:
    """Until ``publisher``'s session knows a subscriber that matches it (the router told it of one)."""
    wait_for(lambda: publisher.matching_status.matching, f"a subscriber matching {what}", timeout)


def wait_routed(sender, observer, timeout: float = 60.0) -> None:
    """Until the router has routed every put ``sender`` made so far (forwarded it to every subscriber it had).

    ``sender`` puts a marker on a key only ``observer`` (another session on the
    same router) subscribes to, again until one arrives: Zenoh keeps the order
    of one link's messages of one priority, so the router took every earlier
    put of ``sender`` before the marker.
    """
    import zenoh

    key = f"test/routed/{secrets.token_hex(8)}"
    got = threading.Event()
    sub = observer.declare_subscriber(key, zenoh.handlers.Callback(lambda s: got.set(), indirect=False))
    try:
        wait_for(lambda: sender.put(key, b"marker") or got.is_set(), "the marker after the puts", timeout)
    finally:
        sub.undeclare()


class Watch:
    """A session of the test's own on a run's router, subscribed to every agent's telemetry and events.

    ``step(i)`` is the last step agent i has reported (its telemetry comes every
    ``telemetry_every`` steps), ``events()`` what the agents said.  It trusts
    what arrives: for runs that no one forges into.  In a secure run give the
    ``entries`` of a role that may read telemetry (``Watch.secure``).
    """

    def __init__(self, spec, run_id: str, endpoint: str | None = None,
                 entries: Sequence[tuple[str, str]] = ()) -> None:
        self.spec, self.run_id = spec, run_id
        self.env = protocol.Envelope(run_id, spec.digest)
        self._lock = threading.Lock()
        self._steps: dict[int, int] = {}
        self._events: list[Event] = []
        self.session = client(endpoint, entries)
        ids, m, every = frozenset(spec.ids), spec.agents[0].plant.m, spec.telemetry_every

        def on_telemetry(sample) -> None:
            j = keys.key_agent(str(sample.key_expr))
            try:
                b = protocol.decode_telemetry(sample.payload.to_bytes(), self.env, key_sender=j, m=m, max_rows=every)
            except WireError:
                return
            if j in ids and b.rows:
                with self._lock:
                    self._steps[j] = max(self._steps.get(j, -1), b.k0 + b.rows - 1)

        def on_event(sample) -> None:
            j = keys.key_agent(str(sample.key_expr))
            try:
                ev = protocol.decode_event(sample.payload.to_bytes(), self.env, key_sender=j)
            except WireError:
                return
            with self._lock:
                self._events.append(ev)

        self._subs = [self.session.declare_subscriber(keys.telemetry_all(run_id), on_telemetry),
                      self.session.declare_subscriber(keys.event_all(run_id), on_event)]

    @classmethod
    def secure(cls, spec, run_id: str, bundle: Path, endpoint: str | None = None) -> "Watch":
        """With the launcher's certificate from ``bundle`` (a read-only observer in the access-control policy);
        without ``endpoint``, at the router the bundle was made for (as `consensus run` makes it)."""
        from agent_runtime.transport.security import LAUNCHER, load_bundle

        entries = load_bundle(bundle).config_entries(LAUNCHER, connect=[endpoint] if endpoint else ())
        return cls(spec, run_id, endpoint, entries)

    def step(self, agent: int) -> int:
        with self._lock:
            return self._steps.get(agent, -1)

    def events(self, kind: EventKind | None = None) -> list[Event]:
        with self._lock:
            return [e for e in self._events if kind is None or e.kind == kind]

    def wait_step(self, k: int, ids: Iterable[int] | None = None, timeout: float = 120.0,
                  alive: Mapping[str, subprocess.Popen] | None = None) -> None:
        """Until every agent of ``ids`` (default: all) has reported a step ``k`` or later: the run is under way."""
        ids = list(self.spec.ids if ids is None else ids)
        wait_for(lambda: all(self.step(i) >= k for i in ids),
                 lambda: f"agents {ids} at step {k} (they reported {({i: self.step(i) for i in ids})})", timeout,
                 alive=alive)

    def wait_under_way(self, ids: Iterable[int] | None = None, timeout: float = 120.0,
                       alive: Mapping[str, subprocess.Popen] | None = None) -> None:
        """Until every agent of ``ids`` (default: all) has reported step UNDER_WAY."""
        self.wait_step(UNDER_WAY, ids, timeout, alive)

    def wait_event(self, match: Callable[[Event], bool], what: str, timeout: float = 120.0,
                   alive: Mapping[str, subprocess.Popen] | None = None) -> Event:
        return wait_for(lambda: next((e for e in self.events() if match(e)), None), what, timeout, alive=alive)

    def close(self) -> None:
        for s in self._subs:
            s.undeclare()
        self.session.close()

    def __enter__(self) -> "Watch":
        return self

    def __exit__(self, *exc) -> None:
        self.close()


# --------------------------------------------------------------------------- command lines


def run_options(scenario: str | Path, run_id: str, endpoint: str, *, mode: str = "client",
                **options: Any) -> RunOptions:
    """The ``RunOptions`` of a run started by hand: its processes join the router at ``endpoint``
    (``options`` are ``RunOptions`` fields: ``monitor=False``, ``realtime=2.0``, ``secure=...``)."""
    listen = (LOOPBACK_ANY_PORT,) if mode == "peer" else None
    return RunOptions(scenario=str(scenario), run_id=run_id,
                      zenoh=ZenohOptions(mode=mode, connect=(endpoint,), listen=listen), **options)


def agent_cmd(scenario: str | Path, agent: int, run_id: str, endpoint: str, *, mode: str = "client",
              result: str | None = None, steps_log: str | None = None, **options: Any) -> list[str]:
    """Agent ``agent``'s command line, as the launcher builds it (``run_options.agent_argv``; ``steps_log``:
    timing async, its step log)."""
    opts = run_options(scenario, run_id, endpoint, mode=mode, **options)
    return agent_argv(opts, agent, result=result or result_path(Path(), agent).name, steps_log=steps_log)


def monitor_cmd(scenario: str | Path, run_id: str, endpoint: str, out: str, **options: Any) -> list[str]:
    """The monitor's command line, as the launcher builds it (``run_options.monitor_argv``), saving to ``out``."""
    opts = run_options(scenario, run_id, endpoint, **options)
    return monitor_argv(opts, summary=str(HERE.monitor_summary), viewer_args=("--viewer", "save", "--out", out))


def router_cmd(endpoint: str, *extra: str) -> list[str]:
    return consensus("router", "--listen", endpoint, *extra)


# --------------------------------------------------------------------------- scenarios and /proc


def write_scenario(path: Path, text: str) -> Path:
    path.write_text(text)
    return path


def paper_variant(path: Path, **replace: str) -> Path:
    """The paper scenario with some top-level lines replaced, e.g. t_final="4.0"."""
    lines = (SCENARIOS / "paper.toml").read_text().splitlines()
    out = []
    for line in lines:
        key = line.split("=", 1)[0].strip()
        if key in replace and "=" in line and not line.startswith((" ", "[")):
            out.append(f"{key} = {replace.pop(key)}")
        else:
            out.append(line)
    assert not replace, f"keys not found in paper.toml: {replace}"
    return write_scenario(path, "\n".join(out) + "\n")


PAPER_PLANTS = (  # the paper's four plants, in turn (agent 3 corrected: scenarios/paper.toml)
    ("[[1.0]]", "[[1.0]]", "[[1.0]]"),
    ("[[0.0, 1.0], [-1.0, 0.0]]", "[[0.0], [1.0]]", "[[1.0, 0.0]]"),
    ("[[0.0, 1.0, 0.0], [-1.0, 0.0, 1.0], [2.0, 0.0, 1.0]]", "[[0.0], [1.0], [1.0]]", "[[0.0, 0.0, 1.0]]"),
    ("[[0.0, 1.0], [0.0, 0.0]]", "[[0.0], [1.0]]", "[[1.0, 0.0]]"),
)


def paper_ring(path: Path, n: int, t_final: float) -> Path:
    """n agents on a ring, the paper's plants in turn; x0 drawn from the scenario's seed."""
    rows = ['name = "sites-ring"', "h = 0.01", f"t_final = {t_final!r}", "seed = 3", 'controller = "state"',
            "telemetry_every = 50", "", "[defaults.k]", 'method = "lqr"', "q = 1.0", "r = 1.0",
            "", "[defaults.l]", 'method = "lqr"', "q = 10.0", "r = 1.0"]
    for i in range(1, n + 1):
        a, b, c = PAPER_PLANTS[(i - 1) % len(PAPER_PLANTS)]
        rows += ["", "[[agents]]", f"id = {i}", f"A = {a}", f"B = {b}", f"C = {c}"]
    rows += ["", "[topology]", 'schedule = "fixed"', "", "[topology.graphs.G]", 'preset = "ring"']
    path.write_text("\n".join(rows) + "\n")
    return path


def pids_with(*words: str) -> list[int]:
    """PIDs whose command line contains every word (reads /proc; no pgrep needed)."""
    found = []
    for entry in Path("/proc").iterdir():
        if not entry.name.isdigit() or int(entry.name) == os.getpid():
            continue
        try:
            argv = (entry / "cmdline").read_bytes().split(b"\0")
        except OSError:
            continue
        args = [a.decode(errors="replace") for a in argv if a]
        if all(any(w == a for a in args) for w in words):
            found.append(int(entry.name))
    return found


def free_port_block(n: int, attempts: int = 200) -> int:
    """The first of n consecutive TCP ports on 127.0.0.1 that were all free a moment ago."""
    import random
    import socket

    from agent_runtime.system.processes import listen_port_range

    lo, hi = listen_port_range()  # this pytest worker's own range (conftest), below the ephemeral range
    for _ in range(attempts):  # no outgoing connection takes one before it is bound, nor another worker's run
        base = random.randrange(lo, hi - n)
        held = []
        try:
            for p in range(base, base + n):
                s = socket.socket()
                held.append(s)
                s.bind(("127.0.0.1", p))
            return base
        except OSError:
            continue
        finally:
            for s in held:
                s.close()
    raise RuntimeError(f"no block of {n} free ports found")


def direct_table(folder: Path, ids, name: str = "direct.json") -> tuple[list[str], dict[int, str]]:
    """Without a bundle: every agent's direct endpoint in a table file, and the agent flags that use it."""
    from agent_runtime.system.processes import free_listen_ports

    table = {i: f"tcp/127.0.0.1:{port}" for i, port in zip(ids, free_listen_ports(len(ids)))}
    path = folder / name
    path.write_text(json.dumps({str(i): e for i, e in table.items()}))
    return ["--links", "direct", "--direct-table", str(path)], table


def injector(router_endpoint: str, direct: dict[int, str] | None = None):
    """A raw session on a run without TLS: a client of the router, or a peer that dials every direct listener."""
    from agent_runtime.contract.zenoh_options import ZenohOptions
    from agent_runtime.transport.zenoh_session import open_session

    if not direct:
        return open_session(ZenohOptions(mode="client", connect=(router_endpoint,), listen=()))
    return open_session(ZenohOptions(mode="peer", connect=tuple(direct.values()), listen=()),
                        [("scouting/gossip/enabled", "false")])
