"""Mutual TLS for every process of a run, and each node's default-deny Zenoh policy, as a bundle of files.

Who may say what is one table (``policy.PERMISSIONS``); every node enforces
its part of it with its own ``access_control`` section (``policy.py``): each
router for the roles of its site, each client for what its router may tell
it, each agent's direct session for its neighbours.  Every process
authenticates with a certificate from the run's own CA whose common name is
its role (``router`` or ``router-<site>``, ``monitor``, ``launcher``,
``agent-<i>``); the policies name their subjects by ``cert_common_names``.
See ``docs/security-policy-notes.md`` for what was measured.

Two ways for the stage values to travel (``SecureBundle.config_entries``):

* *routed* (every process a client of its site's router): the router's policy
  lets agent j's ``z/j`` through to j's out-neighbours only;
* *direct* (``direct=True``): each agent also opens a peer session that
  listens on its own endpoint and links to its neighbours only (the larger id
  dials), gossip off, and accepts ``z/j`` only from the certificate of agent
  j, for its in-neighbours j.  Tokens, telemetry and events still go through
  the router.

A router's own session (the launcher's, in the default topology) is not
subject to that router's ingress rules: it is trusted (it made the bundle).
Every session also sees its own puts and tokens locally; the policies
protect the others from it.

A bundle is a directory, mode 0700::

    ca.pem                       the run's CA certificate (its private key is never written:
                                 no one can mint a new identity for the run afterwards)
    <role>.pem, <role>.key       each role's certificate and private key (0600)
    <role>.json5                 a complete zenoh config for that role (``--zenoh-config``)
    agent-<i>.direct.json5       agent i's direct session (when the bundle has direct endpoints)
    manifest.json                run id, roles, the layout (sites, endpoints), the routers'
                                 policies, the directory it was made in

Moving a bundle.  The ``.json5`` files name the key files by absolute path
(zenoh resolves relative paths against the working directory, not the config
file).  Two things keep them right after a move: ``SecureBundle.config_entries``
always rebuilds the paths from where the bundle is now, and ``load_bundle``
rewrites the ``.json5`` files it finds when the manifest says the bundle was
made elsewhere (if the directory is read-only it leaves them; the entries are
still right).  To run a role on another machine copy only what that role needs
(``SecureBundle.files_for(role)``, keeping the key 0600) and open it there with
``load_bundle(dir, roles=[role])``.  The routers' host names or addresses go
in their certificates' subject alternative names (checked by every client),
and so do the agents' (checked by the neighbours that dial them).
"""
from __future__ import annotations

import datetime as _dt
import json
import os
import stat
from collections.abc import Iterable, Mapping, Sequence
from dataclasses import dataclass, field, replace
from ipaddress import ip_address
from pathlib import Path

from agent_runtime.contract.keys import MAX_RUN_ID, check_run_id
from agent_runtime.core.errors import raise_if
from agent_runtime.system.files import write_atomic
from agent_runtime.transport.certificates import CertificateFields, PairProblem, check_pair, read_certificate
from agent_runtime.transport.layout import (DEFAULT_DIRECT_PORT, DEFAULT_PORT, DIAL_RETRY, Layout, Site, dial,
                                            make_layout)
from agent_runtime.transport.policy import (AGENT, LAUNCHER, MONITOR, ROUTER, SecurityError, agent_role, check_graph,
                                            client_policy, direct_policy, is_router, router_policy)

__all__ = ["AGENT", "DEFAULT_PORT", "LAUNCHER", "MONITOR", "ROUTER", "SecureBundle", "SecurityError", "agent_role",
           "create_bundle", "load_bundle", "roles_for", "secure_init"]

MANIFEST_VERSION = 2
DIRECT_SUFFIX = ".direct.json5"


def roles_for(agents: Iterable[int], routers: Sequence[str] = (ROUTER,)) -> tuple[str, ...]:
    return (*routers, MONITOR, LAUNCHER, *(agent_role(i) for i in sorted(agents)))


def _agent_of(role: str) -> int | None:
    head, _, tail = role.partition("-")
    return int(tail) if head == AGENT and tail.isdigit() else None


# --------------------------------------------------------------------------- the bundle

_TLS = "transport/link/tls"


@dataclass(frozen=True)
class SecureBundle:
    """A directory holding the run's CA certificate and one certificate, key and config per role."""

    directory: Path
    run_id: str
    roles: tuple[str, ...]
    layout: Layout
    in_neighbours: Mapping[int, tuple[int, ...]] = field(repr=False, compare=False)
    policies: Mapping[str, dict] = field(default_factory=dict, repr=False, compare=False)  # router role -> policy

    @property
    def router_endpoints(self) -> tuple[str, ...]:
        """The first (or only) router's endpoints."""
        return self.layout.endpoints(self.layout.sites[0])

    @property
    def policy(self) -> dict | None:
        """The policy of the run's one router (None with one router per site: see ``policies``)."""
        return self.policies.get(ROUTER)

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

    def direct_config_file(self, role: str) -> Path:
        return self.directory / f"{self._known(role)}{DIRECT_SUFFIX}"

    def has_direct(self, role: str) -> bool:
        return _agent_of(role) in self.layout.direct

    @property
    def manifest(self) -> Path:
        return self.directory / "manifest.json"

    def files_for(self, role: str) -> tuple[Path, ...]:
        """What a machine that runs only ``role`` needs (copy these, keep the key 0600)."""
        direct = (self.direct_config_file(role),) if self.has_direct(role) else ()
        return (self.ca, self.cert(role), self.key(role), self.config_file(role), *direct, self.manifest)

    def router_of(self, role: str) -> str:
        """The router a role is a client of (its site's)."""
        return self.layout.router(self.layout.site_of(self._known(role)))

    def direct_endpoint(self, i: int) -> str:
        try:
            return self.layout.direct[i]
        except KeyError:
            raise SecurityError(f"the bundle at {self.directory} has no direct endpoint for agent {i}: make it "
                                "with direct endpoints (`consensus secure init --direct-port`)") from None

    def config_entries(self, role: str, *, listen: Sequence[str] = (), connect: Sequence[str] = (),
                       direct: bool = False) -> tuple[tuple[str, str], ...]:
        """(zenoh config key, JSON5 value) pairs for ``zenoh.Config.insert_json5``.

        The mode is pinned (router for a router, client for everyone else, peer
        for an agent's direct session), multicast scouting is off, only TLS
        links are allowed, the role's own policy is set, and the paths are
        those of the bundle where it is now.  ``listen``/``connect`` replace the
        bundle's endpoints when given.  Apply these entries **after** any other
        config option (they must win).
        """
        self._known(role)
        lay = self.layout
        tls = {"root_ca_certificate": str(self.ca), "enable_mtls": True, "close_link_on_expiration": True,
               "connect_certificate": str(self.cert(role)), "connect_private_key": str(self.key(role)),
               "verify_name_on_connect": True}
        entries: list[tuple[str, object]] = [("scouting/multicast/enabled", False),
                                             ("transport/link/protocols", ["tls"])]
        if is_router(role):
            site = lay.site_of(role)
            tls |= {"listen_certificate": str(self.cert(role)), "listen_private_key": str(self.key(role))}
            others = [e for s in lay.sites[:lay.sites.index(site)] for e in lay.endpoints(s)]
            entries += [("mode", "router"), ("listen/endpoints", list(tuple(listen) or lay.endpoints(site))),
                        ("connect/endpoints", list(tuple(connect) or others)), ("connect/retry", DIAL_RETRY),
                        ("access_control", self._router_policy(role))]
        elif direct:
            i = _agent_of(role)
            if i is None:
                raise SecurityError(f"role {role!r} has no direct session: only agents link directly")
            tls |= {"listen_certificate": str(self.cert(role)), "listen_private_key": str(self.key(role))}
            dials = [self.direct_endpoint(j) for j in dial(self.in_neighbours, i)]
            entries += [("mode", "peer"), ("scouting/gossip/enabled", False), ("scouting/delay", 0),
                        ("listen/endpoints", list(tuple(listen) or (self.direct_endpoint(i),))),
                        ("connect/endpoints", list(tuple(connect) or dials)), ("connect/retry", DIAL_RETRY),
                        ("transport/unicast/max_links", 1),
                        ("access_control", direct_policy(self.run_id, self.in_neighbours, i))]
        else:
            router = self.router_of(role)
            entries += [("mode", "client"),
                        ("connect/endpoints", list(tuple(connect) or lay.endpoints(lay.site_of(role)))),
                        ("listen/endpoints", list(listen)),
                        ("access_control", client_policy(self.run_id, self.in_neighbours, role, router))]
        entries += [(f"{_TLS}/{k}", v) for k, v in tls.items()]
        return tuple((k, json.dumps(v)) for k, v in entries)

    def _router_policy(self, role: str) -> dict:
        try:
            return self.policies[role]
        except KeyError:
            raise SecurityError(f"bundle {self.directory}: manifest.json holds no policy for {role}") from None

    def config_json5(self, role: str, *, direct: bool = False) -> str:
        """The ``<role>.json5`` (or ``<role>.direct.json5``) text: a whole zenoh config for that role."""
        tree: dict = {}
        for key, value in self.config_entries(role, direct=direct):
            node = tree
            *parents, leaf = key.split("/")
            for p in parents:
                node = node.setdefault(p, {})
            node[leaf] = json.loads(value)
        what = "the direct session of " if direct else ""
        head = (f"// zenoh config for {what}role {role!r} of run {self.run_id!r}; "
                "made by agent_runtime.transport.security (paths are absolute)\n")
        return head + json.dumps(tree, indent=2) + "\n"

    def write_configs(self, roles: Iterable[str]) -> None:
        for role in roles:
            _write_public(self.config_file(role), self.config_json5(role))
            if self.has_direct(role):
                _write_public(self.direct_config_file(role), self.config_json5(role, direct=True))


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


def run_id_of_certificate(fields: CertificateFields) -> str | None:
    """The run id a certificate of a bundle was issued for (its OU), or None."""
    ous = fields.organizational_units
    return ous[0] if len(ous) == 1 else None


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
              .add_extension(_san(hosts or [subject_cn]), critical=False))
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
                  router_endpoints: Sequence[str] | None = None, days: int = 30, force: bool = False,
                  sites: Sequence[Site] = (), monitor_site: str | None = None,
                  direct: Mapping[int, str] | None = None,
                  direct_port: int | None = DEFAULT_DIRECT_PORT) -> SecureBundle:
    """A fresh CA and one certificate per role (CN = role), one config per role, each node's policy.

    One router (``sites`` empty): it listens on ``router_endpoints`` (default
    ``tls/<hosts[0]>:7447``), its certificate names ``hosts``.  One router per
    site (``sites``, see ``layout.py``): router ``router-<site>`` on each site's
    hosts, the monitor and launcher on ``monitor_site`` (default: the first).
    Agents' direct sessions listen on ``direct`` (agent -> endpoint) or on
    ``direct_port + k`` of their site's first host (None: no direct sessions).
    Agent certificates name their site's hosts too (their neighbours check it).
    Refuses a non-empty ``directory`` unless ``force`` (which replaces the bundle files in it).
    """
    from cryptography.hazmat.primitives.asymmetric import ec

    directory = Path(directory).resolve()
    problems = []
    try:
        check_run_id(run_id)
    except ValueError as exc:
        problems.append(str(exc))
    if hosts or not sites:
        try:
            hosts = check_hosts(hosts)
        except SecurityError as exc:
            problems.append(str(exc))
            hosts = ()
    checked = []
    for s in sites:
        try:
            checked.append(replace(s, hosts=check_hosts(s.hosts)))
        except SecurityError as exc:
            problems.append(f"site {s.name!r}: {exc}")
    sites = tuple(checked)
    if days < 1:
        problems.append(f"days must be at least 1, got {days}")
    if directory.exists() and not directory.is_dir():
        problems.append(f"{directory} exists and is not a directory")
    elif directory.is_dir() and any(directory.iterdir()) and not force:
        problems.append(f"{directory} is not empty: refusing to overwrite a bundle "
                        "(pass force=True to replace it)")
    graph: dict[int, tuple[int, ...]] = {}
    layout = None
    try:
        graph = check_graph(in_neighbours)
        layout = make_layout(sorted(graph), sites=sites, hosts=hosts or ("",), router_endpoints=router_endpoints,
                             monitor_site=monitor_site, direct=direct, direct_port=direct_port)
    except SecurityError as exc:
        problems.extend(exc.problems)
    policies = {}
    if not problems:
        assert layout is not None
        for s in layout.sites:
            policies[layout.router(s)] = router_policy(
                run_id, graph, roles=None if layout.single else layout.roles_of(s),
                routers=[layout.router(o) for o in layout.sites if o is not s])
    raise_if(problems, SecurityError, header=f"cannot create a security bundle in {directory}")
    assert layout is not None

    directory.mkdir(parents=True, exist_ok=True)
    os.chmod(directory, 0o700)
    roles = roles_for(graph, layout.routers())
    bundle = SecureBundle(directory, run_id, roles, layout, graph, policies)
    if force:
        for p in [bundle.ca, bundle.manifest] + [p for r in roles for p in (
                bundle.cert(r), bundle.key(r), bundle.config_file(r), bundle.direct_config_file(r))]:
            p.unlink(missing_ok=True)

    ca_key = ec.generate_private_key(ec.SECP256R1())
    ca_cert = _issue(CA_COMMON_NAME, ca_key, None, None, days=days, ca=True, run_id=run_id)
    _write_public(bundle.ca, _pem_cert(ca_cert).decode())
    for role in roles:
        key = ec.generate_private_key(ec.SECP256R1())
        listens = is_router(role) or _agent_of(role) is not None
        names = layout.site_of(role).hosts
        cert = _issue(role, key, ca_cert, ca_key, days=days, server=listens, run_id=run_id,
                      hosts=names if is_router(role) else (role, *names) if listens else ())
        _write_private(bundle.key(role), _pem_key(key))
        _write_public(bundle.cert(role), _pem_cert(cert).decode())
    del ca_key  # never written: the bundle cannot mint new identities
    bundle.write_configs(roles)
    first = layout.sites[0]
    manifest = {"format": MANIFEST_VERSION, "kind": "consensus-runtime security bundle",
                "run_id": run_id, "roles": list(roles), "router_endpoints": list(layout.endpoints(first)),
                "hosts": list(first.hosts), "directory": str(directory),
                "created": _dt.datetime.now(_dt.UTC).isoformat(timespec="seconds"),
                "days": days, "in_neighbours": {str(i): list(v) for i, v in graph.items()},
                "layout": layout.to_json(), "access_control": policies}
    _write_public(bundle.manifest, json.dumps(manifest, indent=2) + "\n")
    return bundle


def _pair_problems(role: str, cert_path: Path, key_path: Path, ca_path: Path, *, expired: bool) -> list[str]:
    """What the handshake of a role's certificate and key against the bundle's CA finds, in the bundle's words.

    ``expired``: the certificate's or the CA's expiry is said already, with its date (OpenSSL's
    refusal for it is then not said again)."""
    try:
        found = check_pair(cert_path, key_path, ca_path)
    except OSError as exc:
        return [f"{role}: cannot read {key_path} ({exc.strerror})"]
    if found is None:
        return []
    kind, detail = found
    if kind is PairProblem.KEY_MISMATCH:
        return [f"{role}: {key_path} does not match {cert_path} (who issued the certificate is checked only "
                "with its own key)"]
    if kind is PairProblem.KEY_UNREADABLE:
        return [f"{role}: {key_path} is not an unencrypted PEM private key ({detail})"]
    if kind is PairProblem.CA_UNREADABLE:
        return [f"{ca_path} is not a usable CA certificate ({detail})"]
    if kind is PairProblem.EXPIRED and expired:
        return []  # said already, with its date
    return [f"{role}: {cert_path} was not issued by this bundle's CA, or may not authenticate ({detail})"]


def load_bundle(directory: Path, *, roles: Iterable[str] | None = None) -> SecureBundle:
    """Open a bundle, checking everything first and reporting every problem at once.

    Checks: the manifest, every file of every role (or only of ``roles``: a
    process checks its own, a machine may hold a partial copy), key files
    readable by their owner only, the directory not writable by others, each
    certificate issued for its role and run, and a TLS handshake of each role's
    certificate and key against the bundle's CA (``certificates.check_pair``:
    the key is the certificate's, the CA signed it, it is valid now, it may
    authenticate a client).  Rewrites stale ``.json5`` configs if the bundle was moved.
    """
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
        raise SecurityError([f"manifest.json: expected format {MANIFEST_VERSION}, found {found!r} (a bundle of "
                             "another version of this runtime: make a new one with `consensus secure init`)"],
                            header=head)
    run_id = manifest.get("run_id")
    all_roles = manifest.get("roles")
    if not isinstance(run_id, str):
        problems.append(f"manifest.json: run_id must be a string, found {run_id!r}")
    if not (isinstance(all_roles, list) and all(isinstance(r, str) for r in all_roles) and all_roles):
        problems.append(f"manifest.json: roles must be a non-empty list of names, found {all_roles!r}")
        all_roles = []
    layout = graph = None
    try:
        layout = Layout.from_json(manifest["layout"])
        graph = {int(i): tuple(int(j) for j in v) for i, v in manifest["in_neighbours"].items()}
    except (KeyError, TypeError, ValueError, AttributeError) as exc:
        problems.append(f"manifest.json: layout or in_neighbours malformed ({type(exc).__name__}: {exc})")
    policies = manifest.get("access_control")
    if not isinstance(policies, dict):
        policies = {}
    wanted = list(all_roles) if roles is None else list(roles)
    unknown = [r for r in wanted if r not in all_roles]
    if unknown:
        problems.append(f"roles {unknown} are not in the bundle (roles: {', '.join(all_roles)})")
    for r in wanted:
        if is_router(r) and r in all_roles and not isinstance(policies.get(r), dict):
            problems.append(f"manifest.json: {r} needs its access_control policy, found none")

    mode = directory.stat().st_mode
    if mode & (stat.S_IWGRP | stat.S_IWOTH):
        problems.append(f"{directory} is writable by group or others (mode {stat.S_IMODE(mode):o}): "
                        "anyone could swap the CA; chmod 700 it")
    ca_path = directory / "ca.pem"
    ca_ok = ca_expired = False
    now = _dt.datetime.now(_dt.UTC)
    try:
        ca_until = read_certificate(ca_path).not_after
        ca_ok, ca_expired = True, ca_until < now
    except FileNotFoundError:
        problems.append(f"{ca_path} is missing")
    except (OSError, ValueError):
        problems.append(f"{ca_path} is not a PEM certificate")
    if ca_expired:
        problems.append(f"{ca_path} (the bundle's CA) expired on {ca_until:%Y-%m-%d}: "
                        "no certificate it issued is trusted any more; make a new bundle (consensus secure init)")
    direct_agents = set(layout.direct) if layout is not None else set()
    for role in (r for r in wanted if r in all_roles):
        cert_path, key_path, conf_path = (directory / f"{role}{s}" for s in (".pem", ".key", ".json5"))
        files = [cert_path, key_path, conf_path]
        if _agent_of(role) in direct_agents:
            files.append(directory / f"{role}{DIRECT_SUFFIX}")
        for p in files:
            if not p.is_file():
                problems.append(f"{role}: {p} is missing")
        cert = None
        if cert_path.is_file():
            try:
                cert = read_certificate(cert_path)
            except (OSError, ValueError):
                problems.append(f"{role}: {cert_path} is not a PEM certificate")
        if cert is not None:
            if list(cert.common_names) != [role]:
                problems.append(f"{role}: {cert_path} has common name {list(cert.common_names)}, expected [{role!r}]")
            if isinstance(run_id, str) and (found := run_id_of_certificate(cert)) != run_id:
                problems.append(f"{role}: {cert_path} was issued for run {found!r}, the manifest says {run_id!r}")
            if cert.not_after < now:
                problems.append(f"{role}: {cert_path} expired on {cert.not_after:%Y-%m-%d}")
        if key_path.is_file():
            kmode = stat.S_IMODE(key_path.stat().st_mode)
            if kmode & 0o077:
                problems.append(f"{role}: {key_path} has mode {kmode:o}, expected 600 "
                                "(readable by its owner only)")
            if cert is not None and ca_ok:
                problems += _pair_problems(role, cert_path, key_path, ca_path,
                                           expired=ca_expired or cert.not_after < now)
    raise_if(problems, SecurityError, header=head)
    assert layout is not None and graph is not None

    bundle = SecureBundle(directory, run_id, tuple(all_roles), layout, graph, policies)
    if manifest.get("directory") != str(directory):
        _relocate(bundle, manifest, [r for r in wanted if bundle.config_file(r).is_file()])
    return bundle


def _relocate(bundle: SecureBundle, manifest: dict, roles: Sequence[str]) -> None:
    """The bundle was moved: point its configs at where it is now (best effort)."""
    try:
        bundle.write_configs(roles)
        _write_public(bundle.manifest, json.dumps(manifest | {"directory": str(bundle.directory)},
                                                  indent=2) + "\n")
    except OSError:
        pass  # read-only copy: config_entries still carry the right paths


def secure_init(scenario: str | Path, directory: Path, *, run_id: str,
                hosts: Sequence[str] = ("127.0.0.1", "localhost"),
                router_endpoints: Sequence[str] | None = None, days: int = 30, force: bool = False,
                sites: Sequence[Site] = (), monitor_site: str | None = None,
                direct_port: int | None = DEFAULT_DIRECT_PORT) -> SecureBundle:
    """A bundle for a scenario: one agent role per agent, in-neighbours from the union graph."""
    from agent_runtime.core.scenario import load_scenario

    spec = load_scenario(scenario)
    union = spec.schedule.union()
    in_neighbours = {i: [j for j, _ in union.in_neighbours(i)] for i in spec.ids}
    return create_bundle(directory, run_id, in_neighbours, hosts=hosts, router_endpoints=router_endpoints,
                         days=days, force=force, sites=sites, monitor_site=monitor_site, direct_port=direct_port)
