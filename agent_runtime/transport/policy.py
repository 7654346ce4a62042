"""Who may say what: one permission table, expanded into a default-deny Zenoh policy for every node.

``PERMISSIONS`` (run id R, ``{i}`` = the agent that owns the key):

| key expression                     | kind  | written by | read by                                          |
|------------------------------------|-------|------------|--------------------------------------------------|
| consensus/R/z/{i}                  | put   | agent i    | i's out-neighbours, each subscribed on z/{i}     |
|                                    |       |            | (through a router, or on a direct link)          |
| consensus/R/telemetry/{i}          | put   | agent i    | monitor, launcher, subscribed on telemetry/*     |
| consensus/R/event/{i}              | put   | agent i    | monitor, launcher, subscribed on event/*         |
| consensus/R/alive/{i}/<digest>     | token | agent i    | liveliness watchers                              |
| consensus/R/ready/{i}              | token | agent i    | liveliness watchers                              |
| consensus/R/done/{i}               | token | agent i    | liveliness watchers                              |
| consensus/R/monitor/<digest>       | token | monitor    | liveliness watchers                              |
| consensus/R/**                     | watch | -          | agents, monitor, launcher (liveliness subscriber |
|                                    |       |            | with history, and liveliness queries)            |

Nothing else is allowed to anyone.  Zenoh applies access control on every
node, so every node gets its own default-deny policy from this one table,
its subjects named by certificate common names (mutual TLS):

* a **router** (``router_policy``): ingress from a writer, egress to a reader,
  for the roles of its site; other routers of the run are trusted (they
  enforce the same table for their own sites);
* a **client** (``client_policy``): the mirror of its router's rules for it
  (what the router may forward to it is what it accepts; what the router
  accepts from it is what it sends), with the router's certificate as the only
  subject, so an impostor holding another certificate of the run gets nothing;
* an agent's **direct** session (``direct_policy``): a peer linked to its
  neighbours only, carrying the rows marked ``direct`` (the stage values):
  agent i accepts a put on ``z/j`` only from the certificate of agent j, and
  only for its in-neighbours j.

A message crossing a node needs an allow rule on both of its hops: ingress
from the sender, egress to the receiver; a subscription needs the same in the
other direction (the writer's node learns of it, or the writer does not send
at all: write-side filtering).  ``docs/security-policy-notes.md`` has what
was measured.
"""
from __future__ import annotations

from collections.abc import Collection, Iterable, Mapping, Sequence
from dataclasses import dataclass

from agent_runtime.contract.keys import PREFIX, check_run_id
from agent_runtime.core.errors import ConsensusError, raise_if

ROUTER, MONITOR, LAUNCHER = "router", "monitor", "launcher"
AGENT = "agent"                  # in the table: the agent that owns the key (``{i}``)
OUT_NEIGHBOURS = "out-neighbours"  # in the table: every agent that has the owner as in-neighbour

PUT, TOKEN, WATCH = "put", "token", "watch"
INGRESS, EGRESS = "ingress", "egress"


class SecurityError(ConsensusError):
    """A bundle is missing, incomplete, unsafe, or cannot be created."""


def agent_role(i: int) -> str:
    return f"agent-{i}"


def router_role(site: str | None) -> str:
    """``router`` for a run with one router; ``router-<site>`` for one router per site."""
    return ROUTER if site is None else f"{ROUTER}-{site}"


def is_router(role: str) -> bool:
    return role == ROUTER or role.startswith(ROUTER + "-")


@dataclass(frozen=True)
class Grant:
    """One row of the permission table.

    ``key`` is relative to ``consensus/<run>/`` and may hold ``{i}``, the owning
    agent.  ``PUT`` rows: ``writer`` puts on ``key``, ``readers`` subscribe on
    ``subscribe_on`` (the key itself when None).  ``TOKEN`` rows: ``writer``
    declares liveliness tokens on ``key``; every ``WATCH`` role sees them.
    ``WATCH`` rows: ``readers`` declare liveliness subscribers and queries on
    ``key``.  ``direct`` rows (agent to agent) may also travel on the agents'
    direct links.
    """

    key: str
    kind: str
    writer: str | None = None
    readers: tuple[str, ...] | str = ()
    subscribe_on: str | None = None
    direct: bool = False


PERMISSIONS: tuple[Grant, ...] = (
    Grant("z/{i}", PUT, AGENT, readers=OUT_NEIGHBOURS, direct=True),
    Grant("telemetry/{i}", PUT, AGENT, readers=(MONITOR, LAUNCHER), subscribe_on="telemetry/*"),
    Grant("event/{i}", PUT, AGENT, readers=(MONITOR, LAUNCHER), subscribe_on="event/*"),
    Grant("alive/{i}/*", TOKEN, AGENT),
    Grant("ready/{i}", TOKEN, AGENT),
    Grant("done/{i}", TOKEN, AGENT),
    Grant("monitor/*", TOKEN, MONITOR),
    Grant("**", WATCH, readers=(AGENT, MONITOR, LAUNCHER)),
)

# Zenoh ACL message names.  Replies to liveliness queries travel as
# liveliness_token messages (egress), so a watcher needs no "reply" rule.
_PUT_MESSAGES = ("put",)
_SUBSCRIBE_MESSAGES = ("declare_subscriber",)
_TOKEN_MESSAGES = ("liveliness_token",)
_WATCH_MESSAGES = ("declare_liveliness_subscriber", "liveliness_query")
#: what one router of the run may pass to another (they trust each other: each enforces the table at its edge)
ROUTER_MESSAGES = _PUT_MESSAGES + _SUBSCRIBE_MESSAGES + _TOKEN_MESSAGES + _WATCH_MESSAGES

Rules = dict[tuple[str, str, str], set[str]]  # (subject role, flow, message) -> key expressions


def _readers(g: Grant) -> tuple[str, ...]:
    return g.readers if isinstance(g.readers, tuple) else (g.readers,)


def _check_table(table: Sequence[Grant]) -> None:
    """The table is code: a malformed row is a programming error, caught on first use."""
    for g in table:
        owned = "{i}" in g.key
        assert g.kind in (PUT, TOKEN, WATCH), g
        assert (g.writer is None) == (g.kind == WATCH), g
        assert (g.writer == AGENT) == owned or g.kind == WATCH, f"{g}: agent keys carry {{i}}"
        assert OUT_NEIGHBOURS not in _readers(g) or owned, g
        assert g.kind == PUT or g.subscribe_on is None, g
        assert not g.direct or (g.kind == PUT and _readers(g) == (OUT_NEIGHBOURS,)), f"{g}: direct is agent to agent"


def check_graph(in_neighbours: Mapping[int, Sequence[int]]) -> dict[int, tuple[int, ...]]:
    """The run's union graph (agent -> in-neighbours), every problem listed at once."""
    problems = []
    graph: dict[int, tuple[int, ...]] = {}
    for i, ins in in_neighbours.items():
        if not isinstance(i, int) or isinstance(i, bool) or i < 0:
            problems.append(f"agent id {i!r} must be a non-negative integer")
            continue
        bad = [j for j in ins if j not in in_neighbours]
        if bad:
            problems.append(f"agent {i}: in-neighbours {bad} are not agents of the run "
                            f"(agents: {sorted(in_neighbours)})")
        graph[i] = tuple(dict.fromkeys(j for j in ins if j in in_neighbours and j != i))
    if not in_neighbours:
        problems.append("the run has no agents")
    raise_if(problems, SecurityError, header="cannot build the access-control policy")
    return graph


def out_neighbours(graph: Mapping[int, Sequence[int]]) -> dict[int, list[int]]:
    out: dict[int, list[int]] = {i: [] for i in sorted(graph)}
    for j in sorted(graph):
        for i in graph[j]:
            out[i].append(j)
    return out


def neighbours(graph: Mapping[int, Sequence[int]], i: int) -> list[int]:
    """Everyone agent i shares a direct link with: its in- and out-neighbours."""
    return sorted(set(graph[i]) | set(out_neighbours(graph)[i]))


def permissions(run_id: str, in_neighbours: Mapping[int, Sequence[int]], *,
                roles: Collection[str] | None = None) -> Rules:
    """The table expanded for a router: (role, flow, message) -> key expressions the router lets through.

    ``ingress`` is what the router accepts from that role, ``egress`` what it
    forwards to it.  ``roles``: only the rules of these roles (the same rules
    as the full table's for them).  A client needs only its own: expanding
    every role's for each of N clients made the secure start O(N^2) (70 s of
    CPU for the bundle at N = 256).
    """
    check_run_id(run_id)
    graph = check_graph(in_neighbours)
    agents = sorted(graph)
    out = out_neighbours(graph)
    base = f"{PREFIX}/{run_id}/"
    allowed: Rules = {}
    keep = None if roles is None else frozenset(roles)

    def allow(role: str, flow: str, messages: Sequence[str], key: str) -> None:
        if keep is not None and role not in keep:
            return
        for m in messages:
            allowed.setdefault((role, flow, m), set()).add(base + key)

    def expand(who: str, owner: int | None) -> list[str]:
        if who == AGENT:
            return [agent_role(i) for i in agents] if owner is None else [agent_role(owner)]
        if who == OUT_NEIGHBOURS:
            assert owner is not None, "out-neighbours need an owning agent"
            return [agent_role(j) for j in out[owner]]
        return [who]

    _check_table(PERMISSIONS)
    watchers = sorted({r for g in PERMISSIONS if g.kind == WATCH for w in _readers(g)
                       for r in expand(w, None)})
    for g in PERMISSIONS:
        if g.kind == WATCH:
            for w in watchers:
                allow(w, INGRESS, _WATCH_MESSAGES, g.key)
            continue
        if g.kind == TOKEN:  # every watcher sees every token (the owner chunk as a wildcard)
            for w in watchers:
                allow(w, EGRESS, _TOKEN_MESSAGES, g.key.replace("{i}", "*"))
        assert g.writer is not None
        for owner in (agents if "{i}" in g.key else [None]):
            key = g.key if owner is None else g.key.format(i=owner)
            writers = expand(g.writer, owner)
            for writer in writers:
                allow(writer, INGRESS, _TOKEN_MESSAGES if g.kind == TOKEN else _PUT_MESSAGES, key)
            if g.kind != PUT:
                continue
            sub = g.subscribe_on or key
            readers = [r for w in _readers(g) for r in expand(w, owner)]
            for r in readers:
                allow(r, INGRESS, _SUBSCRIBE_MESSAGES, sub)
                allow(r, EGRESS, _PUT_MESSAGES, key)
            if readers:  # the router announces the readers' subscriptions to the writer
                for writer in writers:
                    allow(writer, EGRESS, _SUBSCRIBE_MESSAGES, sub)
    return allowed


def _section(rules: Rules) -> dict:
    """An ``access_control`` section: default deny, one allow rule per (subject, flow, message)."""
    out = []
    roles = sorted({role for role, _, _ in rules})
    subjects = [{"id": role, "cert_common_names": [role]} for role in roles]
    ids: dict[str, list[str]] = {role: [] for role in roles}
    for (role, flow, message), keys in sorted(rules.items()):
        rid = f"{role}:{flow}:{message}"
        out.append({"id": rid, "messages": [message], "flows": [flow],
                    "permission": "allow", "key_exprs": sorted(keys)})
        ids[role].append(rid)
    policies = [{"id": role, "rules": ids[role], "subjects": [role]} for role in roles]
    return {"enabled": True, "default_permission": "deny", "rules": out,
            "subjects": subjects, "policies": policies}


def router_policy(run_id: str, in_neighbours: Mapping[int, Sequence[int]], *,
                  roles: Iterable[str] | None = None, routers: Iterable[str] = ()) -> dict:
    """A router's ``access_control`` section.

    ``roles``: the roles this router serves (its site's agents, and the monitor
    and launcher if they are on its site); None: every role (one router for the
    run).  ``routers``: the run's other routers, trusted with every message
    kind on the run's keys (each enforces the table at its own edge).
    """
    allowed = permissions(run_id, in_neighbours, roles=roles)
    for r in routers:
        for flow in (INGRESS, EGRESS):
            for m in ROUTER_MESSAGES:
                allowed[(r, flow, m)] = {f"{PREFIX}/{run_id}/**"}
    return _section(allowed)


def access_control_policy(run_id: str, in_neighbours: Mapping[int, Sequence[int]]) -> dict:
    """The policy of the run's one router: every role, default deny."""
    return router_policy(run_id, in_neighbours)


_FLIP = {INGRESS: EGRESS, EGRESS: INGRESS}


def client_policy(run_id: str, in_neighbours: Mapping[int, Sequence[int]], role: str, router: str) -> dict:
    """The ``access_control`` section of a client's own session: its router's rules for it, mirrored.

    What the router forwards to ``role`` is what ``role`` accepts from the
    router; what the router accepts from it is what it sends.  The only
    subject is the router's certificate (``router``), so a process that poses
    as the router with another certificate of the run gets nothing from this
    client and can tell it nothing.
    """
    mirrored: Rules = {}
    for (who, flow, message), keys in permissions(run_id, in_neighbours, roles=(role,)).items():
        if who == role:
            mirrored.setdefault((router, _FLIP[flow], message), set()).update(keys)
    return _section(mirrored)


def direct_policy(run_id: str, in_neighbours: Mapping[int, Sequence[int]], i: int) -> dict:
    """The ``access_control`` section of agent i's direct session (a peer linked to its neighbours).

    For every ``direct`` row: i puts its own key to each out-neighbour k and
    accepts k's subscription to it; i accepts the key of each in-neighbour j
    from j's certificate only, and declares its subscription to j.  Nothing
    else crosses a direct link.
    """
    check_run_id(run_id)
    graph = check_graph(in_neighbours)
    if i not in graph:
        raise SecurityError(f"agent {i} is not an agent of the run (agents: {sorted(graph)})")
    out = out_neighbours(graph)
    base = f"{PREFIX}/{run_id}/"
    rules: Rules = {}

    def allow(j: int, flow: str, messages: Sequence[str], key: str) -> None:
        for m in messages:
            rules.setdefault((agent_role(j), flow, m), set()).add(base + key)

    _check_table(PERMISSIONS)
    for g in PERMISSIONS:
        if not g.direct:
            continue
        mine = g.key.format(i=i)
        for k in out[i]:
            allow(k, EGRESS, _PUT_MESSAGES, mine)
            allow(k, INGRESS, _SUBSCRIBE_MESSAGES, (g.subscribe_on or g.key).format(i=i))
        for j in graph[i]:
            allow(j, INGRESS, _PUT_MESSAGES, g.key.format(i=j))
            allow(j, EGRESS, _SUBSCRIBE_MESSAGES, (g.subscribe_on or g.key).format(i=j))
    return _section(rules)
