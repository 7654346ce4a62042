"""Mutual TLS for every process of a run, and a default-deny Zenoh access-control policy.

Who may say what is one table, ``PERMISSIONS`` (run id R, ``{i}`` = the agent that owns the key):

| key expression                     | kind  | written by | read by                                          |
|------------------------------------|-------|------------|--------------------------------------------------|
| consensus/R/z/{i}                  | put   | agent i    | i's out-neighbours, each subscribed on z/{i}     |
| consensus/R/telemetry/{i}          | put   | agent i    | monitor, launcher, subscribed on telemetry/*     |
| consensus/R/event/{i}              | put   | agent i    | monitor, launcher, subscribed on event/*         |
| consensus/R/alive/{i}/<digest>     | token | agent i    | liveliness watchers                              |
| consensus/R/ready/{i}              | token | agent i    | liveliness watchers                              |
| consensus/R/done/{i}               | token | agent i    | liveliness watchers                              |
| consensus/R/monitor/<digest>       | token | monitor    | liveliness watchers                              |
| consensus/R/**                     | watch | -          | agents, monitor, launcher (liveliness subscriber |
|                                    |       |            | with history, and liveliness queries)            |

Nothing else is allowed to anyone.  The router enforces it: every agent, the
monitor and an out-of-process launcher are Zenoh *clients* of one router, each
authenticated by a certificate from the run's own CA whose common name is its
role (``router``, ``monitor``, ``launcher``, ``agent-<i>``); the router's
``access_control`` section names its subjects by ``cert_common_names``.  With
``default_permission: "deny"`` a message crossing the router needs an allow rule
on both hops: *ingress* from the sender's subject and *egress* to the
receiver's subject, and declarations need the same (a subscriber declared by a
reader comes in; the router's announcement of it goes out to the writer, whose
session otherwise does not send at all: write-side filtering).  See
``docs/security-policy-notes.md`` for what was measured.

The router's own session (the launcher's, in the default topology) is not
subject to ingress rules: it receives everything, and what it sends to a client
is filtered only by that client's egress rules.  It is trusted: it made the
bundle.  Every session also sees its own puts and tokens locally; the policy
protects the others from it.

A bundle is a directory, mode 0700::

    ca.pem                       the run's CA certificate (its private key is never written:
                                 no one can mint a new identity for the run afterwards)
    <role>.pem, <role>.key       each role's certificate and private key (0600)
    <role>.json5                 a complete zenoh config for that role (``--zenoh-config``)
    manifest.json                run id, roles, endpoints, hosts, the directory it was made in

Moving a bundle.  The ``<role>.json5`` files name the key files by absolute path
(zenoh resolves relative paths against the working directory, not the config
file).  Two things keep them right after a move: ``SecureBundle.config_entries``
always rebuilds the paths from where the bundle is now, and ``load_bundle``
rewrites the ``.json5`` files it finds when the manifest says the bundle was
made elsewhere (if the directory is read-only it leaves them; the entries are
still right).  To run a role on another machine copy only what that role needs
(``SecureBundle.files_for(role)``: ca.pem, the role's .pem/.key/.json5 and
manifest.json, keeping the key 0600) and open it there with
``load_bundle(dir, roles=[role])``.  Give the router's host name or address in
``hosts`` (it goes in the router certificate's subject alternative names,
checked by every client) and the router's endpoint in ``router_endpoints``.
"""
from __future__ import annotations

import datetime as _dt
import json
import os
import stat
from collections.abc import Iterable, Mapping, Sequence
from dataclasses import dataclass, field
from ipaddress import ip_address
from pathlib import Path

from agent_runtime.contract.keys import MAX_RUN_ID, PREFIX, check_run_id
from agent_runtime.contract.zenoh_options import DEFAULT_PORT
from agent_runtime.core.errors import ConsensusError, raise_if
from agent_runtime.system.files import write_atomic

ROUTER, MONITOR, LAUNCHER = "router", "monitor", "launcher"
AGENT = "agent"                  # in the table: the agent that owns the key (``{i}``)
OUT_NEIGHBOURS = "out-neighbours"  # in the table: every agent that has the owner as in-neighbour

PUT, TOKEN, WATCH = "put", "token", "watch"
MANIFEST_VERSION = 1


class SecurityError(ConsensusError):
    """A bundle is missing, incomplete, unsafe, or cannot be created."""


def agent_role(i: int) -> str:
    return f"agent-{i}"


# --------------------------------------------------------------------------- the table


@dataclass(frozen=True)
class Grant:
    """One row of the permission table.

    ``key`` is relative to ``consensus/<run>/`` and may hold ``{i}``, the owning
    agent.  ``PUT`` rows: ``writer`` puts on ``key``, ``readers`` subscribe on
    ``subscribe_on`` (the key itself when None).  ``TOKEN`` rows: ``writer``
    declares liveliness tokens on ``key``; every ``WATCH`` role sees them.
    ``WATCH`` rows: ``readers`` declare liveliness subscribers and queries on
    ``key``.
    """

    key: str
    kind: str
    writer: str | None = None
    readers: tuple[str, ...] | str = ()
    subscribe_on: str | None = None


PERMISSIONS: tuple[Grant, ...] = (
    Grant("z/{i}", PUT, AGENT, readers=OUT_NEIGHBOURS),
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


def roles_for(agents: Iterable[int]) -> tuple[str, ...]:
    return (ROUTER, MONITOR, LAUNCHER, *(agent_role(i) for i in sorted(agents)))


def _check_graph(in_neighbours: Mapping[int, Sequence[int]]) -> dict[int, tuple[int, ...]]:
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
        graph[i] = tuple(j for j in ins if j in in_neighbours)
    if not in_neighbours:
        problems.append("the run has no agents")
    raise_if(problems, SecurityError, header="cannot build the access-control policy")
    return graph


def permissions(run_id: str, in_neighbours: Mapping[int, Sequence[int]]
                ) -> dict[tuple[str, str, str], set[str]]:
    """The table expanded: (role, flow, message) -> key expressions the router lets through.

    ``ingress`` is what the router accepts from that role, ``egress`` what it
    forwards to it.
    """
    check_run_id(run_id)
    graph = _check_graph(in_neighbours)
    agents = sorted(graph)
    out: dict[int, list[int]] = {i: [] for i in agents}
    for j in agents:
        for i in dict.fromkeys(graph[j]):
            out[i].append(j)
    base = f"{PREFIX}/{run_id}/"
    allowed: dict[tuple[str, str, str], set[str]] = {}

    def allow(role: str, flow: str, messages: Sequence[str], key: str) -> None:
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
                allow(w, "ingress", _WATCH_MESSAGES, g.key)
            continue
        if g.kind == TOKEN:  # every watcher sees every token (the owner chunk as a wildcard)
            for w in watchers:
                allow(w, "egress", _TOKEN_MESSAGES, g.key.replace("{i}", "*"))
        assert g.writer is not None
        for owner in (agents if "{i}" in g.key else [None]):
            key = g.key if owner is None else g.key.format(i=owner)
            writers = expand(g.writer, owner)
            for writer in writers:
                allow(writer, "ingress", _TOKEN_MESSAGES if g.kind == TOKEN else _PUT_MESSAGES, key)
            if g.kind != PUT:
                continue
            sub = g.subscribe_on or key
            readers = [r for w in _readers(g) for r in expand(w, owner)]
            for r in readers:
                allow(r, "ingress", _SUBSCRIBE_MESSAGES, sub)
                allow(r, "egress", _PUT_MESSAGES, key)
            if readers:  # the router announces the readers' subscriptions to the writer
                for writer in writers:
                    allow(writer, "egress", _SUBSCRIBE_MESSAGES, sub)
    return allowed


def access_control_policy(run_id: str, in_neighbours: Mapping[int, Sequence[int]]) -> dict:
    """The router's ``access_control`` section: default deny, one allow rule per (role, flow, message)."""
    allowed = permissions(run_id, in_neighbours)
    rules = []
    roles = sorted({role for role, _, _ in allowed})
    subjects = [{"id": role, "cert_common_names": [role]} for role in roles]
    ids: dict[str, list[str]] = {role: [] for role in roles}
    for (role, flow, message), keys in sorted(allowed.items()):
        rid = f"{role}:{flow}:{message}"
        rules.append({"id": rid, "messages": [message], "flows": [flow],
                      "permission": "allow", "key_exprs": sorted(keys)})
        ids[role].append(rid)
    policies = [{"id": role, "rules": ids[role], "subjects": [role]} for role in roles]
    return {"enabled": True, "default_permission": "deny", "rules": rules,
            "subjects": subjects, "policies": policies}


# --------------------------------------------------------------------------- the bundle

_TLS = "transport/link/tls"


@dataclass(frozen=True)
class SecureBundle:
    """A directory holding the run's CA certificate and one certificate, key and config per role."""

    directory: Path
    run_id: str
    roles: tuple[str, ...]
    router_endpoints: tuple[str, ...] = ()  # empty: read from the manifest
    # the router's access_control section; None: read from the manifest
    policy: dict | None = field(default=None, repr=False, compare=False)

    def _from_manifest(self, key: str):
        try:
            return json.loads(self.manifest.read_text(encoding="utf-8"))[key]
        except (OSError, ValueError, KeyError) as exc:
            raise SecurityError(f"bundle {self.directory}: cannot read {key!r} from manifest.json "
                                f"({type(exc).__name__}: {exc})") from None

    @property
    def ca(self) -> Path:
        return self.directory / "ca.pem"

    def _known(self, role: str) -> str:
        if role not in self.roles:
            raise SecurityError(f"role {role!r} is not in the bundle at {self.directory} "
                                f"(roles: {', '.join(self.roles)})")
        return role

    def cert(self, role: str) -> Path:
        return self.directory / f"{self._known(role)}.pem"

    def key(self, role: str) -> Path:
        return self.directory / f"{self._known(role)}.key"

    def config_file(self, role: str) -> Path:
        return self.directory / f"{self._known(role)}.json5"

    @property
    def manifest(self) -> Path:
        return self.directory / "manifest.json"

    def files_for(self, role: str) -> tuple[Path, ...]:
        """What a machine that runs only ``role`` needs (copy these, keep the key 0600)."""
        return (self.ca, self.cert(role), self.key(role), self.config_file(role), self.manifest)

    def config_entries(self, role: str, *, listen: Sequence[str] = (),
                       connect: Sequence[str] = ()) -> tuple[tuple[str, str], ...]:
        """(zenoh config key, JSON5 value) pairs for ``zenoh.Config.insert_json5``.

        The mode is pinned (router for the router, client for everyone else: a
        peer could link to another peer directly, around the router's ACL),
        multicast scouting is off, only TLS links are allowed, and the paths are
        those of the bundle where it is now.  ``listen``/``connect`` replace the
        bundle's endpoints when given; otherwise the router listens on, and
        every client connects to, ``router_endpoints``.
        """
        self._known(role)
        router = role == ROUTER
        endpoints = self.router_endpoints or tuple(self._from_manifest("router_endpoints"))
        tls = {"root_ca_certificate": str(self.ca), "enable_mtls": True,
               "close_link_on_expiration": True}
        if router:
            tls |= {"listen_certificate": str(self.cert(role)), "listen_private_key": str(self.key(role))}
        else:
            tls |= {"connect_certificate": str(self.cert(role)),
                    "connect_private_key": str(self.key(role)), "verify_name_on_connect": True}
        entries: list[tuple[str, object]] = [
            ("mode", "router" if router else "client"),
            ("scouting/multicast/enabled", False),
            ("transport/link/protocols", ["tls"]),
        ]
        entries += [(f"{_TLS}/{k}", v) for k, v in tls.items()]
        if router:
            entries.append(("listen/endpoints", list(tuple(listen) or endpoints)))
            if connect:
                entries.append(("connect/endpoints", list(connect)))
            policy = self.policy if self.policy is not None else self._from_manifest("access_control")
            entries.append(("access_control", policy))
        else:
            entries.append(("connect/endpoints", list(tuple(connect) or endpoints)))
            entries.append(("listen/endpoints", list(listen)))
        return tuple((k, json.dumps(v)) for k, v in entries)

    def config_json5(self, role: str) -> str:
        """The ``<role>.json5`` text: a whole zenoh config for that role."""
        tree: dict = {}
        for key, value in self.config_entries(role):
            node = tree
            *parents, leaf = key.split("/")
            for p in parents:
                node = node.setdefault(p, {})
            node[leaf] = json.loads(value)
        head = (f"// zenoh config for role {role!r} of run {self.run_id!r}; "
                "made by agent_runtime.transport.security (paths are absolute)\n")
        return head + json.dumps(tree, indent=2) + "\n"


def _write_private(path: Path, data: bytes) -> None:
    """Create a file readable by its owner only; never over an existing one."""
    fd = os.open(path, os.O_WRONLY | os.O_CREAT | os.O_EXCL, 0o600)
    with os.fdopen(fd, "wb") as f:
        f.write(data)
    os.chmod(path, 0o600)  # the umask cannot widen it, but be explicit


def _write_public(path: Path, text: str) -> None:
    write_atomic(path, text, mode=0o644)


# --------------------------------------------------------------------------- router hosts

MAX_DNS_NAME = 253  # characters of a DNS name in its ASCII form (RFC 1035, without the root's dot)
MAX_DNS_LABEL = 63
_LDH = frozenset("abcdefghijklmnopqrstuvwxyzABCDEFGHIJKLMNOPQRSTUVWXYZ0123456789-")


def _shown(host: str) -> str:
    return repr(host) if len(host) <= 40 else f"{host[:24]!r}... ({len(host)} characters)"


def _host_problem(host: object) -> tuple[str | None, str | None]:
    """(the host as it goes into a certificate and an endpoint, None) or (None, what is wrong with it)."""
    from encodings import idna

    if not isinstance(host, str):
        return None, f"{type(host).__name__} {host!r:.40} is not a string"
    if not host:
        return None, "'' is empty"
    if any(c.isspace() or not c.isprintable() for c in host):
        return None, f"{_shown(host)} holds a space or a control character"
    try:
        addr = ip_address(host)
    except ValueError:
        addr = None
    if addr is not None:
        if getattr(addr, "scope_id", None):
            return None, f"{_shown(host)} has a zone index, which a certificate cannot hold"
        mapped = getattr(addr, "ipv4_mapped", None) or addr
        if mapped.is_unspecified or str(mapped) == "255.255.255.255" or mapped.is_multicast:
            return None, f"{_shown(host)} is not an address a client can connect to (it is " + \
                ("the unspecified address: listen there with --listen, give the router's real address here)"
                 if mapped.is_unspecified else "a broadcast or multicast address)")
        return str(addr), None
    if len(host) > 4 * MAX_DNS_NAME:
        return None, f"{_shown(host)} has more than {MAX_DNS_NAME} characters"
    ascii_bad = {c for c in host if c.isascii()} - _LDH - {"."}
    if ascii_bad:
        return None, (f"{_shown(host)} holds {''.join(sorted(ascii_bad))!r} (a DNS name is letters, digits and '-' "
                      "in labels separated by '.')")
    if host.endswith("."):
        return None, f"{_shown(host)} ends with '.' (write the name without the root's dot)"
    labels = []
    for label in host.split("."):
        if not label:
            return None, f"{_shown(host)} has an empty label"
        if not label.isascii():
            try:  # an internationalised name goes in as its A-label (IDNA 2003, the standard library's codec)
                label = idna.ToASCII(label).decode("ascii")
            except UnicodeError as exc:
                return None, f"{_shown(host)} cannot be IDNA-encoded ({exc})"
        if len(label) > MAX_DNS_LABEL:
            return None, f"{_shown(host)} has a label of {len(label)} characters, at most {MAX_DNS_LABEL} are allowed"
        if not set(label) <= _LDH:  # an IDNA mapping gave something a DNS name cannot hold
            return None, f"{_shown(host)} holds {''.join(sorted(set(label) - _LDH))!r} once IDNA-encoded"
        if label.startswith("-") or label.endswith("-"):
            return None, f"{_shown(host)} has a label that starts or ends with '-'"
        labels.append(label)
    name = ".".join(labels)
    if len(name) > MAX_DNS_NAME:
        return None, f"{_shown(host)} has {len(name)} characters, a DNS name at most {MAX_DNS_NAME}"
    if labels[-1].isdigit():
        return None, f"{_shown(host)} is neither an IP address nor a DNS name (its last label is a number)"
    return name, None


def check_hosts(hosts: Iterable[str]) -> tuple[str, ...]:
    """The router's hosts as they go into its certificate and the endpoints, or one error naming every bad one.

    Each host is an IP address a client can connect to (not ``0.0.0.0``, ``::``, a broadcast or a
    multicast address; no zone index) or a DNS name: labels of letters, digits and ``-`` (at most 63
    characters each, 253 in all); an internationalised name is IDNA-encoded (``bücher.example`` ->
    ``xn--bcher-kva.example``).  Duplicates are dropped, the order kept (the first is the endpoint).
    """
    hosts = list(hosts)
    good: list[str] = []
    bad: list[str] = []
    for h in hosts:
        name, problem = _host_problem(h)
        if problem is not None:
            bad.append(problem)
        elif name not in good:
            good.append(name)
    if bad:
        raise SecurityError(f"{len(bad)} bad router host{'s' if len(bad) > 1 else ''} (each must be an IP "
                            f"address or a DNS name): " + "; ".join(bad))
    if not good:
        raise SecurityError("no router host: the router certificate needs at least one host name or address")
    return tuple(good)


def _san(hosts: Sequence[str]):
    from cryptography import x509

    names = []
    for h in hosts:
        try:
            names.append(x509.IPAddress(ip_address(h)))
        except ValueError:
            names.append(x509.DNSName(h))
    return x509.SubjectAlternativeName(names)


CA_COMMON_NAME = "consensus CA"
ORGANIZATION = "consensus run"


def _subject(common_name: str, run_id: str):
    """CN = the role (what the router's policy matches), O = the project, OU = the run id, whole.

    An X.509 attribute holds at most 64 characters (RFC 5280 upper bounds), and so does a run id
    (``keys.MAX_RUN_ID``): the run id gets an attribute of its own, never a prefix that could
    push it over the bound or a truncation that could make two runs look alike.
    """
    from cryptography import x509
    from cryptography.x509.oid import NameOID

    assert len(run_id) <= MAX_RUN_ID <= 64 and len(common_name) <= 64, (common_name, run_id)
    return x509.Name([x509.NameAttribute(NameOID.COMMON_NAME, common_name),
                      x509.NameAttribute(NameOID.ORGANIZATION_NAME, ORGANIZATION),
                      x509.NameAttribute(NameOID.ORGANIZATIONAL_UNIT_NAME, run_id)])


def run_id_of_certificate(cert) -> str | None:
    """The run id a certificate of a bundle was issued for (its OU), or None."""
    from cryptography.x509.oid import NameOID

    ous = cert.subject.get_attributes_for_oid(NameOID.ORGANIZATIONAL_UNIT_NAME)
    return ous[0].value if len(ous) == 1 else None


def _issue(subject_cn: str, key, issuer_cert, issuer_key, *, days: int, ca: bool = False,
           hosts: Sequence[str] = (), server: bool = False, run_id: str = ""):
    from cryptography import x509
    from cryptography.hazmat.primitives import hashes
    from cryptography.x509.oid import ExtendedKeyUsageOID

    now = _dt.datetime.now(_dt.UTC)
    name = _subject(subject_cn, run_id)
    b = (x509.CertificateBuilder()
         .subject_name(name)
         .issuer_name(name if issuer_cert is None else issuer_cert.subject)
         .public_key(key.public_key())
         .serial_number(x509.random_serial_number())
         .not_valid_before(now - _dt.timedelta(minutes=5))  # tolerate small clock skew
         .not_valid_after(now + _dt.timedelta(days=days))
         .add_extension(x509.SubjectKeyIdentifier.from_public_key(key.public_key()), critical=False))
    if ca:
        b = (b.add_extension(x509.BasicConstraints(ca=True, path_length=0), critical=True)
              .add_extension(x509.KeyUsage(digital_signature=True, key_cert_sign=True, crl_sign=True,
                                           content_commitment=False, key_encipherment=False,
                                           data_encipherment=False, key_agreement=False,
                                           encipher_only=False, decipher_only=False), critical=True))
    else:
        usages = [ExtendedKeyUsageOID.CLIENT_AUTH] + ([ExtendedKeyUsageOID.SERVER_AUTH] if server else [])
        b = (b.add_extension(x509.BasicConstraints(ca=False, path_length=None), critical=True)
              .add_extension(x509.KeyUsage(digital_signature=True, key_cert_sign=False, crl_sign=False,
                                           content_commitment=False, key_encipherment=False,
                                           data_encipherment=False, key_agreement=False,
                                           encipher_only=False, decipher_only=False), critical=True)
              .add_extension(x509.ExtendedKeyUsage(usages), critical=False)
              .add_extension(x509.AuthorityKeyIdentifier.from_issuer_public_key(issuer_key.public_key()),
                             critical=False)
              .add_extension(_san(hosts if server else [subject_cn]), critical=False))
    return b.sign(issuer_key if issuer_key is not None else key, hashes.SHA256())


def _pem_cert(cert) -> bytes:
    from cryptography.hazmat.primitives import serialization

    return cert.public_bytes(serialization.Encoding.PEM)


def _pem_key(key) -> bytes:
    from cryptography.hazmat.primitives import serialization

    return key.private_bytes(serialization.Encoding.PEM, serialization.PrivateFormat.PKCS8,
                             serialization.NoEncryption())


def create_bundle(directory: Path, run_id: str, in_neighbours: Mapping[int, Sequence[int]], *,
                  hosts: Sequence[str] = ("127.0.0.1", "localhost"),
                  router_endpoints: Sequence[str] | None = None, days: int = 30,
                  force: bool = False) -> SecureBundle:
    """A fresh CA and one certificate per role (CN = role); the router's has SANs for ``hosts``.

    ``router_endpoints`` default to ``tls/<hosts[0]>:DEFAULT_PORT``: the router listens
    there and every client connects there.  Refuses a non-empty ``directory``
    unless ``force`` (which replaces the bundle files in it).
    """
    from cryptography.hazmat.primitives.asymmetric import ec

    directory = Path(directory).resolve()
    problems = []
    try:
        check_run_id(run_id)
    except ValueError as exc:
        problems.append(str(exc))
    try:
        hosts = check_hosts(hosts)
    except SecurityError as exc:
        problems.append(str(exc))
        hosts = ()
    if days < 1:
        problems.append(f"days must be at least 1, got {days}")
    endpoints = tuple(router_endpoints) if router_endpoints is not None else (
        (f"tls/{_endpoint_host(hosts[0])}:{DEFAULT_PORT}",) if hosts else ())
    for e in endpoints:
        if not e.startswith("tls/"):
            problems.append(f"router endpoint {e!r} is not a tls/ endpoint")
    if router_endpoints is not None and not endpoints:
        problems.append("router_endpoints is empty")
    if directory.exists() and not directory.is_dir():
        problems.append(f"{directory} exists and is not a directory")
    elif directory.is_dir() and any(directory.iterdir()) and not force:
        problems.append(f"{directory} is not empty: refusing to overwrite a bundle "
                        "(pass force=True to replace it)")
    try:
        policy = access_control_policy(run_id, in_neighbours) if not problems else None
    except (SecurityError, ValueError) as exc:
        problems.extend(getattr(exc, "problems", (str(exc),)))
    raise_if(problems, SecurityError, header=f"cannot create a security bundle in {directory}")

    directory.mkdir(parents=True, exist_ok=True)
    os.chmod(directory, 0o700)
    roles = roles_for(in_neighbours)
    bundle = SecureBundle(directory, run_id, roles, endpoints, policy)
    stale = [bundle.ca, bundle.manifest] + [p for r in roles
                                           for p in (bundle.cert(r), bundle.key(r), bundle.config_file(r))]
    if force:
        for p in stale:
            p.unlink(missing_ok=True)

    ca_key = ec.generate_private_key(ec.SECP256R1())
    ca_cert = _issue(CA_COMMON_NAME, ca_key, None, None, days=days, ca=True, run_id=run_id)
    _write_public(bundle.ca, _pem_cert(ca_cert).decode())
    for role in roles:
        key = ec.generate_private_key(ec.SECP256R1())
        cert = _issue(role, key, ca_cert, ca_key, days=days, server=role == ROUTER,
                      hosts=hosts, run_id=run_id)
        _write_private(bundle.key(role), _pem_key(key))
        _write_public(bundle.cert(role), _pem_cert(cert).decode())
        _write_public(bundle.config_file(role), bundle.config_json5(role))
    del ca_key  # never written: the bundle cannot mint new identities
    manifest = {"format": MANIFEST_VERSION, "kind": "consensus-runtime security bundle",
                "run_id": run_id, "roles": list(roles), "router_endpoints": list(endpoints),
                "hosts": list(hosts), "directory": str(directory),
                "created": _dt.datetime.now(_dt.UTC).isoformat(timespec="seconds"),
                "days": days, "in_neighbours": {str(i): list(v) for i, v in in_neighbours.items()},
                "access_control": policy}
    _write_public(bundle.manifest, json.dumps(manifest, indent=2) + "\n")
    return bundle


def _endpoint_host(host: str) -> str:
    try:
        return f"[{host}]" if ip_address(host).version == 6 else host
    except ValueError:
        return host


def _key_matches(cert, key_pem: bytes) -> bool:
    from cryptography.hazmat.primitives import serialization

    key = serialization.load_pem_private_key(key_pem, password=None)
    pub = serialization.PublicFormat.SubjectPublicKeyInfo
    enc = serialization.Encoding.DER
    return key.public_key().public_bytes(enc, pub) == cert.public_key().public_bytes(enc, pub)


def load_bundle(directory: Path, *, roles: Iterable[str] | None = None) -> SecureBundle:
    """Open a bundle, checking everything first and reporting every problem at once.

    Checks: the manifest, every file of every role (or only of ``roles``, for a
    machine that got a partial copy), key files readable by their owner only,
    the directory not writable by others, each certificate issued by the
    bundle's CA for its role and not expired, each key matching its
    certificate.  Rewrites stale ``.json5`` configs if the bundle was moved.
    """
    from cryptography import x509
    from cryptography.exceptions import InvalidSignature

    directory = Path(directory).resolve()
    head = f"security bundle {directory} is not usable"
    if not directory.is_dir():
        raise SecurityError(f"{directory} is not a directory (make one with create_bundle)", header=head)
    try:
        manifest = json.loads((directory / "manifest.json").read_text(encoding="utf-8"))
    except FileNotFoundError:
        raise SecurityError([f"{directory / 'manifest.json'} is missing"], header=head) from None
    except (OSError, ValueError) as exc:
        raise SecurityError([f"{directory / 'manifest.json'} is not readable JSON ({exc})"],
                            header=head) from None
    problems: list[str] = []
    if not isinstance(manifest, dict) or manifest.get("format") != MANIFEST_VERSION:
        found = manifest.get("format") if isinstance(manifest, dict) else manifest
        raise SecurityError([f"manifest.json: expected format {MANIFEST_VERSION}, found {found!r}"],
                            header=head)
    run_id = manifest.get("run_id")
    all_roles = manifest.get("roles")
    if not isinstance(run_id, str):
        problems.append(f"manifest.json: run_id must be a string, found {run_id!r}")
    if not (isinstance(all_roles, list) and all(isinstance(r, str) for r in all_roles) and all_roles):
        problems.append(f"manifest.json: roles must be a non-empty list of names, found {all_roles!r}")
        all_roles = []
    endpoints = manifest.get("router_endpoints")
    if not (isinstance(endpoints, list) and endpoints):
        problems.append(f"manifest.json: router_endpoints must be a non-empty list, found {endpoints!r}")
        endpoints = []
    wanted = list(all_roles) if roles is None else list(roles)
    unknown = [r for r in wanted if r not in all_roles]
    if unknown:
        problems.append(f"roles {unknown} are not in the bundle (roles: {', '.join(all_roles)})")
    if ROUTER in wanted and not isinstance(manifest.get("access_control"), dict):
        problems.append("manifest.json: the router needs the access_control policy, found none")

    mode = directory.stat().st_mode
    if mode & (stat.S_IWGRP | stat.S_IWOTH):
        problems.append(f"{directory} is writable by group or others (mode {stat.S_IMODE(mode):o}): "
                        "anyone could swap the CA; chmod 700 it")
    ca_cert = None
    try:
        ca_cert = x509.load_pem_x509_certificate((directory / "ca.pem").read_bytes())
    except FileNotFoundError:
        problems.append(f"{directory / 'ca.pem'} is missing")
    except ValueError:
        problems.append(f"{directory / 'ca.pem'} is not a PEM certificate")
    now = _dt.datetime.now(_dt.UTC)
    for role in (r for r in wanted if r in all_roles):
        cert_path, key_path, conf_path = (directory / f"{role}{s}" for s in (".pem", ".key", ".json5"))
        for p in (cert_path, key_path, conf_path):
            if not p.is_file():
                problems.append(f"{role}: {p} is missing")
        cert = None
        if cert_path.is_file():
            try:
                cert = x509.load_pem_x509_certificate(cert_path.read_bytes())
            except ValueError:
                problems.append(f"{role}: {cert_path} is not a PEM certificate")
        if cert is not None:
            cns = [a.value for a in cert.subject.get_attributes_for_oid(x509.oid.NameOID.COMMON_NAME)]
            if cns != [role]:
                problems.append(f"{role}: {cert_path} has common name {cns}, expected [{role!r}]")
            if isinstance(run_id, str) and (found := run_id_of_certificate(cert)) != run_id:
                problems.append(f"{role}: {cert_path} was issued for run {found!r}, the manifest says {run_id!r}")
            if cert.not_valid_after_utc < now:
                problems.append(f"{role}: {cert_path} expired on {cert.not_valid_after_utc:%Y-%m-%d}")
            if ca_cert is not None:
                try:
                    cert.verify_directly_issued_by(ca_cert)
                except (ValueError, TypeError, InvalidSignature) as exc:
                    problems.append(f"{role}: {cert_path} was not issued by this bundle's CA "
                                    f"({type(exc).__name__})")
        if key_path.is_file():
            kmode = stat.S_IMODE(key_path.stat().st_mode)
            if kmode & 0o077:
                problems.append(f"{role}: {key_path} has mode {kmode:o}, expected 600 "
                                "(readable by its owner only)")
            if cert is not None:
                try:
                    if not _key_matches(cert, key_path.read_bytes()):
                        problems.append(f"{role}: {key_path} does not match {cert_path}")
                except (ValueError, TypeError):
                    problems.append(f"{role}: {key_path} is not an unencrypted PEM private key")
                except OSError as exc:
                    problems.append(f"{role}: cannot read {key_path} ({exc.strerror})")
    raise_if(problems, SecurityError, header=head)

    bundle = SecureBundle(directory, run_id, tuple(all_roles), tuple(endpoints),
                          manifest.get("access_control"))
    if manifest.get("directory") != str(directory):
        _relocate(bundle, manifest, [r for r in wanted if bundle.config_file(r).is_file()])
    return bundle


def _relocate(bundle: SecureBundle, manifest: dict, roles: Sequence[str]) -> None:
    """The bundle was moved: point its configs at where it is now (best effort)."""
    try:
        for role in roles:
            _write_public(bundle.config_file(role), bundle.config_json5(role))
        _write_public(bundle.manifest, json.dumps(manifest | {"directory": str(bundle.directory)},
                                                  indent=2) + "\n")
    except OSError:
        pass  # read-only copy: config_entries still carry the right paths


def secure_init(scenario: str | Path, directory: Path, *, run_id: str,
                hosts: Sequence[str] = ("127.0.0.1", "localhost"),
                router_endpoints: Sequence[str] | None = None, days: int = 30,
                force: bool = False) -> SecureBundle:
    """A bundle for a scenario: one agent role per agent, in-neighbours from the union graph."""
    from agent_runtime.core.scenario import load_scenario

    spec = load_scenario(scenario)
    union = spec.schedule.union()
    in_neighbours = {i: [j for j, _ in union.in_neighbours(i)] for i in spec.ids}
    return create_bundle(directory, run_id, in_neighbours, hosts=hosts,
                         router_endpoints=router_endpoints, days=days, force=force)
