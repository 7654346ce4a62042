"""Mutual TLS and the default-deny access-control policy, proved with real Zenoh sessions on loopback.

One router (mTLS + the run's ACL) per module; every test opens its own client
sessions with certificates from the bundle.  Nothing here waits for a time:

* routes are in place once a probe put again and again has arrived (or a
  publisher's ``matching_status`` says a subscriber matches it);
* "nothing arrives": the forbidden message is followed, from the same session
  and of the same kind, by an allowed control message that the observer's
  session receives too, put until it arrives.  Zenoh keeps the order of one
  link's messages of one priority (a put after a put, a declaration after a
  declaration; declarations travel at a higher priority than puts), and the
  observers' callbacks run on their session's network thread in that order
  (``subscribe``): had the router let the forbidden message through, it would
  have arrived before the control.  So a broken network cannot make a
  "denied" test pass, and no test waits "long enough".

The monitor and the launcher may put nothing at all: their forbidden puts
are the one case without a control of their kind (``READ_ONLY_SILENCE``).
"""
from __future__ import annotations

import dataclasses
import datetime as dt
import json
import os
import stat
import subprocess
import sys
import threading
from collections.abc import Callable, Iterable
from pathlib import Path

import pytest

zenoh = pytest.importorskip("zenoh")

from agent_runtime.core.errors import ConsensusError
from agent_runtime.transport import policy as pol_mod
from agent_runtime.transport import security as sec
from agent_runtime.transport.certificates import read_certificate
from agent_runtime.transport.policy import access_control_policy, client_policy, direct_policy
from agent_runtime.transport.security import (LAUNCHER, MONITOR, ROUTER, SecurityError, agent_role, create_bundle,
                                              load_bundle, secure_init)
from tests.procs import free_port, poll_until, wait_for, wait_matching

# The paper's path graph G1: agent i hears these agents.
IN = {1: [2], 2: [1, 3], 3: [2, 4], 4: [3]}
RUN = "sec-test"
P = f"consensus/{RUN}"
ARRIVE = 10.0     # an upper bound for something that must arrive
#: How long the forbidden puts of the monitor and the launcher are watched for.  Those roles may put nothing,
#: and every message they may send (a declaration) travels at a higher priority than a put, so no message of
#: theirs can follow a forbidden put in order: for them alone "nothing arrived" is "nothing within this long".
READ_ONLY_SILENCE = 1.0
#: The same for a forger whose forbidden puts have no later message of its own to be ordered against: its
#: puts are repeated throughout this long, and nothing of them may arrive.
SILENCE = 1.0


def config(entries) -> zenoh.Config:
    c = zenoh.Config()
    for key, value in entries:
        c.insert_json5(key, value)
    return c


def without_own_policy(entries):
    """A role's entries minus its own access_control: what the router alone enforces (an attacker drops it)."""
    return [(k, v) for k, v in entries if k != "access_control"]


def arrives(pred) -> bool:
    """Whether ``pred()`` becomes true within ARRIVE s (the tests assert it, with what was seen instead)."""
    return bool(poll_until(pred, ARRIVE, period=0.01))


class Inbox:
    """A thread-safe list of (key, payload, kind) a callback appends to."""

    def __init__(self) -> None:
        self.items: list[tuple[str, str, str]] = []
        self._lock = threading.Lock()

    def __call__(self, sample) -> None:
        with self._lock:
            self.items.append((str(sample.key_expr), sample.payload.to_string(),
                               str(sample.kind).rsplit(".", 1)[-1]))

    def keyset(self, kind: str | None = None) -> set[str]:
        with self._lock:
            return {k for k, _, kd in self.items if kind is None or kd == kind}

    def payloads(self) -> list[str]:
        with self._lock:
            return [p for _, p, _ in self.items]


def subscribe(session, key: str, box: Inbox, *, tokens: bool = False):
    """``box`` gets what arrives on ``key`` (liveliness tokens, with history, if ``tokens``).

    The callback runs on the session's own network thread (``indirect=False``),
    so the callbacks of all the subscriptions of one session run in the order
    its link delivered: what the "nothing arrives" proofs rely on.
    """
    handler = zenoh.handlers.Callback(box, indirect=False)
    if tokens:
        return session.liveliness().declare_subscriber(key, handler, history=True)
    return session.declare_subscriber(key, handler)


def until_arrives(put: Callable[[], object], boxes: Inbox | Iterable[Inbox], payload: str) -> None:
    """``put()`` again until ``payload`` is in every box (the first may go before the routes are in place)."""
    boxes = [boxes] if isinstance(boxes, Inbox) else list(boxes)
    wait_for(lambda: put() or all(payload in b.payloads() for b in boxes),
             lambda: f"{payload!r} in every box: {[b.items for b in boxes]}", ARRIVE)


@dataclasses.dataclass(frozen=True)
class Router:
    """The router's own (in-process) session, as the launcher runs it, and its endpoint."""

    s: zenoh.Session
    endpoint: str


@pytest.fixture(scope="module")
def bundle(tmp_path_factory) -> sec.SecureBundle:
    return create_bundle(tmp_path_factory.mktemp("bundle") / "b", RUN, IN)


@pytest.fixture(scope="module")
def router(bundle):
    ep = f"tls/127.0.0.1:{free_port()}"
    s = zenoh.open(config(bundle.config_entries(ROUTER, listen=[ep])))
    yield Router(s, ep)
    s.close()


@pytest.fixture
def open_role(bundle, router):
    """open_role(role) -> a client session of that role, closed after the test.

    ``own=False`` leaves out the role's own policy: what the router alone enforces (an attacker drops its own)."""
    opened = []

    def _open(role: str, own: bool = True):
        entries = bundle.config_entries(role, connect=[router.endpoint])
        s = zenoh.open(config(entries if own else without_own_policy(entries)))
        opened.append(s)
        return s

    yield _open
    for s in opened:
        if not s.is_closed():
            s.close()


@pytest.fixture
def open_bare(open_role):
    """open_bare(role) -> a client session of that role without its own policy: only the router's applies."""
    return lambda role: open_role(role, own=False)


# --------------------------------------------------------------------------- the policy (pure)


def _rules(policy: dict, role: str, flow: str, message: str) -> set[str]:
    keys: set[str] = set()
    for r in policy["rules"]:
        if r["id"] in next(p["rules"] for p in policy["policies"] if p["subjects"] == [role]) \
                and flow in r["flows"] and message in r["messages"]:
            keys |= set(r["key_exprs"])
    return keys


def test_policy_is_default_deny_with_allow_rules_only():
    pol = access_control_policy(RUN, IN)
    assert pol == access_control_policy(RUN, IN)  # pure
    assert pol["enabled"] is True and pol["default_permission"] == "deny"
    assert {r["permission"] for r in pol["rules"]} == {"allow"}
    assert {s["id"]: s["cert_common_names"] for s in pol["subjects"]} == {
        r: [r] for r in (MONITOR, LAUNCHER, *(agent_role(i) for i in IN))}
    # agent 1 writes only its own keys, hears only agent 2 (its in-neighbour)
    assert _rules(pol, "agent-1", "ingress", "put") == {f"{P}/z/1", f"{P}/telemetry/1", f"{P}/event/1"}
    assert _rules(pol, "agent-1", "egress", "put") == {f"{P}/z/2"}
    assert _rules(pol, "agent-1", "ingress", "declare_subscriber") == {f"{P}/z/2"}
    assert _rules(pol, "agent-1", "ingress", "liveliness_token") == {
        f"{P}/alive/1/*", f"{P}/ready/1", f"{P}/done/1"}
    # the router tells a writer about its readers' subscriptions, on the readers' key expressions
    assert _rules(pol, "agent-2", "egress", "declare_subscriber") == {
        f"{P}/z/2", f"{P}/telemetry/*", f"{P}/event/*"}
    assert _rules(pol, "agent-4", "egress", "put") == {f"{P}/z/3"}
    # the launcher is a read-only observer: it may not write nor declare anything
    assert _rules(pol, LAUNCHER, "ingress", "put") == set()
    assert _rules(pol, LAUNCHER, "ingress", "liveliness_token") == set()
    assert _rules(pol, MONITOR, "ingress", "put") == set()
    assert _rules(pol, MONITOR, "ingress", "liveliness_token") == {f"{P}/monitor/*"}
    for role in (MONITOR, LAUNCHER, "agent-3"):
        assert _rules(pol, role, "ingress", "declare_liveliness_subscriber") == {f"{P}/**"}
        assert _rules(pol, role, "ingress", "liveliness_query") == {f"{P}/**"}
    zenoh.Config().insert_json5("access_control", json.dumps(pol))  # zenoh accepts every name


def test_policy_lists_every_graph_problem():
    with pytest.raises(SecurityError) as e:
        access_control_policy(RUN, {1: [2, 7], 2: [9]})
    assert "agent 1" in str(e.value) and "[7]" in str(e.value) and "agent 2" in str(e.value)
    assert isinstance(e.value, ConsensusError) and len(e.value.problems) == 2
    with pytest.raises(ValueError, match="run id"):
        access_control_policy("bad/run", IN)


def test_one_table_row_adds_a_key(monkeypatch):
    row = pol_mod.Grant("status/{i}", pol_mod.PUT, pol_mod.AGENT, readers=(MONITOR,), subscribe_on="status/*")
    monkeypatch.setattr(pol_mod, "PERMISSIONS", (*pol_mod.PERMISSIONS, row))
    pol = access_control_policy(RUN, IN)
    assert f"{P}/status/3" in _rules(pol, "agent-3", "ingress", "put")
    assert f"{P}/status/*" in _rules(pol, MONITOR, "ingress", "declare_subscriber")
    assert f"{P}/status/4" in _rules(pol, MONITOR, "egress", "put")
    assert f"{P}/status/*" in _rules(pol, "agent-3", "egress", "declare_subscriber")
    assert f"{P}/status/3" not in _rules(pol, "agent-2", "ingress", "put")


# --------------------------------------------------------------------------- bundle hygiene


def test_bundle_files_modes_and_certificates(bundle):
    from cryptography import x509

    assert stat.S_IMODE(bundle.directory.stat().st_mode) == 0o700
    assert bundle.roles == (ROUTER, MONITOR, LAUNCHER, "agent-1", "agent-2", "agent-3", "agent-4")
    ca = x509.load_pem_x509_certificate(bundle.ca.read_bytes())
    for role in bundle.roles:
        assert stat.S_IMODE(bundle.key(role).stat().st_mode) == 0o600, role
        cert = x509.load_pem_x509_certificate(bundle.cert(role).read_bytes())
        cert.verify_directly_issued_by(ca)
        assert cert.subject.get_attributes_for_oid(x509.oid.NameOID.COMMON_NAME)[0].value == role
    router = x509.load_pem_x509_certificate(bundle.cert(ROUTER).read_bytes())
    san = router.extensions.get_extension_for_class(x509.SubjectAlternativeName).value
    assert "localhost" in san.get_values_for_type(x509.DNSName)
    assert [str(a) for a in san.get_values_for_type(x509.IPAddress)] == ["127.0.0.1"]
    assert not (bundle.directory / "ca.key").exists()  # the CA key is never written
    manifest = json.loads(bundle.manifest.read_text())
    assert manifest["run_id"] == RUN and manifest["roles"] == list(bundle.roles)
    assert manifest["access_control"] == {ROUTER: access_control_policy(RUN, IN)}


def test_no_key_material_outside_the_key_files(bundle):
    bodies = [line for role in bundle.roles
              for line in bundle.key(role).read_text().splitlines() if "-----" not in line]
    assert bodies and all(len(b) > 20 for b in bodies)
    for path in bundle.directory.iterdir():
        if path.suffix == ".key":
            continue
        text = path.read_text()
        assert "PRIVATE KEY" not in text, path
        assert not any(b in text for b in bodies), path
    # an exception about a key names the file, never its content
    broken = bundle.directory.parent / "broken"
    broken.mkdir()
    for p in bundle.directory.iterdir():
        (broken / p.name).write_bytes(p.read_bytes())
        os.chmod(broken / p.name, stat.S_IMODE(p.stat().st_mode))
    os.chmod(broken, 0o700)
    os.chmod(broken / "agent-2.key", 0o644)
    with pytest.raises(SecurityError) as e:
        load_bundle(broken)
    assert "agent-2.key" in str(e.value) and "644" in str(e.value)
    assert not any(b in str(e.value) for b in bodies) and "PRIVATE" not in str(e.value)


def test_zenoh_debug_log_holds_no_key_material(bundle, tmp_path):
    """zenoh at debug level prints its whole config: with key *paths* there is nothing secret in it."""
    script = tmp_path / "open.py"
    script.write_text(
        "import sys, socket, zenoh\n"
        "from agent_runtime.transport.security import load_bundle\n"
        "zenoh.init_log_from_env_or('debug')\n"
        "b = load_bundle(sys.argv[1])\n"
        "s = socket.socket(); s.bind(('127.0.0.1', 0)); ep = f'tls/127.0.0.1:{s.getsockname()[1]}'; s.close()\n"
        "def conf(e):\n"
        "    c = zenoh.Config()\n"
        "    [c.insert_json5(k, v) for k, v in e]\n"
        "    return c\n"
        "r = zenoh.open(conf(b.config_entries('router', listen=[ep])))\n"
        "a = zenoh.open(conf(b.config_entries('agent-1', connect=[ep])))\n"
        "a.put('consensus/sec-test/z/1', 'x'); a.close(); r.close(); print('OPENED')\n")
    env = dict(os.environ, PYTHONPATH=str(Path(sec.__file__).resolve().parents[1]))
    env.pop("RUST_LOG", None)
    out = subprocess.run([sys.executable, str(script), str(bundle.directory)], capture_output=True,
                         text=True, timeout=60, env=env, check=False)
    log = out.stdout + out.stderr
    assert "OPENED" in out.stdout, log[-2000:]
    assert "DEBUG" in log and str(bundle.key("agent-1")) in log  # the log is verbose: it shows paths
    bodies = [line for role in bundle.roles
              for line in bundle.key(role).read_text().splitlines() if "-----" not in line]
    assert not any(b in log for b in bodies) and "PRIVATE KEY" not in log


def test_load_bundle_reports_every_missing_file_at_once(bundle, tmp_path):
    d = tmp_path / "partial"
    d.mkdir(mode=0o700)
    for p in bundle.directory.iterdir():
        (d / p.name).write_bytes(p.read_bytes())
        os.chmod(d / p.name, stat.S_IMODE(p.stat().st_mode))
    gone = [d / "agent-3.key", d / "monitor.pem", d / "agent-1.json5", d / "ca.pem"]
    for p in gone:
        p.unlink()
    with pytest.raises(SecurityError) as e:
        load_bundle(d)
    text = str(e.value)
    for p in gone:
        assert str(p) in text, p
    assert len(e.value.problems) >= len(gone)
    # a machine that runs only agent 2 needs only agent 2's files
    (d / "ca.pem").write_bytes(bundle.ca.read_bytes())
    b = load_bundle(d, roles=["agent-2"])
    assert b.run_id == RUN and b.files_for("agent-2")[2] == d / "agent-2.key"
    with pytest.raises(SecurityError, match="agent-3.key"):
        load_bundle(d, roles=["agent-3"])


def test_load_bundle_rejects_foreign_or_mismatched_certificates(bundle, tmp_path):
    other = create_bundle(tmp_path / "other", RUN, IN)
    d = tmp_path / "mixed"
    d.mkdir(mode=0o700)
    for p in bundle.directory.iterdir():
        (d / p.name).write_bytes(p.read_bytes())
        os.chmod(d / p.name, stat.S_IMODE(p.stat().st_mode))
    (d / "agent-1.pem").write_bytes(other.cert("agent-1").read_bytes())   # another CA's certificate and key
    (d / "agent-1.key").write_bytes(other.key("agent-1").read_bytes())
    (d / "agent-2.key").write_bytes(bundle.key("agent-3").read_bytes())   # agent 3's key for agent 2
    (d / "monitor.pem").write_bytes(bundle.cert("launcher").read_bytes())  # launcher's cert as monitor
    with pytest.raises(SecurityError) as e:
        load_bundle(d)
    text = str(e.value)
    assert "agent-1: " in text and "not issued by this bundle's CA" in text
    assert "(unable to get local issuer certificate)" in text  # OpenSSL's words: our CA is not its key id
    assert "agent-2.key does not match" in text
    assert "common name ['launcher'], expected ['monitor']" in text


def test_create_bundle_refuses_a_non_empty_directory(tmp_path):
    d = tmp_path / "b"
    d.mkdir()
    (d / "notes.txt").write_text("mine")
    with pytest.raises(SecurityError, match="not empty"):
        create_bundle(d, RUN, IN)
    assert sorted(p.name for p in d.iterdir()) == ["notes.txt"]
    first = create_bundle(d, RUN, IN, force=True)
    key1 = first.key("agent-1").read_bytes()
    with pytest.raises(SecurityError, match="not empty"):
        create_bundle(d, RUN, IN)
    assert first.key("agent-1").read_bytes() == key1
    second = create_bundle(d, RUN, IN, force=True)
    assert second.key("agent-1").read_bytes() != key1
    assert (d / "notes.txt").read_text() == "mine"
    with pytest.raises(SecurityError) as e:
        create_bundle(tmp_path / "c", "bad/run", IN, hosts=(), days=0)
    assert len(e.value.problems) == 3


def test_moved_bundle_configs_follow_it(bundle, tmp_path):
    d = tmp_path / "moved"
    d.mkdir(mode=0o700)
    for p in bundle.directory.iterdir():
        (d / p.name).write_bytes(p.read_bytes())
        os.chmod(d / p.name, stat.S_IMODE(p.stat().st_mode))
    assert str(bundle.directory) in (d / "agent-1.json5").read_text()
    b = load_bundle(d)
    text = (d / "agent-1.json5").read_text()
    assert str(bundle.directory) not in text and str(d / "agent-1.key") in text
    entries = dict(b.config_entries("agent-1"))
    assert json.loads(entries["transport/link/tls/connect_private_key"]) == str(d / "agent-1.key")
    assert json.loads(entries["mode"]) == "client"
    assert json.loads(entries["connect/endpoints"]) == ["tls/127.0.0.1:7447"]
    assert json.loads(dict(b.config_entries(ROUTER))["access_control"]) == bundle.policy


def test_secure_init_takes_in_neighbours_from_the_scenario(tmp_path):
    scen = Path(__file__).resolve().parents[1] / "scenarios" / "paper.toml"
    b = secure_init(scen, tmp_path / "b", run_id="paper")
    from agent_runtime.core.scenario import load_scenario

    union = load_scenario(scen).schedule.union()
    pol = json.loads(b.manifest.read_text())["access_control"][ROUTER]
    for i in (1, 2, 3, 4):
        heard = {f"consensus/paper/z/{j}" for j, _ in union.in_neighbours(i)}
        assert _rules(pol, agent_role(i), "egress", "put") == heard


# --------------------------------------------------------------------------- live: what is allowed


@pytest.mark.timeout(120)
def test_legit_traffic_flows(bundle, router, open_role):
    a = {i: open_role(agent_role(i)) for i in IN}
    mon, lau = open_role(MONITOR), open_role(LAUNCHER)
    # the router knows every client by its certificate's common name
    wait_for(lambda: {ln.auth_identifier for ln in router.s.info.links()}
             >= {MONITOR, LAUNCHER, *(agent_role(i) for i in IN)}, "every client known by its common name", ARRIVE)
    pubs = {i: a[i].declare_publisher(f"{P}/z/{i}") for i in IN}
    tels = {i: a[i].declare_publisher(f"{P}/telemetry/{i}") for i in IN}
    z_in = {i: Inbox() for i in IN}
    for i, ins in IN.items():
        for j in ins:
            subscribe(a[i], f"{P}/z/{j}", z_in[i])
    mon_t, mon_e, lau_t, lau_e, local_t = Inbox(), Inbox(), Inbox(), Inbox(), Inbox()
    subscribe(mon, f"{P}/telemetry/*", mon_t)
    subscribe(mon, f"{P}/event/*", mon_e)
    subscribe(lau, f"{P}/telemetry/*", lau_t)
    subscribe(lau, f"{P}/event/*", lau_e)

    def send() -> None:
        for i in IN:
            pubs[i].put(f"z{i}")
            tels[i].put(f"t{i}")
            a[i].put(f"{P}/event/{i}", f"e{i}")
        a[1].put(f"{P}/z/1", "z1-session-put")

    every_t = {f"{P}/telemetry/{i}" for i in IN}
    every_e = {f"{P}/event/{i}" for i in IN}
    wanted = [(z_in[i], {f"{P}/z/{j}" for j in ins}) for i, ins in IN.items()]
    wanted += [(mon_t, every_t), (lau_t, every_t), (local_t, every_t), (mon_e, every_e), (lau_e, every_e)]
    local = subscribe(router.s, f"{P}/telemetry/*", local_t)  # the launcher's in-process router session
    try:  # sent again until everything has arrived everywhere: the first may go out before the routes are in place
        wait_for(lambda: send() or (all(want <= box.keyset() for box, want in wanted)
                                    and "z1-session-put" in z_in[2].payloads()),
                 lambda: f"every message everywhere: {[box.items for box, _ in wanted]}", ARRIVE)
    finally:  # the router outlives this test: the next ones find no reader of telemetry there
        local.undeclare()
    for box, want in wanted:  # and nothing else
        assert box.keyset() == want, box.items


@pytest.mark.timeout(120)
def test_liveliness_tokens_with_history_and_get(bundle, router, open_role):
    a = {i: open_role(agent_role(i)) for i in IN}
    mon, lau = open_role(MONITOR), open_role(LAUNCHER)
    tokens = [a[i].liveliness().declare_token(f"{P}/alive/{i}/d1g") for i in IN]
    tokens += [a[i].liveliness().declare_token(f"{P}/ready/{i}") for i in IN]
    tokens.append(mon.liveliness().declare_token(f"{P}/monitor/d1g"))
    everyone = {f"{P}/alive/{i}/d1g" for i in IN} | {f"{P}/ready/{i}" for i in IN} | {f"{P}/monitor/d1g"}
    wait_for(lambda: {str(r.ok.key_expr) for r in router.s.liveliness().get(f"{P}/**", timeout=5)
                      if r.ok is not None} == everyone, "the router holding every token", ARRIVE)
    watchers = {**{agent_role(i): a[i] for i in IN}, MONITOR: mon, LAUNCHER: lau}
    seen = {}
    for role, s in watchers.items():  # declared after the router has the tokens: history must replay them
        seen[role] = Inbox()
        s.liveliness().declare_subscriber(f"{P}/**", seen[role], history=True)
    for role, s in watchers.items():
        wait_for(lambda role=role: seen[role].keyset("PUT") == everyone,
                 lambda role=role: f"{role}: {seen[role].items}", ARRIVE)
        # a get is answered from what the router holds for this client: the same set, once its view has caught up
        wait_for(lambda s=s: {str(r.ok.key_expr) for r in s.liveliness().get(f"{P}/**", timeout=5)
                              if r.ok is not None} == everyone, f"{role}: a liveliness get of every token", ARRIVE)
    a[3].liveliness().declare_token(f"{P}/done/3")  # a token declared while they watch
    for role in watchers:
        wait_for(lambda role=role: f"{P}/done/3" in seen[role].keyset("PUT"), role, ARRIVE)
    a[4].close()  # a process that goes away: its tokens are deleted for everyone
    for role in (MONITOR, LAUNCHER, "agent-1"):
        wait_for(lambda role=role: {f"{P}/alive/4/d1g", f"{P}/ready/4"} <= seen[role].keyset("DELETE"), role, ARRIVE)


@pytest.mark.timeout(60)
def test_session_local_wake_on_a_foreign_key_stays_local(router, open_role):
    """The agent wakes its own subscription by a SESSION_LOCAL put on z/<j>: not an ACL matter."""
    a2, a3, a4 = open_role("agent-2"), open_role("agent-3"), open_role("agent-4")
    own, after, other = Inbox(), Inbox(), Inbox()
    subscribe(a2, f"{P}/z/3", own)
    subscribe(a3, f"{P}/z/2", after)  # agent 3 hears agent 2
    subscribe(a4, f"{P}/z/3", other)
    a2.put(f"{P}/z/3", "wake", allowed_destination=zenoh.Locality.SESSION_LOCAL)
    wait_for(lambda: own.payloads() == ["wake"], lambda: f"the wake at home: {own.items}", ARRIVE)
    # had the wake left agent 2: a put of agent 2 after it (to agent 3), then one of agent 3 after that (to agent
    # 4) follow it on each link it could have taken; the control's arrival at agent 4 proves it did not come
    until_arrives(lambda: a2.put(f"{P}/z/2", "after"), after, "after")
    until_arrives(lambda: a3.put(f"{P}/z/3", "control"), other, "control")
    assert set(other.payloads()) == {"control"}, other.items


# --------------------------------------------------------------------------- live: what is denied


def _nothing_before(box: Inbox, control: Callable[[], object], forbidden: str) -> None:
    """``forbidden`` (put before) never arrives in ``box``: ``control()``, an allowed put of the same session that
    ``box``'s session receives too, is put until it arrives, and it would have come after the forbidden one."""
    until_arrives(control, box, "control")
    assert forbidden not in box.payloads(), box.items


@pytest.mark.timeout(60)
def test_agent_cannot_put_on_another_agents_key(router, open_bare):
    a1, a2, a3 = open_bare("agent-1"), open_bare("agent-2"), open_bare("agent-3")
    box = Inbox()
    subscribe(a2, f"{P}/z/1", box)
    subscribe(a2, f"{P}/z/3", box)  # agent 2 hears 1 and 3: the control comes on agent 3's own key
    until_arrives(lambda: a1.put(f"{P}/z/1", "probe"), box, "probe")  # the router routes z/1 to agent 2
    forged = a3.declare_publisher(f"{P}/z/1")
    a3.put(f"{P}/z/1", "forged")
    forged.put("forged")
    _nothing_before(box, lambda: a3.put(f"{P}/z/3", "control"), "forged")
    assert set(box.payloads()) == {"probe", "control"}, box.items


@pytest.mark.timeout(60)
def test_monitor_and_launcher_cannot_write(router, open_bare):
    a1, a2, mon, lau = open_bare("agent-1"), open_bare("agent-2"), open_bare(MONITOR), open_bare(LAUNCHER)
    z, tel = Inbox(), Inbox()
    subscribe(a2, f"{P}/z/1", z)
    subscribe(mon, f"{P}/telemetry/*", tel)
    until_arrives(lambda: a1.put(f"{P}/z/1", "probe"), z, "probe")  # the routes the forged puts would take
    until_arrives(lambda: a1.put(f"{P}/telemetry/1", "probe"), tel, "probe")
    mon.put(f"{P}/z/1", "forged")
    lau.put(f"{P}/z/1", "forged")
    lau.put(f"{P}/telemetry/1", "forged")
    lau.put(f"{P}/event/1", "forged")
    assert not poll_until(lambda: "forged" in z.payloads() + tel.payloads(), READ_ONLY_SILENCE), (z.items, tel.items)
    until_arrives(lambda: a1.put(f"{P}/z/1", "control"), z, "control")  # the network still carries what is allowed
    until_arrives(lambda: a1.put(f"{P}/telemetry/1", "control"), tel, "control")
    assert set(z.payloads()) == set(tel.payloads()) == {"probe", "control"}, (z.items, tel.items)


@pytest.mark.timeout(60)
def test_foreign_liveliness_tokens_are_not_seen(router, open_bare):
    a1, a2, a3 = open_bare("agent-1"), open_bare("agent-2"), open_bare("agent-3")
    mon, lau = open_bare(MONITOR), open_bare(LAUNCHER)
    live = Inbox()  # (a session always sees its own tokens: the watchers here forge nothing)
    subscribe(a2, f"{P}/**", live, tokens=True)  # with history: tokens that came before it count too
    a2.declare_subscriber(f"{P}/z/1", lambda sample: None)  # agent 2 hears agent 1 (see the late watcher below)
    # the launcher may declare no token: its control is a subscription, which agent 2 hears of through a publisher
    heard = a2.declare_publisher(f"{P}/telemetry/2")
    a1.declare_subscriber(f"{P}/z/2", lambda sample: None)  # agent 1 hears agent 2
    # the router answers agent 2's declarations in order: once it has told a later publisher of agent 1's
    # subscription, it has told `heard` of every reader it had
    wait_matching(a2.declare_publisher(f"{P}/z/2"), "agent 1's subscription, at agent 2")
    assert not heard.matching_status.matching, "nobody reads telemetry yet"
    forged = [f"{P}/alive/9/x", f"{P}/alive/1/x", f"{P}/ready/1", f"{P}/done/2", f"{P}/monitor/x"]
    toks = [a3.liveliness().declare_token(k) for k in forged]
    toks += [lau.liveliness().declare_token(f"{P}/alive/1/launcher"),
             mon.liveliness().declare_token(f"{P}/ready/2")]
    # the controls: an allowed declaration of each forger after its forgeries (declarations keep their order)
    lau.declare_subscriber(f"{P}/telemetry/*", lambda sample: None)
    wait_matching(heard, "the launcher's subscription, at agent 2")
    toks.append(mon.liveliness().declare_token(f"{P}/monitor/m0n"))  # the monitor's own kind of token
    toks.append(a3.liveliness().declare_token(f"{P}/alive/3/x"))  # agent 3's own token
    legit = {f"{P}/alive/3/x", f"{P}/monitor/m0n"}
    wait_for(lambda: legit <= live.keyset(), lambda: f"the controls at agent 2: {live.items}", ARRIVE)
    late = Inbox()  # a watcher that joins later gets the same history: no forged token in it
    subscribe(a1, f"{P}/**", late, tokens=True)
    # the router answers agent 1's declarations in order: once it has told agent 1's publisher (declared after the
    # watcher) of agent 2's subscription, the whole history is in
    wait_matching(a1.declare_publisher(f"{P}/z/1"), "agent 2's subscription, at agent 1")
    answers: list[set[str]] = []  # a get under load came back empty once (CI): asked again, every answer kept

    def asked() -> bool:
        answers.append({str(r.ok.key_expr) for r in a1.liveliness().get(f"{P}/**", timeout=5) if r.ok is not None})
        return legit <= answers[-1]
    wait_for(asked, lambda: f"the router's liveliness answers at agent 1: {answers}", 3 * ARRIVE)
    got = set().union(*answers)  # a forged token in any answer fails
    assert live.keyset() == late.keyset() == got == legit, (live.items, late.items, answers)


@pytest.mark.timeout(60)
def test_subscriptions_outside_the_policy_get_nothing(router, open_bare):
    a1, a2, a3 = open_bare("agent-1"), open_bare("agent-2"), open_bare("agent-3")
    mon = open_bare(MONITOR)
    spy_z3, spy_all, spy_mon, legit = Inbox(), Inbox(), Inbox(), Inbox()
    ctl1, ctl3, ctl_mon, hears1 = Inbox(), Inbox(), Inbox(), Inbox()
    subscribe(a1, f"{P}/z/3", spy_z3)  # 3 is not an in-neighbour of 1
    subscribe(a3, f"{P}/**", spy_all)  # a wildcard: not covered by 3's narrower rules
    subscribe(mon, f"{P}/z/*", spy_mon)
    # after each forbidden subscription an allowed one of the same session: once that one is served, the
    # router has taken the forbidden one before it
    subscribe(a1, f"{P}/z/2", ctl1)
    subscribe(a3, f"{P}/z/2", ctl3)
    subscribe(mon, f"{P}/telemetry/*", ctl_mon)
    subscribe(a2, f"{P}/z/3", legit)
    subscribe(a2, f"{P}/z/1", hears1)
    until_arrives(lambda: a2.put(f"{P}/z/2", "probe"), (ctl1, ctl3), "probe")
    until_arrives(lambda: a1.put(f"{P}/telemetry/1", "probe"), ctl_mon, "probe")
    # what the spies would get
    until_arrives(lambda: a3.put(f"{P}/z/3", "control"), legit, "control")
    a1.put(f"{P}/z/1", "z1")
    a1.put(f"{P}/telemetry/1", "t1")
    until_arrives(lambda: a1.put(f"{P}/z/1", "after"), hears1, "after")  # the router has taken z1 and t1
    # then a put to each spy's session: whatever the router had sent a spy arrived before it
    until_arrives(lambda: a2.put(f"{P}/z/2", "after"), (ctl1, ctl3), "after")
    until_arrives(lambda: a1.put(f"{P}/telemetry/1", "after"), ctl_mon, "after")
    assert spy_z3.items == [] and spy_mon.items == [], (spy_z3.items, spy_mon.items)
    # no more than its session gets anyway: its own puts, and agent 2's for its allowed subscription (a session
    # hands what arrives to each of its subscriptions that matches)
    assert spy_all.keyset() == {f"{P}/z/3", f"{P}/z/2"}, spy_all.items
    assert {p for k, p, _ in spy_all.items if k == f"{P}/z/3"} == {"control"}, spy_all.items


@pytest.mark.timeout(60)
def test_queries_and_queryables_are_denied(router, open_bare):
    a1, a2 = open_bare("agent-1"), open_bare("agent-2")
    answered = []
    a2.declare_queryable(f"{P}/z/2", lambda q: (answered.append(1), q.reply(f"{P}/z/2", "secret")))
    local = router.s.declare_queryable(f"{P}/state", lambda q: q.reply(f"{P}/state", "secret"))
    # the router has taken agent 2's queryable before agent 1 asks: a declaration of agent 2 after it reached agent 1
    a2.declare_subscriber(f"{P}/z/1", lambda sample: None)  # agent 2 hears agent 1
    wait_matching(a1.declare_publisher(f"{P}/z/1"), "agent 2's subscription, at agent 1")
    replies = [r for key in (f"{P}/z/2", f"{P}/state", f"{P}/**") for r in a1.get(key, timeout=1)]
    assert [r for r in replies if r.ok is not None] == [] and answered == []
    # control: the router's own session reaches its own queryable
    assert [r.ok.payload.to_string() for r in router.s.get(f"{P}/state", timeout=2) if r.ok] == ["secret"]
    local.undeclare()


def _self_signed(tmp_path: Path, cn: str) -> tuple[Path, Path]:
    from cryptography import x509
    from cryptography.hazmat.primitives import hashes, serialization
    from cryptography.hazmat.primitives.asymmetric import ec

    key = ec.generate_private_key(ec.SECP256R1())
    name = x509.Name([x509.NameAttribute(x509.oid.NameOID.COMMON_NAME, cn)])
    now = dt.datetime.now(dt.UTC)
    cert = (x509.CertificateBuilder().subject_name(name).issuer_name(name).public_key(key.public_key())
            .serial_number(x509.random_serial_number()).not_valid_before(now - dt.timedelta(hours=1))
            .not_valid_after(now + dt.timedelta(days=1))
            .add_extension(x509.BasicConstraints(ca=False, path_length=None), critical=True)
            .sign(key, hashes.SHA256()))
    c, k = tmp_path / "self.pem", tmp_path / "self.key"
    c.write_bytes(cert.public_bytes(serialization.Encoding.PEM))
    k.write_bytes(key.private_bytes(serialization.Encoding.PEM, serialization.PrivateFormat.PKCS8,
                                    serialization.NoEncryption()))
    os.chmod(k, 0o600)
    return c, k


@pytest.mark.timeout(120)
@pytest.mark.parametrize("who", ["self-signed agent-1", "other CA's agent-1", "other CA trusting ours",
                                 "no client certificate", "plain tcp"])
def test_unauthenticated_clients_are_refused_at_connect(bundle, router, tmp_path, who):
    ep = router.endpoint
    entries = dict(bundle.config_entries("agent-1", connect=[ep]))
    tls = "transport/link/tls/"
    if who == "self-signed agent-1":
        c, k = _self_signed(tmp_path, "agent-1")
        entries[tls + "connect_certificate"], entries[tls + "connect_private_key"] = json.dumps(str(c)), \
            json.dumps(str(k))
    elif who.startswith("other CA"):
        other = create_bundle(tmp_path / "other", RUN, IN)
        entries = dict(other.config_entries("agent-1", connect=[ep]))
        if who == "other CA trusting ours":  # so the refusal is the router's, not the client's
            entries[tls + "root_ca_certificate"] = json.dumps(str(bundle.ca))
    elif who == "no client certificate":
        del entries[tls + "connect_certificate"], entries[tls + "connect_private_key"]
        entries[tls + "enable_mtls"] = "false"
    else:
        entries = {"mode": '"client"', "connect/endpoints": json.dumps([ep.replace("tls/", "tcp/")]),
                   "scouting/multicast/enabled": "false"}
    before = len(router.s.info.links())
    with pytest.raises(zenoh.ZError, match="Unable to connect"):
        zenoh.open(config(entries.items()))
    assert len(router.s.info.links()) == before
    # control: the real agent-1 is let in through the same endpoint
    s = zenoh.open(config(bundle.config_entries("agent-1", connect=[ep])))
    try:
        wait_for(lambda: len(router.s.info.links()) == before + 1, "the real agent-1's link at the router", ARRIVE)
    finally:
        s.close()


@pytest.mark.timeout(60)
def test_role_config_files_are_complete_zenoh_configs(tmp_path):
    ep = f"tls/127.0.0.1:{free_port()}"
    b = create_bundle(tmp_path / "b", RUN, IN, router_endpoints=[ep])
    r = zenoh.open(zenoh.Config.from_file(str(b.config_file(ROUTER))))
    try:
        a1 = zenoh.open(zenoh.Config.from_file(str(b.config_file("agent-1"))))
        a2 = zenoh.open(zenoh.Config.from_file(str(b.config_file("agent-2"))))
        box = Inbox()
        a2.declare_subscriber(f"{P}/z/1", box)
        pub = a1.declare_publisher(f"{P}/z/1")
        wait_matching(pub, "agent 2's subscription, at agent 1")  # one subscriber: the route is in place
        pub.put("from-files")
        wait_for(lambda: box.payloads() == ["from-files"], lambda: f"the put at agent 2: {box.items}", ARRIVE)
        a1.close()
        a2.close()
    finally:
        r.close()


@pytest.mark.timeout(60)
def test_clients_refuse_a_router_they_cannot_verify(bundle, tmp_path):
    """An impostor router (another CA's certificate), or ours reached by a name not in its certificate."""
    other = create_bundle(tmp_path / "other", RUN, IN)
    ep = f"tls/127.0.0.1:{free_port()}"
    rogue = zenoh.open(config(other.config_entries(ROUTER, listen=[ep])))
    try:
        with pytest.raises(zenoh.ZError, match="Unable to connect"):
            zenoh.open(config(bundle.config_entries("agent-1", connect=[ep])))
        assert rogue.info.links() == []
        zenoh.open(config(other.config_entries("agent-1", connect=[ep]))).close()  # control
    finally:
        rogue.close()
    # our own router listening on an address its certificate does not name
    ep1, ep2 = f"tls/127.0.0.1:{free_port()}", f"tls/127.0.0.2:{free_port()}"
    r = zenoh.open(config(bundle.config_entries(ROUTER, listen=[ep1, ep2])))
    try:
        with pytest.raises(zenoh.ZError, match="Unable to connect"):
            zenoh.open(config(bundle.config_entries("agent-1", connect=[ep2])))
        zenoh.open(config(bundle.config_entries("agent-1", connect=[ep1]))).close()  # control
    finally:
        r.close()


# --------------------------------------------------------------------------- every valid run id


LONG_IDS = ["x" * 51, "a" * 63, "r-" * 31 + "ab", "_" + "9" * 63]  # 51 to 64 characters, all valid


@pytest.mark.parametrize("run_id", LONG_IDS)
def test_every_valid_run_id_yields_valid_certificates(tmp_path, run_id):
    """The run id goes whole into each certificate's OU; the CN stays the role; the bundle opens again."""
    from cryptography import x509

    from agent_runtime.contract.keys import MAX_RUN_ID, check_run_id

    assert check_run_id(run_id) == run_id and 51 <= len(run_id) <= MAX_RUN_ID
    b = create_bundle(tmp_path / "b", run_id, IN)
    loaded = load_bundle(b.directory)
    assert loaded.run_id == run_id
    ca = x509.load_pem_x509_certificate(b.ca.read_bytes())
    for role in b.roles:
        cert = x509.load_pem_x509_certificate(b.cert(role).read_bytes())
        cert.verify_directly_issued_by(ca)
        assert [a.value for a in cert.subject.get_attributes_for_oid(x509.oid.NameOID.COMMON_NAME)] == [role]
        assert [a.value for a in cert.subject.get_attributes_for_oid(x509.oid.NameOID.ORGANIZATIONAL_UNIT_NAME)] \
            == [run_id]
        assert sec.run_id_of_certificate(read_certificate(b.cert(role))) == run_id


def test_a_certificate_of_another_run_is_named(bundle, tmp_path):
    """Same CA, other run id in the manifest: load_bundle says which run the certificates were made for."""
    d = tmp_path / "relabelled"
    d.mkdir(mode=0o700)
    for p in bundle.directory.iterdir():
        (d / p.name).write_bytes(p.read_bytes())
        os.chmod(d / p.name, stat.S_IMODE(p.stat().st_mode))
    manifest = json.loads((d / "manifest.json").read_text())
    (d / "manifest.json").write_text(json.dumps(manifest | {"run_id": "another-run"}))
    with pytest.raises(SecurityError) as e:
        load_bundle(d)
    assert f"agent-1: {d / 'agent-1.pem'} was issued for run {RUN!r}, the manifest says 'another-run'" in str(e.value)


def test_secure_init_takes_a_64_character_run_id(tmp_path):
    scen = Path(__file__).resolve().parents[1] / "scenarios" / "paper.toml"
    run_id = "s" * 64
    proc = subprocess.run([sys.executable, "-m", "agent_runtime.cli", "secure", "init", str(scen),
                           str(tmp_path / "b"), "--run-id", run_id], capture_output=True, text=True, timeout=60)
    assert proc.returncode == 0 and "Traceback" not in proc.stderr, proc.stderr
    assert load_bundle(tmp_path / "b").run_id == run_id


def _paper_named(path: Path, name: str) -> Path:
    text = (Path(__file__).resolve().parents[1] / "scenarios" / "paper.toml").read_text()
    assert '\nname = "paper"\n' in text
    path.write_text(text.replace('\nname = "paper"\n', f'\nname = "{name}"\n'))
    return path


@pytest.mark.processes
@pytest.mark.timeout(240)
@pytest.mark.parametrize("how", ["a 64-character --run-id", "a 40-character scenario name, the default id"])
def test_a_secure_run_with_a_long_run_id_completes(tmp_path, how):
    """Real processes over mutual TLS: the certificates of a long run id work on the wire, not only on disk."""
    name = "a-scenario-name-of-forty-characters-abc"
    assert len(name) >= 38
    scen = _paper_named(tmp_path / "long.toml", name)
    runs = tmp_path / "runs"
    args = ["run", str(scen), "--t-final", "0.5", "--runs-dir", str(runs)]
    if how.startswith("a 64"):
        args += ["--run-id", "L" * 64]
    proc = subprocess.run([sys.executable, "-m", "agent_runtime.cli", *args], capture_output=True, text=True,
                          timeout=200, cwd=tmp_path)
    assert proc.returncode == 0, proc.stdout + proc.stderr
    assert "Traceback" not in proc.stderr and "mutual TLS + access control" in proc.stderr
    (folder,) = [p for p in runs.iterdir() if p.is_dir()]
    run_id = folder.name
    assert (runs / f"{run_id}.rrd").is_file()
    assert run_id == "L" * 64 if how.startswith("a 64") else (run_id.startswith(name) and len(run_id) > 51)
    assert load_bundle(folder / "secure").run_id == run_id
    assert "(identical)" in proc.stdout and "recording" in proc.stdout and "complete" in proc.stdout


# --------------------------------------------------------------------------- secure init --host


BAD_HOSTS = {"": "is empty", "*": "holds '*'", "a b": "holds a space", "../../x": "holds '/'",
             "a\nb": "holds a space or a control character", "h" * 300: "has a label of 300 characters",
             "a." * 130 + "com": "has 263 characters, a DNS name at most 253", "x" * 64 + ".com": "label of 64",
             "0.0.0.0": "the unspecified address", "::": "the unspecified address", "224.0.0.1": "multicast",
             "a..b": "an empty label", "router.": "ends with '.'", "-a.example": "starts or ends with '-'",
             "1.2.3": "neither an IP address nor a DNS name", "fe80::1%eth0": "zone index"}


def secure_init_cli(tmp_path: Path, *hosts: str) -> subprocess.CompletedProcess:
    scen = Path(__file__).resolve().parents[1] / "scenarios" / "paper.toml"
    return subprocess.run([sys.executable, "-m", "agent_runtime.cli", "secure", "init", str(scen),
                           str(tmp_path / "b"), *(f"--host={h}" for h in hosts)],
                          capture_output=True, text=True, timeout=60)


@pytest.mark.parametrize("host", list(BAD_HOSTS), ids=[repr(h)[:20] for h in BAD_HOSTS])
def test_a_bad_host_is_one_line_exit_2_and_writes_nothing(tmp_path, host):
    proc = secure_init_cli(tmp_path, "127.0.0.1", host)
    assert proc.returncode == 2, (proc.stdout, proc.stderr)
    lines = proc.stderr.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("error: --host: 1 bad router host") and "Traceback" not in proc.stderr
    assert BAD_HOSTS[host] in lines[0], lines[0]
    assert not (tmp_path / "b").exists()


def test_every_bad_host_is_named_in_one_line(tmp_path):
    proc = secure_init_cli(tmp_path, *BAD_HOSTS, "localhost")
    lines = proc.stderr.strip().splitlines()
    assert proc.returncode == 2 and len(lines) == 1, proc.stderr
    assert f"{len(BAD_HOSTS)} bad router hosts" in lines[0]
    for why in BAD_HOSTS.values():
        assert why in lines[0], why
    assert "localhost" not in lines[0]


def test_good_hosts_go_into_the_certificate_and_the_endpoint(tmp_path):
    """An internationalised name as its A-label (no traceback), IPv6 in brackets, duplicates once."""
    from cryptography import x509

    proc = secure_init_cli(tmp_path, "bücher.example", "::1", "192.0.2.10", "bücher.example", "Router-1.lan")
    assert proc.returncode == 0, proc.stderr
    b = load_bundle(tmp_path / "b")
    assert b.router_endpoints == ("tls/xn--bcher-kva.example:7447",)
    cert = x509.load_pem_x509_certificate(b.cert(ROUTER).read_bytes())
    san = cert.extensions.get_extension_for_class(x509.SubjectAlternativeName).value
    assert san.get_values_for_type(x509.DNSName) == ["xn--bcher-kva.example", "Router-1.lan"]
    assert [str(a) for a in san.get_values_for_type(x509.IPAddress)] == ["::1", "192.0.2.10"]
    assert sec.check_hosts(["::1"]) == ("::1",)
    assert create_bundle(tmp_path / "v6", RUN, IN, hosts=["::1"]).router_endpoints == ("tls/[::1]:7447",)


@pytest.mark.parametrize("where", ["/proc/bundle", "/sys/bundle"])
def test_secure_init_into_a_folder_no_file_can_go_to_is_one_line(where):
    """Tried first (as root too): it used to be a FileNotFoundError traceback from mkdir."""
    scen = Path(__file__).resolve().parents[1] / "scenarios" / "paper.toml"
    proc = subprocess.run([sys.executable, "-m", "agent_runtime.cli", "secure", "init", str(scen), where],
                          capture_output=True, text=True, timeout=60)
    lines = proc.stderr.strip().splitlines()
    assert proc.returncode == 2 and len(lines) == 1 and "Traceback" not in proc.stderr, proc.stderr
    assert lines[0].startswith(f"error: bundle directory {where}: cannot create its folder {where}"), lines[0]
# --------------------------------------------------------------------------- every node's own policy


def _subjects(policy: dict) -> dict[str, list[str]]:
    return {s["id"]: s["cert_common_names"] for s in policy["subjects"]}


def test_a_clients_own_policy_mirrors_its_routers_rules_for_it():
    router = access_control_policy(RUN, IN)
    flip = {"ingress": "egress", "egress": "ingress"}
    messages = {m for r in router["rules"] for m in r["messages"]}
    for role in (MONITOR, LAUNCHER, *(agent_role(i) for i in IN)):
        own = client_policy(RUN, IN, role, ROUTER)
        assert own["default_permission"] == "deny" and {r["permission"] for r in own["rules"]} == {"allow"}
        assert _subjects(own) == {ROUTER: [ROUTER]}  # only the router's certificate may speak to it
        for flow in flip:
            for m in messages:
                assert _rules(own, ROUTER, flow, m) == _rules(router, role, flip[flow], m), (role, flow, m)
    own1 = client_policy(RUN, IN, "agent-1", ROUTER)
    assert _rules(own1, ROUTER, "egress", "put") == {f"{P}/z/1", f"{P}/telemetry/1", f"{P}/event/1"}
    assert _rules(own1, ROUTER, "ingress", "put") == {f"{P}/z/2"}  # only its in-neighbour's values come in
    assert _subjects(client_policy(RUN, IN, "agent-1", "router-west")) == {"router-west": ["router-west"]}


def test_a_direct_policy_names_the_neighbours_and_only_the_stage_keys():
    pol = direct_policy(RUN, IN, 2)  # agent 2 hears 1 and 3; 1 and 3 hear 2
    assert pol["default_permission"] == "deny" and {r["permission"] for r in pol["rules"]} == {"allow"}
    assert _subjects(pol) == {"agent-1": ["agent-1"], "agent-3": ["agent-3"]}
    for j in (1, 3):
        role = agent_role(j)
        assert _rules(pol, role, "ingress", "put") == {f"{P}/z/{j}"}  # z/j from j's certificate, nothing else
        assert _rules(pol, role, "egress", "put") == {f"{P}/z/2"}
        assert _rules(pol, role, "ingress", "declare_subscriber") == {f"{P}/z/2"}
        assert _rules(pol, role, "egress", "declare_subscriber") == {f"{P}/z/{j}"}
    assert {m for r in pol["rules"] for m in r["messages"]} == {"put", "declare_subscriber"}
    one_way = direct_policy(RUN, {1: [], 2: [1]}, 1)  # 1 is heard by 2 and hears nobody
    assert _rules(one_way, "agent-2", "ingress", "put") == set()
    assert _rules(one_way, "agent-2", "egress", "put") == {f"{P}/z/1"}
    with pytest.raises(SecurityError, match="agent 9"):
        direct_policy(RUN, IN, 9)
    zenoh.Config().insert_json5("access_control", json.dumps(pol))


def test_sites_give_each_router_the_policy_of_its_own_site(tmp_path):
    from agent_runtime.transport.layout import parse_site

    sites = [parse_site("west=127.0.0.1:1,2"), parse_site("east=127.0.0.2,localhost:3-4")]
    b = create_bundle(tmp_path / "b", RUN, IN, sites=sites)
    assert b.roles == ("router-west", "router-east", MONITOR, LAUNCHER, *(agent_role(i) for i in IN))
    west, east = b.policies["router-west"], b.policies["router-east"]
    assert set(_subjects(west)) == {MONITOR, LAUNCHER, "agent-1", "agent-2", "router-east"}
    assert set(_subjects(east)) == {"agent-3", "agent-4", "router-west"}
    full = access_control_policy(RUN, IN)
    for role in ("agent-3", "agent-4"):  # a site's roles keep every rule the one router had for them
        for m in ("put", "declare_subscriber", "liveliness_token"):
            for flow in ("ingress", "egress"):
                assert _rules(east, role, flow, m) == _rules(full, role, flow, m)
    assert _rules(east, "router-west", "ingress", "put") == {f"{P}/**"}  # routers trust each other
    assert json.loads(dict(b.config_entries("agent-3"))["connect/endpoints"]) == ["tls/127.0.0.2:7447"]
    assert json.loads(dict(b.config_entries("router-east"))["connect/endpoints"]) == ["tls/127.0.0.1:7447"]
    assert json.loads(dict(b.config_entries("router-west"))["connect/endpoints"]) == []
    own = json.loads(dict(b.config_entries("agent-3"))["access_control"])
    assert _subjects(own) == {"router-east": ["router-east"]}
    assert b.layout.direct == {1: "tls/127.0.0.1:7500", 2: "tls/127.0.0.1:7501", 3: "tls/127.0.0.2:7502",
                               4: "tls/127.0.0.2:7503"}
    loaded = load_bundle(b.directory)
    assert loaded.layout == b.layout and loaded.policies == b.policies
    with pytest.raises(SecurityError) as e:
        create_bundle(tmp_path / "c", RUN, IN, sites=[parse_site("west=h:1,2"), parse_site("west=h2:2,7")])
    text = str(e.value)
    assert "named twice" in text and "2 on west, west" in text and "[7]" in text and "[3, 4] are on no site" in text


def test_every_agent_certificate_names_its_host_for_the_neighbours_that_dial_it(bundle):
    from cryptography import x509

    for role in ("agent-1", MONITOR):
        cert = x509.load_pem_x509_certificate(bundle.cert(role).read_bytes())
        san = cert.extensions.get_extension_for_class(x509.SubjectAlternativeName).value
        usage = cert.extensions.get_extension_for_class(x509.ExtendedKeyUsage).value
        if role == MONITOR:  # never listens
            assert list(usage) == [x509.oid.ExtendedKeyUsageOID.CLIENT_AUTH]
            continue
        assert [str(a) for a in san.get_values_for_type(x509.IPAddress)] == ["127.0.0.1"]
        assert x509.oid.ExtendedKeyUsageOID.SERVER_AUTH in list(usage)


# --------------------------------------------------------------------------- live: the clients' own policies


@pytest.fixture(scope="module")
def open_router(bundle):
    """A router of the same CA with no policy of its own: what the clients' own policies alone do."""
    ep = f"tls/127.0.0.1:{free_port()}"
    s = zenoh.open(config(without_own_policy(bundle.config_entries(ROUTER, listen=[ep]))))
    yield Router(s, ep)
    s.close()


@pytest.mark.timeout(60)
def test_a_clients_own_policy_takes_only_its_keys_and_sends_only_its_own(bundle, open_router):
    def client(role: str, own: bool = True):
        entries = bundle.config_entries(role, connect=[open_router.endpoint])
        return zenoh.open(config(entries if own else without_own_policy(entries)))

    a2, a4, a1, a3 = client("agent-2"), client("agent-4", own=False), client("agent-1", own=False), client("agent-3")
    try:
        box, spy = Inbox(), Inbox()
        for key in (f"{P}/z/1", f"{P}/z/4", f"{P}/telemetry/1", f"{P}/other"):
            a2.declare_subscriber(key, box)
        a4.declare_subscriber(f"{P}/z/3", spy)
        until_arrives(lambda: a1.put(f"{P}/z/1", "ready"), box, "ready")  # agent 2's subscriptions are in place

        def forbidden() -> bool:
            a4.put(f"{P}/z/4", "forbidden")  # 4 is no in-neighbour of 2: agent 2 refuses it though the router sends it
            a1.put(f"{P}/telemetry/1", "forbidden")
            a1.put(f"{P}/other", "forbidden")
            a3.put(f"{P}/z/1", "forbidden")  # agent 3's own policy: nothing but its own keys leaves it
            return "forbidden" in box.payloads()
        assert not poll_until(forbidden, SILENCE), box.items
        until_arrives(lambda: a3.put(f"{P}/z/3", "three"), spy, "three")  # its own key does leave it
        a1.put(f"{P}/z/1", "control")
        assert arrives(lambda: "control" in box.payloads()), box.items
        assert set(box.payloads()) == {"ready", "control"}, box.items
    finally:
        for s in (a1, a2, a3, a4):
            s.close()


@pytest.mark.timeout(60)
def test_a_client_tells_an_impostor_router_nothing(bundle):
    """A router that holds a real certificate of the run, but not the router's: the client sends it nothing."""
    ep = f"tls/127.0.0.1:{free_port()}"
    entries = dict(bundle.config_entries(ROUTER, listen=[ep]))
    tls = "transport/link/tls/"
    for k in ("listen_certificate", "connect_certificate"):
        entries[tls + k] = json.dumps(str(bundle.cert("agent-3")))
    for k in ("listen_private_key", "connect_private_key"):
        entries[tls + k] = json.dumps(str(bundle.key("agent-3")))
    entries.pop("access_control")
    impostor = zenoh.open(config(entries.items()))
    seen, tokens = Inbox(), Inbox()
    impostor.declare_subscriber(f"{P}/**", seen)
    impostor.liveliness().declare_subscriber(f"{P}/**", tokens, history=True)
    try:
        for own in (True, False):  # the control: without its own policy the same client tells it everything
            c = zenoh.open(config(bundle.config_entries("agent-2", connect=[ep]) if own
                                  else without_own_policy(bundle.config_entries("agent-2", connect=[ep]))))
            tok = c.liveliness().declare_token(f"{P}/alive/2/x")

            def tell() -> bool:
                c.put(f"{P}/z/2", "secret")
                c.put(f"{P}/telemetry/2", "secret")
                return seen.keyset() == {f"{P}/z/2", f"{P}/telemetry/2"}
            if own:
                assert not poll_until(lambda: tell() or seen.items or tokens.items, SILENCE), (seen.items, tokens.items)
            else:
                assert arrives(tell), seen.items
                assert arrives(lambda: f"{P}/alive/2/x" in tokens.keyset())
            tok.undeclare()
            c.close()
    finally:
        impostor.close()


# --------------------------------------------------------------------------- live: direct links


@pytest.mark.timeout(120)
def test_direct_sessions_link_only_neighbours_and_take_z_only_from_its_owner(tmp_path):
    """Agents 1-4 (the path G1) on direct sessions: each links to its neighbours only and gets their values;
    agent 3's and agent 4's real certificates, without their own policies, cannot make agent 2 take a forged z/1."""
    from agent_runtime.system.processes import free_listen_ports

    eps = {i: f"tls/127.0.0.1:{port}" for i, port in zip(IN, free_listen_ports(len(IN)))}
    b = create_bundle(tmp_path / "b", RUN, IN, direct=eps)

    opened = []

    def direct(i: int, own: bool = True, connect=()):
        listen = [f"tls/127.0.0.1:{free_port()}"] if connect else ()  # a second process with i's certificate
        entries = b.config_entries(agent_role(i), direct=True, connect=connect, listen=listen)
        opened.append(zenoh.open(config(entries if own else without_own_policy(entries))))
        return opened[-1]

    a = {i: direct(i) for i in IN}
    try:
        boxes = {i: Inbox() for i in IN}
        for i, ins in IN.items():
            for j in ins:
                a[i].declare_subscriber(f"{P}/z/{j}", boxes[i])
        names = {i: (lambda i=i: sorted(ln.auth_identifier for ln in a[i].info.links())) for i in IN}
        for i in IN:  # the larger id dials: one link per pair, both ends named by certificate
            want = sorted(agent_role(j) for j in set(IN[i]) | {k for k in IN if i in IN[k]})
            assert arrives(lambda i=i, want=want: names[i]() == want), (i, names[i]())

        def all_heard() -> bool:  # repeated until the subscriptions are known at every writer
            for i in IN:
                a[i].put(f"{P}/z/{i}", f"z{i}")
            return all(set(boxes[i].payloads()) == {f"z{j}" for j in ins} for i, ins in IN.items())
        assert arrives(all_heard), {i: boxes[i].items for i in IN}
        # forgers with real certificates of the run, dialing agent 2 directly, their own policies dropped
        f3 = direct(3, own=False, connect=[eps[2]])  # a neighbour of 2, but z/1 is not its key
        f4 = direct(4, own=False, connect=[eps[2]])  # not a neighbour of 2 at all
        assert arrives(lambda: {"agent-3", "agent-4"} <= set(names[2]()))
        forged_pubs = [f.declare_publisher(f"{P}/z/1") for f in (f3, f4)]

        def forge() -> bool:
            for f, pub in zip((f3, f4), forged_pubs):
                f.put(f"{P}/z/1", "forged")
                pub.put("forged")
            f4.put(f"{P}/z/3", "forged")
            return "forged" in boxes[2].payloads()
        assert not poll_until(forge, SILENCE), boxes[2].items
        a[1].put(f"{P}/z/1", "control")
        assert arrives(lambda: "control" in boxes[2].payloads()), boxes[2].items
        # the ingress rule alone: a victim that announces z/1 to agent 3 too (so agent 3 does send), still refuses
        entries = dict(b.config_entries("agent-2", direct=True, listen=[f"tls/127.0.0.1:{free_port()}"],
                                        connect=[]))
        acl = json.loads(entries["access_control"])
        rule = next(r for r in acl["rules"] if r["id"] == "agent-3:egress:declare_subscriber")
        rule["key_exprs"].append(f"{P}/z/1")
        entries["access_control"] = json.dumps(acl)
        victim = zenoh.open(config(entries.items()))
        opened.append(victim)
        seen = Inbox()
        victim.declare_subscriber(f"{P}/z/1", seen)
        victim.declare_subscriber(f"{P}/z/3", seen)
        ep = json.loads(entries["listen/endpoints"])
        f3 = direct(3, own=False, connect=ep)
        assert arrives(lambda: "agent-3" in {ln.auth_identifier for ln in victim.info.links()})
        forged = f3.declare_publisher(f"{P}/z/1")
        assert arrives(lambda: forged.matching_status.matching)  # agent 3 knows of the subscription: it sends
        forged.put("forged")  # then a control on the same link: once it is in, the forged one would be too
        until_arrives(lambda: f3.put(f"{P}/z/3", "control"), seen, "control")
        assert set(seen.payloads()) == {"control"}, seen.items
    finally:
        for s in opened:
            if not s.is_closed():
                s.close()


# --------------------------------------------------------------------------- live: a router per site


@pytest.mark.timeout(120)
def test_routers_of_three_sites_carry_the_runs_traffic_and_still_deny(tmp_path):
    """Sites west (agents 1, 2, the monitor), mid (3), east (4) on loopback, a router each, linked to each other:
    stage values, telemetry and tokens cross sites; a forger on one site is still denied; an agent that
    connects to another site's router is let in (same CA) but may say nothing there."""
    from agent_runtime.transport.layout import Site

    sites = [Site("west", ("127.0.0.1",), (1, 2), free_port()), Site("mid", ("127.0.0.1",), (3,), free_port()),
             Site("east", ("127.0.0.1",), (4,), free_port())]
    b = create_bundle(tmp_path / "b", RUN, IN, sites=sites)
    opened = []

    def node(role: str, own: bool = True, **kw):
        entries = b.config_entries(role, **kw)
        opened.append(zenoh.open(config(entries if own else without_own_policy(entries))))
        return opened[-1]

    try:
        routers = {s.name: node(f"router-{s.name}") for s in sites}
        assert arrives(lambda: all(len(r.info.routers_zid()) == 2 for r in routers.values())), \
            {n: len(r.info.routers_zid()) for n, r in routers.items()}
        a = {i: node(agent_role(i)) for i in IN}
        mon = node(MONITOR)
        z_in = {i: Inbox() for i in IN}
        for i, ins in IN.items():
            for j in ins:
                a[i].declare_subscriber(f"{P}/z/{j}", z_in[i])
        tel, toks = Inbox(), Inbox()
        mon.declare_subscriber(f"{P}/telemetry/*", tel)
        mon.liveliness().declare_subscriber(f"{P}/**", toks, history=True)
        tokens = [a[i].liveliness().declare_token(f"{P}/alive/{i}/d") for i in IN]
        pubs = {i: a[i].declare_publisher(f"{P}/z/{i}") for i in IN}
        for i, p in pubs.items():  # each writer learns of its readers across the sites before it sends
            assert arrives(lambda p=p: p.matching_status.matching), i
        for i in IN:
            pubs[i].put(f"z{i}")
            a[i].put(f"{P}/telemetry/{i}", f"t{i}")
        for i, ins in IN.items():
            assert arrives(lambda i=i, ins=ins: sorted(z_in[i].payloads()) == sorted(f"z{j}" for j in ins)), \
                (i, z_in[i].items)
        assert arrives(lambda: tel.keyset() == {f"{P}/telemetry/{i}" for i in IN}), tel.items
        assert arrives(lambda: toks.keyset("PUT") == {f"{P}/alive/{i}/d" for i in IN}), toks.items
        east_sees = {str(r.ok.key_expr) for r in a[4].liveliness().get(f"{P}/**", timeout=5) if r.ok is not None}
        assert east_sees == {f"{P}/alive/{i}/d" for i in IN}
        # a forger on site mid with agent 3's certificate, its own policy dropped: z/1 reaches nobody
        forger = node("agent-3", own=False)
        # agent 4's certificate at the west router (not its site): admitted by TLS, refused by west's policy
        stray = node("agent-4", own=False, connect=b.layout.endpoints(sites[0]))
        stray.liveliness().declare_token(f"{P}/alive/4/stray")

        def leaked() -> bool:
            forger.put(f"{P}/z/1", "forged")
            stray.put(f"{P}/z/4", "stray")
            return ("forged" in z_in[2].payloads() + z_in[4].payloads() or "stray" in z_in[3].payloads()
                    + z_in[1].payloads() or f"{P}/alive/4/stray" in toks.keyset())
        assert not poll_until(leaked, SILENCE), ([z_in[i].items for i in IN], toks.items)
        pubs[1].put("control")
        assert arrives(lambda: "control" in z_in[2].payloads())
        for t in tokens:
            t.undeclare()
    finally:
        for s in reversed(opened):
            s.close()
