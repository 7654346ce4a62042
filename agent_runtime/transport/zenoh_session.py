"""The only place that opens Zenoh sessions: one layered config helper for every command.

The configuration of a session is built in layers, like zenoh's own examples:

1. the base: ``--zenoh-config FILE`` if given (a zenoh JSON5 file, read as
   zenoh reads it), otherwise this runtime's defaults: a client of
   ``zenoh_options.DEFAULT_ROUTER`` (a router listens there), multicast scouting off,
   so a run on one machine never leaks onto the LAN;
2. the role's own entries (the TLS certificates and, for the router, the
   access-control policy of a secure bundle: ``security.py``);
3. ``--mode``, ``--connect``, ``--listen``, ``--multicast``: only those given;
4. ``--zenoh-cfg KEY=JSON5`` (repeatable): any key, last, so an expert can
   override anything.

The default topology is a router (started by ``consensus run`` or
``consensus router``, or one per site) with every agent and the monitor as
its clients: the router routes every liveliness token, telemetry batch and
event, so nothing depends on discovery.  The stage values go through it too,
or (``--links direct``) on a second, peer session of each agent linked to its
neighbours only (``agent.link``, ``transport.layout``): a router does not
broker between peers (zenoh 1.9+), and gossip peers link to every peer they
learn of, 2(N-1) links each (docs/security-policy-notes.md).  A peer
session for the direct links is opened here too, from its own entries only.
"""
from __future__ import annotations

import json
import os
from collections.abc import Sequence

from agent_runtime.contract.zenoh_options import DEFAULT_ROUTER, LOOPBACK_ANY_PORT, ZenohOptions

#: How long a client keeps trying its router before ``open`` fails (zenoh's default for a client is one
#: try).  Seen at 256 agents on two cores: the router's TLS handshakes queue up behind the agents' start, a
#: first try times out and the agent died with "Unable to connect"; a retry a moment later succeeds.
CLIENT_CONNECT = {"timeout_ms": {"router": -1, "peer": -1, "client": 30000},
                  "retry": {"period_init_ms": 250, "period_max_ms": 2000, "period_increase_factor": 2}}
#: zenoh's thread pools in a lockstep agent: every pool handed over to one thread (zenoh's ``ZENOH_RUNTIME``,
#: read once, at the process's first session).  A lockstep round's put wakes zenoh's tx thread and the message
#: wakes the neighbour's rx thread; on two cores those threads take the core from the stepping threads.  One
#: zenoh thread per agent measured 1.03-1.28x the steps/s at 13 % less CPU per step (BENCHMARKS.md,
#: "One zenoh thread per agent").  The router and the monitor keep zenoh's pools (they serve every link), and
#: so do async agents: paced by the wall clock, they gain little, and their recovery after a long cut with one
#: thread is unproven (in the one CI run with it, the netns cut test ended 6e-4 from the target; cause unknown).
AGENT_ZENOH_RUNTIME = ("(app: (worker_threads: 1), acc: (handover: app), tx: (handover: app), "
                       "rx: (handover: app), net: (handover: app))")


def use_agent_threads(environ=os.environ) -> str:
    """Before an agent's first session: zenoh's pools on one thread, unless ``ZENOH_RUNTIME`` is set (it wins)."""
    return environ.setdefault("ZENOH_RUNTIME", AGENT_ZENOH_RUNTIME)


#: Handshakes a router lets wait at once (zenoh's ``transport/unicast/accept_pending``, 100 by default;
#: beyond it a connecting client is dropped): a run's router is sized for every process that will dial it.
ACCEPT_SLACK = 16


def router_capacity(n_processes: int) -> tuple[tuple[str, str], ...]:
    """Entries for a router that ``n_processes`` clients dial at about the same moment."""
    return (("transport/unicast/accept_pending", json.dumps(max(100, n_processes + ACCEPT_SLACK))),)


def resolved_layers(opts: ZenohOptions, role_entries: Sequence[tuple[str, str]] = ()) -> list[tuple[str, str]]:
    """The (key, JSON5) pairs applied on top of the base, in order: later ones win.

    Without a config file the base is this runtime's defaults (a loopback
    client without multicast, a router listening on ``DEFAULT_ROUTER``, a
    peer on a free loopback port); then the role's entries; then the flags
    that were given; then ``--zenoh-cfg``.
    """
    entries: list[tuple[str, str]] = []
    if opts.config_file is None:  # layer 1: this runtime's defaults
        mode = opts.mode or "client"
        entries.append(("mode", json.dumps(mode)))
        entries.append(("connect/endpoints", json.dumps([DEFAULT_ROUTER] if mode != "router" else [])))
        listen = {"peer": [LOOPBACK_ANY_PORT], "router": [DEFAULT_ROUTER]}.get(mode, [])
        entries.append(("listen/endpoints", json.dumps(listen)))
        entries.append(("scouting/multicast/enabled", "false"))
        entries.extend((f"connect/{k}", json.dumps(v)) for k, v in CLIENT_CONNECT.items())
    entries.extend(role_entries)  # layer 2
    if opts.mode is not None:  # layer 3: only what was given
        entries.append(("mode", json.dumps(opts.mode)))
    if opts.connect is not None:
        entries.append(("connect/endpoints", json.dumps(list(opts.connect))))
    if opts.listen is not None:
        entries.append(("listen/endpoints", json.dumps(list(opts.listen))))
    if opts.multicast is not None:
        entries.append(("scouting/multicast/enabled", json.dumps(opts.multicast)))
    entries.extend(opts.settings)  # layer 4
    return entries


def make_config(opts: ZenohOptions, role_entries: Sequence[tuple[str, str]] = ()):
    import zenoh

    try:
        conf = zenoh.Config.from_file(opts.config_file) if opts.config_file else zenoh.Config()
    except (zenoh.ZError, OSError, ValueError) as exc:
        raise ConnectionError(f"cannot read the zenoh config file {opts.config_file}: {exc}") from None
    for key, value in resolved_layers(opts, role_entries):
        try:
            conf.insert_json5(key, value)
        except (zenoh.ZError, ValueError) as exc:
            raise ConnectionError(f"zenoh config key {key!r} = {value}: {exc}") from None
    return conf


def open_session(opts: ZenohOptions, role_entries: Sequence[tuple[str, str]] = ()):
    """Open a session, turning zenoh's terse failures into a message naming the endpoints."""
    import zenoh

    if os.environ.get("RUST_LOG"):  # zenoh logs nothing unless asked; RUST_LOG=warn shows link drops and reconnections
        zenoh.try_init_log_from_env()
    conf = make_config(opts, role_entries)
    try:
        return zenoh.open(conf)
    except zenoh.ZError as exc:
        raise ConnectionError(f"cannot open a zenoh session ({opts.describe()}): {exc}") from None



def ask_liveliness(session, key: str, timeout: float, capacity: int) -> list:
    """The samples of the tokens on ``key`` that answer a liveliness query, once it has ended (<= ``timeout``).

    Never zenoh's default reply channel: its FIFO holds 256 replies, and when more tokens answer (a run
    of 128 agents has 2N + 1 of them, and anyone may declare more) ``get`` blocks its caller for ever,
    inside zenoh (zenoh-python 1.10; the 256-agent start stalled so).  A ring of ``capacity`` never
    blocks: past it the oldest replies are dropped, so a flood of tokens costs answers, never a hang.
    Not a callback either: one called directly runs on zenoh's receiving thread and waits for the GIL
    there (256 agents at the barrier then lost their links under load 50), and zenoh-python's indirect
    one lost a third of 600 replies in 3 of 10 queries here.
    """
    import zenoh

    replies = session.liveliness().get(key, zenoh.handlers.RingChannel(capacity), timeout=timeout)
    return [r.ok for r in replies if r.ok is not None]
