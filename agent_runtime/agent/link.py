"""The agent's Zenoh link: its session, its publishers, one ring per in-neighbour, its tokens, its watchdog.

Waiting (why nothing can hang the agent): each in-neighbour's stage
messages land in a bounded ``RingChannel`` (Zenoh's delivery thread never
blocks on it: when full it drops the oldest), and the stepping thread takes
them itself with a blocking ``recv()`` (:meth:`Link.block_on`), as the bare
lockstep does: no Python callback, no extra thread hop on the hot path.
Token changes and stop requests go into the agent's ``Inbox``; whoever puts
there, and the watchdog at every wait's deadline, wakes the blocked
``recv()`` with a session-local message into that ring (:meth:`Link.poke`),
which cannot fill.  So a flood may slow a run or, if it pushes real messages
out of the ring, stop it with an error naming the flooded key; it never
blocks it, and every wait has a deadline.

Two sessions with ``--links direct``: the stage values (publisher, rings,
pokes) travel on a peer session of the agent's own that links to its
neighbours only (``transport.layout``; with ``--secure`` each link is
mutually authenticated and the session's own policy accepts ``z/j`` only
from agent j's certificate); the tokens, telemetry and events go on the
session with the router, as with ``--links routed``, where one session does
everything.

The only module of the agent that imports zenoh.
"""
from __future__ import annotations

import functools
import logging
import secrets
import threading
import time
from collections.abc import Collection, Mapping, Sequence
from pathlib import Path

from agent_runtime.contract import keys, protocol
from agent_runtime.contract.run_options import DIRECT, RunOptions
from agent_runtime.contract.zenoh_options import ZenohOptions
from agent_runtime.transport.inbox import Inbox, InboxKind
from agent_runtime.transport.zenoh_session import ask_liveliness, open_session

log = logging.getLogger("consensus.agent")

WATCH_PERIOD = 0.05  # s between the watchdog's looks at the deadline of the stepping thread's wait
ROUTER_QUERY_TIMEOUT = 2.0  # s for the router to answer the liveliness query of a waiting agent
ALIVE_QUERIES = 2  # liveliness queries for one neighbour's token before it counts as gone
TOKENS_PER_AGENT = 3  # alive, ready, done (contract/keys.py)
REPLY_SLACK = 64  # replies past the run's own tokens a liveliness query keeps (the monitor's, strangers')
CLOSE_WAIT = 2.0  # s to let the session close; over a dead link zenoh's own close times out after 10 s


@functools.lru_cache(maxsize=1)
def own_bundle(secure: str, agent_id: int):
    """This agent's files of the security bundle, loaded and checked once per process (both ``check_direct`` and
    ``Link.open`` need them; each check of the certificate's signature and key costs about 20 ms of CPU).  Only
    this agent's files: checking every role's certificate in each of N agents was O(N^2) CPU."""
    from agent_runtime.transport.security import agent_role, load_bundle

    return load_bundle(Path(secure), roles=[agent_role(agent_id)])


def check_direct(opts: RunOptions, agent_id: int, ids: Sequence[int]) -> None:
    """Before anything starts: ``--links direct`` has every agent's direct endpoint (a ConsensusError if not)."""
    if opts.links != DIRECT:
        return
    from agent_runtime.core.errors import ConsensusError

    if opts.secure:
        bundle = own_bundle(opts.secure, agent_id)
        for j in ids:
            bundle.direct_endpoint(j)
    elif opts.direct_table:
        from agent_runtime.transport.layout import read_direct_table

        read_direct_table(opts.direct_table, ids)
    else:
        raise ConsensusError(f"agent {agent_id}: --links direct needs the agents' direct endpoints: --secure DIR "
                             "(a bundle holds them) or --direct-table FILE")


class Link:
    """One agent's session and everything it declared on it."""

    def __init__(self, opts: RunOptions, env: protocol.Envelope, origin: protocol.Origin, agent_id: int,
                 in_neighbours: Sequence[int], ring_depth: int, inbox: Inbox,
                 union: Mapping[int, Sequence[int]], block_z: bool = True,
                 watch: Collection[int] | None = None) -> None:
        self.opts = opts
        #: whose tokens this agent follows: these agents' (and the monitor's), or every token of the run (None)
        self.watch = None if watch is None else tuple(sorted(watch))
        #: the stage values' congestion control: BLOCK in the lockstep (every value is needed); timing async
        #: passes False (DROP): its values are cumulative, a dropped one is loss, and a put must never hold
        #: the stepping thread (over a dead link zenoh 1.10 blocked a put for 5 s before closing the link)
        self.block_z = block_z
        self.env = env
        self.i = agent_id
        self.in_neighbours = tuple(in_neighbours)
        self.union = union  # every agent's in-neighbours in the union graph: whom the direct session dials
        self.ring_depth = ring_depth
        self.inbox = inbox
        self.session = None
        self.zsession = None  # where the stage values travel: the session itself, or the direct session
        self.z_writer = protocol.Writer(env, origin)
        self.tel_writer = protocol.Writer(env, origin)
        self.event_writer = protocol.Writer(env, origin)
        self.wake = b"WAKE" + secrets.token_bytes(12)  # never a stage message (no "CZ" magic)
        self._waiting_on: int | None = None  # the in-neighbour whose ring the stepping thread blocks on
        self._wait_deadline = 0.0
        self._stopped = threading.Event()
        self._tokens: list = []
        self.rings: dict = {}  # in-neighbour -> its ring (filled in place by open(): readers may hold this dict)

    # --- opening ---------------------------------------------------------------------
    def open(self) -> None:
        """Open the session (the role's certificate in secure mode), declare publishers, rings and tokens."""
        import zenoh

        role_entries = ()
        bundle = None
        if self.opts.secure:
            from agent_runtime.transport.security import agent_role

            bundle = own_bundle(self.opts.secure, self.i)
            role_entries = bundle.config_entries(agent_role(self.i))
        direct_entries = self._direct_entries(bundle) if self.opts.links == DIRECT else None
        self.session = s = open_session(self.opts.zenoh, role_entries)
        # the direct session takes only its own entries: the --connect/--listen/--mode flags are the router's
        self.zsession = zs = s if direct_entries is None else self._open_direct(direct_entries)
        block = zenoh.CongestionControl.BLOCK
        run = self.env.run
        self.z_pub = zs.declare_publisher(keys.z_key(run, self.i), express=self.opts.express,
                                          congestion_control=block if self.block_z else zenoh.CongestionControl.DROP)
        self.tel_pub = s.declare_publisher(keys.telemetry_key(run, self.i), congestion_control=block)
        self.event_pub = s.declare_publisher(keys.event_key(run, self.i), congestion_control=block)
        self.rings.update({j: zs.declare_subscriber(keys.z_key(run, j), zenoh.handlers.RingChannel(self.ring_depth))
                           for j in self.in_neighbours})
        self._local = zenoh.Locality.SESSION_LOCAL
        self._put_kind = zenoh.SampleKind.PUT
        # one subscriber per watched agent, not every token of the run: with N agents each watching all 3N
        # tokens, the router forwarded O(N^2) of them and each agent handled 3N (a quarter of a 256-agent start)
        watched = ([keys.tokens_all(run)] if self.watch is None else
                   [keys.agent_tokens(run, j) for j in self.watch] + [keys.monitor_tokens(run)])
        self._tok_subs = [s.liveliness().declare_subscriber(key, self._on_token, history=True) for key in watched]
        self.declare_token(keys.alive_key(run, self.i, self.env.digest))
        threading.Thread(target=self._watchdog, name="watchdog", daemon=True).start()

    def _direct_entries(self, bundle) -> tuple[tuple[str, str], ...]:
        """The direct session's config: from the bundle (mutual TLS, its own policy), or plain from --direct-table."""
        from agent_runtime.transport.layout import dial, plain_direct_entries, read_direct_table

        if bundle is not None:
            from agent_runtime.transport.security import agent_role

            return bundle.config_entries(agent_role(self.i), direct=True)
        table = read_direct_table(self.opts.direct_table, sorted(self.union))
        return plain_direct_entries(self.i, table, dial(self.union, self.i))

    def _open_direct(self, entries: Sequence[tuple[str, str]]):
        try:
            return open_session(ZenohOptions(mode="peer"), entries)
        except ConnectionError as exc:
            listen = dict(entries).get("listen/endpoints", "[]")
            raise ConnectionError(f"agent {self.i}: cannot open its direct session listening on {listen} "
                                  f"(another process may already run as agent {self.i} there): {exc}") from None

    def links(self) -> dict[str, list[str]]:
        """Who each session is linked to now (the certificate's common name, or the zenoh id without TLS)."""
        def names(session) -> list[str]:
            try:
                return sorted(ln.auth_identifier or str(ln.zid) for ln in session.info.links())
            except Exception:  # a closing session
                return []
        out = {"router": names(self.session)}
        if self.zsession is not self.session:
            out["direct"] = names(self.zsession)
        return out

    def declare_token(self, key: str) -> None:
        self._tokens.append(self.session.liveliness().declare_token(key))

    # --- publishing ------------------------------------------------------------------
    def put_z(self, payload: bytes) -> None:
        self.z_pub.put(payload)

    def put_telemetry(self, payload: bytes) -> None:
        self.tel_pub.put(payload)

    def telemetry_matched(self) -> bool:
        """Does the telemetry publisher have a matching subscriber (the monitor's) now?"""
        try:
            return bool(self.tel_pub.matching_status.matching)
        except Exception:  # a closing session
            return False

    def put_event(self, payload: bytes) -> None:
        self.event_pub.put(payload)

    # --- waiting ---------------------------------------------------------------------
    def block_on(self, j: int, timeout: float):
        """Block on j's ring until a sample, a poke or ``timeout`` s (the watchdog pokes at the deadline).

        Returns the sample (a poke is a sample too: the receive path drops it).
        An event put into the inbox before the flag is set gets no poke: the
        caller checks the inbox, and so does this method before it blocks.
        """
        self._wait_deadline = time.monotonic() + timeout
        self._waiting_on = j  # from here on a poke lands in this ring
        try:
            if self.inbox.empty():
                return self.rings[j].recv()
            return None
        finally:
            self._waiting_on = None

    def poke(self) -> None:
        """Wake the stepping thread if it blocks on a ring (from any thread): a message only it can see."""
        j = self._waiting_on
        if j is not None:
            try:
                self.zsession.put(keys.z_key(self.env.run, j), self.wake, allowed_destination=self._local)
            except Exception:  # a closing session: the stepping thread is leaving anyway
                pass

    def _watchdog(self) -> None:
        """Wake the stepping thread when the deadline of its wait has passed."""
        while not self._stopped.wait(WATCH_PERIOD):
            if self._waiting_on is not None and time.monotonic() >= self._wait_deadline:
                self.poke()

    # --- tokens ----------------------------------------------------------------------
    def _on_token(self, sample) -> None:
        tok = keys.parse_token(str(sample.key_expr), self.env.run)
        if tok is not None:
            self.inbox.put(InboxKind.TOKEN, tok, sample.kind == self._put_kind)
            self.poke()

    def refresh_tokens(self, wanted: Sequence[str]) -> None:
        """Ask for tokens again (key expressions): a token pushed before a link was up can be missed under load."""
        try:
            for key in wanted:
                for sample in ask_liveliness(self.session, key, 0.2, self._replies):
                    self._on_token(sample)
        except Exception as exc:  # best effort: the pushed tokens still count
            log.debug("agent %d: liveliness query failed: %s", self.i, exc)

    def tokens_now(self, key: str, timeout: float) -> list[keys.Token] | None:
        """The tokens on ``key`` that answer a liveliness query now (None if the query failed)."""
        try:
            found = ask_liveliness(self.session, key, timeout, self._replies)
        except Exception as exc:
            log.debug("agent %d: liveliness query failed: %s", self.i, exc)
            return None
        return [t for s in found if (t := keys.parse_token(str(s.key_expr), self.env.run)) is not None]

    @property
    def _replies(self) -> int:
        """Room for every token of the run (alive, ready, done per agent; the monitor's), and some."""
        return TOKENS_PER_AGENT * len(self.union) + REPLY_SLACK

    def is_alive(self, j: int) -> bool:
        """Does j's alive token answer a query now?  Asked before blaming j: a forged token that came and went
        must not kill a live neighbour."""
        key = keys.alive_key(self.env.run, j, self.env.digest)
        # twice if need be: zenoh 1.10 now and then ends a liveliness query with no reply at all (seen under load)
        return any(self.tokens_now(key, timeout=0.5) for _ in range(ALIVE_QUERIES))

    def router_reachable(self) -> bool:
        """Does the router answer this agent's liveliness query now?

        A client cut off from its router still answers a liveliness query from its own copy of the
        tokens until its lease expires (seen with zenoh 1.10), the query then ending only at its timeout;
        the router's final reply ends it before: so only a query that ended early counts as an answer.
        The query asks for this agent's own token only: one reply.  Asking for every token of the run
        (3N replies, N agents asking at once at the end of a run) took the router past the timeout at
        N = 256, and 172 agents of 256 said they were cut off.
        """
        started = time.monotonic()
        found = self.tokens_now(keys.alive_key(self.env.run, self.i, self.env.digest), timeout=ROUTER_QUERY_TIMEOUT)
        return found is None or time.monotonic() - started < 0.9 * ROUTER_QUERY_TIMEOUT

    # --- closing ---------------------------------------------------------------------
    def close(self) -> None:
        """Stop the watchdog and close the session, waiting at most CLOSE_WAIT: a dead link must not keep us."""
        self._stopped.set()
        if self.session is None:
            return
        sessions = [self.session] + ([self.zsession] if self.zsession not in (None, self.session) else [])

        def close_quietly() -> None:
            for session in sessions:
                try:
                    session.close()
                except Exception:
                    pass
        closer = threading.Thread(target=close_quietly, name="close", daemon=True)
        closer.start()
        closer.join(CLOSE_WAIT)
