"""Where the processes of a secure run live: sites (one router each), the agents on them, their direct links.

A *site* is a machine or a network that has its own router: its name, the
host names or addresses the router (and the site's agents' direct
listeners) are reached at, its router's port, and its agents.  One site is
the classic layout (one router, role ``router``); several sites give one
router per site (roles ``router-<site>``), linked to each other, every
process a client of its own site's router.

On the command line a site reads ``NAME=HOST[,HOST...]:IDS``, with IDS a
comma list of ids and ranges: ``west=10.0.1.1:1-6,9``.

The *direct* endpoints are where each agent's direct session listens
(``--agent-mode peer``): ``tls/<its site's first host>:<direct_port + k>``
for the k-th agent (in id order), unless given one by one (the launcher
picks free ports).  Of two neighbours, the one with the larger id dials the
other, so each pair has exactly one link.
"""
from __future__ import annotations

import re
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from ipaddress import ip_address

from agent_runtime.core.errors import raise_if
from agent_runtime.transport.policy import LAUNCHER, MONITOR, SecurityError, agent_role, router_role

DEFAULT_PORT = 7447          # a router's port
DEFAULT_DIRECT_PORT = 7500   # the first agent's direct listener; the k-th listens on DEFAULT_DIRECT_PORT + k
#: how a direct session retries a neighbour, and a site's router another site's router, that does not listen
#: yet (zenoh's default starts at 1 s); a direct session's ``scouting/delay`` is 0: zenoh.open would otherwise
#: wait 0.5 s for neighbours that may not listen yet
DIAL_RETRY = {"period_init_ms": 50, "period_max_ms": 1000, "period_increase_factor": 2}
_SITE_NAME = re.compile(r"^[A-Za-z0-9_][A-Za-z0-9_.-]{0,31}$")


def endpoint_host(host: str) -> str:
    """A host as it goes into an endpoint (IPv6 addresses in brackets)."""
    try:
        return f"[{host}]" if ip_address(host).version == 6 else host
    except ValueError:
        return host


@dataclass(frozen=True)
class Site:
    """One router and the agents that are its clients."""

    name: str
    hosts: tuple[str, ...]
    agents: tuple[int, ...]
    port: int = DEFAULT_PORT

    def endpoint(self) -> str:
        return f"tls/{endpoint_host(self.hosts[0])}:{self.port}"


@dataclass(frozen=True)
class Layout:
    """The sites of a run, which site holds the monitor and launcher, and the agents' direct endpoints."""

    sites: tuple[Site, ...]
    monitor_site: str
    direct: Mapping[int, str] = field(default_factory=dict)  # agent -> its direct session's listen endpoint
    router_endpoints: Mapping[str, tuple[str, ...]] = field(default_factory=dict)  # site -> endpoints, if not default

    @property
    def single(self) -> bool:
        return len(self.sites) == 1

    def router(self, site: Site) -> str:
        return router_role(None if self.single else site.name)

    def routers(self) -> tuple[str, ...]:
        return tuple(self.router(s) for s in self.sites)

    def site_named(self, name: str) -> Site:
        for s in self.sites:
            if s.name == name:
                return s
        raise SecurityError(f"no site {name!r} in this bundle (sites: {', '.join(s.name for s in self.sites)})")

    def site_of(self, role: str) -> Site:
        """The site a role belongs to (a router's own, an agent's, the monitor's for monitor and launcher)."""
        for s in self.sites:
            if role == self.router(s) or role in (agent_role(i) for i in s.agents):
                return s
        if role in (MONITOR, LAUNCHER):
            return self.site_named(self.monitor_site)
        raise SecurityError(f"role {role!r} is on no site of this bundle")

    def roles_of(self, site: Site) -> tuple[str, ...]:
        """The roles a site's router serves."""
        extra = (MONITOR, LAUNCHER) if site.name == self.monitor_site else ()
        return (*extra, *(agent_role(i) for i in sorted(site.agents)))

    def endpoints(self, site: Site) -> tuple[str, ...]:
        return tuple(self.router_endpoints.get(site.name, ())) or (site.endpoint(),)

    def to_json(self) -> dict:
        return {"sites": [{"name": s.name, "hosts": list(s.hosts), "agents": list(s.agents), "port": s.port,
                           "router_endpoints": list(self.endpoints(s))} for s in self.sites],
                "monitor_site": self.monitor_site, "direct": {str(i): e for i, e in sorted(self.direct.items())}}

    @classmethod
    def from_json(cls, data: dict) -> "Layout":
        sites = tuple(Site(s["name"], tuple(s["hosts"]), tuple(int(i) for i in s["agents"]), int(s["port"]))
                      for s in data["sites"])
        return cls(sites, data["monitor_site"], {int(i): e for i, e in data.get("direct", {}).items()},
                   {s["name"]: tuple(s["router_endpoints"]) for s in data["sites"]})


def dial(graph: Mapping[int, Sequence[int]], i: int) -> list[int]:
    """The neighbours agent i's direct session connects to: those with a smaller id (they dial i otherwise)."""
    from agent_runtime.transport.policy import neighbours

    return [j for j in neighbours(graph, i) if j < i]


def parse_ids(text: str) -> tuple[int, ...]:
    """``1-4,7`` -> (1, 2, 3, 4, 7)."""
    out: list[int] = []
    for part in text.split(","):
        part = part.strip()
        lo, sep, hi = part.partition("-")
        if not lo.isdigit() or (sep and not hi.isdigit()):
            raise ValueError(f"{part!r} is not an agent id or a range like 3-7")
        a, b = int(lo), int(hi) if sep else int(lo)
        if b < a:
            raise ValueError(f"the range {part!r} is empty")
        out.extend(range(a, b + 1))
    return tuple(out)


def parse_site(text: str) -> Site:
    """``NAME=HOST[,HOST...][:PORT]:IDS`` -> a Site; a ValueError says what is wrong and what was expected."""
    name, sep, rest = text.partition("=")
    where, colon, ids = rest.rpartition(":")
    if not sep or not colon or not where or not ids:
        raise ValueError(f"--site {text!r}: expected NAME=HOST[,HOST...]:IDS, e.g. west=10.0.1.1:1-6")
    port = DEFAULT_PORT
    head, c2, maybe_port = where.rpartition(":")
    if c2 and maybe_port.isdigit() and not where.endswith("]"):
        where, port = head, int(maybe_port)
    hosts = tuple(h.strip().strip("[]") for h in where.split(",") if h.strip())
    try:
        agents = parse_ids(ids)
    except ValueError as exc:
        raise ValueError(f"--site {text!r}: {exc}") from None
    return Site(name.strip(), hosts, agents, port)


def local_sites(agents: Sequence[int], ports: Sequence[int], *,
                hosts: Sequence[str] = ("127.0.0.1", "localhost")) -> tuple[Site, ...]:
    """One site per port on these hosts (``site1``, ``site2``, ...), the agents split in id order into blocks
    whose sizes differ by at most one: a layout of several sites rehearsed on one machine (``consensus run
    --sites K``)."""
    agents = sorted(agents)
    k = len(ports)
    if not 1 <= k <= len(agents):
        raise SecurityError(f"cannot split {len(agents)} agents into {k} sites: expected 1 to {len(agents)} sites")
    cuts = [len(agents) * m // k for m in range(k + 1)]
    return tuple(Site(f"site{m + 1}", tuple(hosts), tuple(agents[cuts[m]:cuts[m + 1]]), port)
                 for m, port in enumerate(ports))


def make_layout(agents: Sequence[int], *, sites: Sequence[Site] = (), hosts: Sequence[str] = ("127.0.0.1", "localhost"),
                router_endpoints: Sequence[str] | None = None, monitor_site: str | None = None,
                direct: Mapping[int, str] | None = None, direct_port: int | None = DEFAULT_DIRECT_PORT) -> Layout:
    """Check and complete a layout, listing every problem at once.

    Without ``sites``: one site, ``local``, on ``hosts``, with every agent.
    ``direct`` gives the direct endpoints one by one; otherwise ``direct_port``
    numbers them per agent (None: no direct endpoints).
    """
    problems: list[str] = []
    agents = sorted(agents)
    if not sites:
        sites = (Site("local", tuple(hosts), tuple(agents)),)
    names = [s.name for s in sites]
    for s in sites:
        if not _SITE_NAME.match(s.name):
            problems.append(f"site name {s.name!r}: letters, digits, '_', '.', '-', at most 32, not starting "
                            "with '.' or '-'")
        if not s.hosts:
            problems.append(f"site {s.name!r} has no host: its router certificate needs a name or address")
        if not 0 < s.port < 65536:
            problems.append(f"site {s.name!r}: port {s.port} is not a TCP port")
        if not s.agents:
            problems.append(f"site {s.name!r} has no agents")
    dup = sorted({n for n in names if names.count(n) > 1})
    if dup:
        problems.append(f"sites {dup} are named twice")
    where: dict[int, list[str]] = {}
    for s in sites:
        for i in s.agents:
            where.setdefault(i, []).append(s.name)
    twice = {i: w for i, w in where.items() if len(w) > 1}
    if twice:
        problems.append("agents on more than one site: "
                        + "; ".join(f"{i} on {', '.join(w)}" for i, w in sorted(twice.items())))
    unknown = sorted(set(where) - set(agents))
    if unknown:
        problems.append(f"sites name agents {unknown} that the scenario does not have (agents: {agents})")
    homeless = sorted(set(agents) - set(where))
    if homeless:
        problems.append(f"agents {homeless} are on no site")
    monitor_site = monitor_site or (sites[0].name if sites else "")
    if monitor_site not in names:
        problems.append(f"the monitor's site {monitor_site!r} is not a site ({', '.join(names)})")
    if router_endpoints is not None and len(sites) > 1:
        problems.append("router endpoints can be given only for a single site (each site's comes from its host)")
    for e in router_endpoints or ():
        if not e.startswith("tls/"):
            problems.append(f"router endpoint {e!r} is not a tls/ endpoint")
    if router_endpoints is not None and not router_endpoints:
        problems.append("router_endpoints is empty")
    if direct is not None:
        missing = sorted(set(agents) - set(direct))
        if missing:
            problems.append(f"agents {missing} have no direct endpoint")
        for i, e in sorted(direct.items()):
            if not e.startswith("tls/"):
                problems.append(f"agent {i}: direct endpoint {e!r} is not a tls/ endpoint")
    elif direct_port is not None and not 0 < direct_port <= 65536 - len(agents):
        problems.append(f"direct port {direct_port}: agents would listen on {direct_port}..."
                        f"{direct_port + len(agents) - 1}, not all TCP ports")
    raise_if(problems, SecurityError, header="cannot lay out the run's sites")
    if direct is None and direct_port is not None:
        host = {i: s.hosts[0] for s in sites for i in s.agents}
        direct = {i: f"tls/{endpoint_host(host[i])}:{direct_port + k}" for k, i in enumerate(agents)}
    eps = {s.name: (s.endpoint(),) for s in sites}
    if router_endpoints:
        eps[sites[0].name] = tuple(router_endpoints)
    return Layout(tuple(sites), monitor_site, dict(direct or {}), eps)


def read_direct_table(path: str, ids: Sequence[int]) -> dict[int, str]:
    """A ``--direct-table`` file: {"<agent id>": "<endpoint>"} for every agent; every problem listed at once."""
    import json

    try:
        data = json.loads(open(path, encoding="utf-8").read())
    except OSError as exc:
        raise SecurityError(f"--direct-table {path}: cannot read it ({exc.strerror})") from None
    except ValueError as exc:
        raise SecurityError(f"--direct-table {path}: not JSON ({exc})") from None
    if not isinstance(data, dict):
        raise SecurityError(f"--direct-table {path}: expected an object {{\"<agent id>\": \"<endpoint>\"}}, "
                            f"found {type(data).__name__}")
    problems, table = [], {}
    for k, v in data.items():
        if not (isinstance(k, str) and k.isdigit() and isinstance(v, str) and "/" in v):
            problems.append(f"entry {k!r}: {v!r} is not an agent id and an endpoint like tcp/127.0.0.1:7500")
        else:
            table[int(k)] = v
    missing = sorted(set(ids) - set(table))
    if missing:
        problems.append(f"agents {missing} have no endpoint")
    raise_if(problems, SecurityError, header=f"--direct-table {path} is not usable")
    return table


def plain_direct_entries(i: int, table: Mapping[int, str], dials: Sequence[int]) -> tuple[tuple[str, str], ...]:
    """Agent i's direct session without security (``--insecure``): a peer on its endpoint, dialing ``dials``."""
    import json

    entries = [("mode", "peer"), ("scouting/multicast/enabled", False), ("scouting/gossip/enabled", False),
               ("scouting/delay", 0),
               ("listen/endpoints", [table[i]]), ("connect/endpoints", [table[j] for j in dials]),
               ("connect/retry", DIAL_RETRY), ("transport/unicast/max_links", 1)]
    return tuple((k, json.dumps(v)) for k, v in entries)
