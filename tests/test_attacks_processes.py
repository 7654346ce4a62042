"""Attacks on a running system, from a raw Zenoh session on the same router: each one denied, ignored,
or detected and named; nothing hangs; the numbers of a run that completes are the reference's, bit for bit.

Insecure mode (plain TCP) shows the protocol's own defences; secure mode (mutual TLS + default-deny
access control, the default of `consensus run`) shows that a process without the right certificate
cannot even say it.  docs/security.md has the table of attacks and outcomes.
"""
from __future__ import annotations

import json
import os
import signal
import subprocess
import time
from pathlib import Path

import msgpack
import numpy as np
import pytest

from agent_runtime.contract import keys, protocol
from agent_runtime.contract.protocol import EventKind, MemberKind, MonitorSummary, Reject
from agent_runtime.contract.run_folder import RunFolder
from agent_runtime.contract.zenoh_options import ZenohOptions
from agent_runtime.core.agent_designs import dynamics_of
from agent_runtime.core.network import simulate
from agent_runtime.core.scenario import load_scenario
from agent_runtime.transport.zenoh_session import open_session
from tests.procs import (SCENARIOS, Procs, Watch, agent_cmd, client, consensus, direct_table, free_port,
                         free_port_block, monitor_cmd, paper_variant, poll_until, result, wait_for, wait_matching,
                         wait_present, wait_routed, wait_running)

pytestmark = [pytest.mark.processes, pytest.mark.timeout(240)]

IDS = (1, 2, 3, 4)
RING = SCENARIOS / "membership-ring.toml"
MODES = ("routed", "direct")  # stage values through the router (clients), or on direct links (peers)
#: for the attacks on the monitor's keys (telemetry, events, its token): those go through the router in both
#: modes, only the stage values take another path, so one mode, the default (``consensus run``'s), tests them
MONITOR_PATH = pytest.mark.parametrize("links", ["direct"])


class Attacker:
    """The attacker's raw sessions: a client of the router and, against direct links, a peer that dials
    every agent's direct listener; stage keys (z/...) go on the direct one, everything else via the router."""

    def __init__(self, router, direct=None) -> None:
        self.router, self.direct = router, direct

    def _for(self, key: str):
        return self.direct if self.direct is not None and "/z/" in key else self.router

    def put(self, key: str, payload, **kw) -> None:
        self._for(key).put(key, payload, **kw)

    def declare_publisher(self, key: str, **kw):
        return self._for(key).declare_publisher(key, **kw)

    def declare_subscriber(self, key: str, handler, **kw):
        return self._for(key).declare_subscriber(key, handler, **kw)

    def heard(self, key: str, **kw):
        """A publisher on ``key`` once some subscriber is known to match it (else zenoh would not send at all)."""
        pub = self.declare_publisher(key, **kw)
        wait_matching(pub, key)
        return pub

    def wait_sent(self, observer) -> None:
        """Through the router: until it has routed every put so far (a marker to ``observer``).  A direct link has
        no such witness; its session stays open until the agents end, so what it sent still arrives."""
        if self.direct is None:
            wait_routed(self.router, observer)

    def liveliness(self):
        return self.router.liveliness()

    def close(self) -> None:
        for s in (self.direct, self.router):
            if s is not None:
                s.close()


class Run:
    """A run started by hand: a router, agents (and maybe the monitor), an attacker's raw sessions."""

    def __init__(self, tmp: Path, run_id: str, *, t_final: str = "10.0", realtime: float = 2.0, monitor: bool = False,
                 secure: Path | None = None, links: str = "routed", scenario: Path | None = None, **options) -> None:
        self.tmp, self.run_id, self.secure, self.links = tmp, run_id, secure, links
        self.scen = scenario or paper_variant(tmp / f"{run_id}.toml", t_final=t_final)
        self.spec = load_scenario(self.scen)
        self.ids = self.spec.ids
        scheme = "tls" if secure else "tcp"
        self.endpoint = f"{scheme}/127.0.0.1:{free_port()}"
        self.procs = Procs(tmp)
        self.monitor = monitor
        self.realtime = realtime
        self.options = ({"secure": str(secure)} if secure else {}) | options  # the monitor's and the agents'
        self.agent_options: dict = {}  # the agents' only
        self.direct: dict[int, str] = {}
        if links == "direct":
            if secure:
                from agent_runtime.transport.security import load_bundle

                self.direct = dict(load_bundle(secure).layout.direct)
                self.agent_options = {"links": "direct"}
            else:  # without a bundle the agents read every direct endpoint from a table
                flags, self.direct = direct_table(tmp, self.ids, f"{run_id}-direct.json")
                self.agent_options = {"links": "direct", "direct_table": flags[-1]}
        self.procs.start_router(self.endpoint, *(["--secure", str(secure)] if secure else []))

    def agent(self, i: int, name: str | None = None, result: str | None = None) -> None:
        self.procs.start(name or f"agent-{i}", agent_cmd(self.scen, i, self.run_id, self.endpoint, result=result,
                                                         realtime=self.realtime, monitor=self.monitor, **self.options,
                                                         **self.agent_options))

    def start_monitor(self) -> None:
        self.procs.start("monitor", monitor_cmd(self.scen, self.run_id, self.endpoint, "run.rrd", barrier_timeout=30.0,
                                                **self.options))

    def start_all(self) -> None:
        if self.monitor:
            self.start_monitor()
        for i in self.ids:
            self.agent(i)

    def alive(self) -> dict[str, subprocess.Popen]:
        return dict(self.procs.procs)

    def wait_running(self, ids=None) -> None:
        ids = self.ids if ids is None else ids
        wait_running(self.tmp, ids, alive=self.alive(), log=lambda i: self.procs.log(f"agent-{i}"))

    def wait_present(self, session, ids) -> None:
        wait_present(session, self.run_id, ids, alive=self.alive())

    def watch(self) -> Watch:
        """A session of the test's own that follows the agents' telemetry (with the launcher's certificate when
        secure)."""
        if self.secure:
            return Watch.secure(self.spec, self.run_id, self.secure, self.endpoint)
        return Watch(self.spec, self.run_id, self.endpoint)

    def wait_under_way(self, watch: Watch) -> None:
        """Until every agent has reported step UNDER_WAY: the attack that follows comes mid-run."""
        self.wait_running()
        watch.wait_under_way(alive=self.alive())

    def attacker(self, cert_role: str | None = None) -> Attacker:
        """Raw sessions on the run; with ``cert_role`` they hold that role's real certificate (and drop its
        own policy: an attacker controls its own configuration)."""
        role_entries: tuple = ()
        direct_entries: tuple = ()
        if cert_role is not None:
            from agent_runtime.transport.security import load_bundle

            bundle = load_bundle(self.secure)
            role_entries = bundle.config_entries(cert_role, connect=[self.endpoint])
            if self.direct:
                direct_entries = bundle.config_entries(cert_role, direct=True, connect=list(self.direct.values()),
                                                       listen=[f"tls/127.0.0.1:{free_port()}"])
        elif self.direct:
            direct_entries = (("connect/endpoints", json.dumps(list(self.direct.values()))),
                              ("scouting/gossip/enabled", "false"), ("scouting/multicast/enabled", "false"))
        router = client(self.endpoint, [(k, v) for k, v in role_entries if k != "access_control"])  # it listens
        direct = None
        if self.direct:
            direct = open_session(ZenohOptions(mode="peer", listen=()),
                                  [(k, v) for k, v in direct_entries if k != "access_control"])
        return Attacker(router, direct)

    def writer(self, sender: int) -> protocol.Writer:
        return protocol.Writer(protocol.Envelope(self.run_id, self.spec.digest), protocol.Origin.new(sender))

    def wait_agents(self, timeout: float = 120.0, ids=None) -> dict[int, int]:
        return {i: self.procs.wait(f"agent-{i}", timeout) for i in (self.ids if ids is None else ids)}

    def results(self) -> dict[int, dict]:
        return {i: result(self.tmp, i) for i in self.ids}

    def reference_states(self):
        ref = simulate(self.spec, dynamics_of(self.spec))
        return {i: ref.states[i][-1] for i in IDS}

    def assert_identical_to_reference(self) -> None:
        ref = self.reference_states()
        for i, r in self.results().items():
            assert r["status"] == "done", r
            np.testing.assert_array_equal(np.array(r["final_state"]), ref[i])


@pytest.fixture(params=MODES)
def links(request) -> str:
    """Every attack twice: agents as clients of the router, and agents linked directly to their neighbours."""
    return request.param


@pytest.fixture
def tmp_run(tmp_path, links):
    runs = []

    def make(*args, **kw) -> Run:
        runs.append(Run(tmp_path, *args, links=links, **kw))
        return runs[-1]
    yield make
    for r in runs:
        r.procs.kill_all()


# --------------------------------------------------------------------------- forged stage values


def test_forged_stage_values_at_the_barrier_are_a_conflict_naming_the_sender(tmp_run):
    run = tmp_run("forge0")
    for i in (2, 3, 4):
        run.agent(i)
    session, observer = run.attacker(), client(run.endpoint)
    try:
        run.wait_present(session, (2, 3, 4))
        forger = run.writer(1)  # right key, sender, run and digest (readable on the wire without TLS)
        pub = session.heard(keys.z_key(run.run_id, 1))  # agents 2 and 4 listen: the session sends rather than drops
        for k in range(15):
            for s in range(4):
                pub.put(forger.stage(k, s, [0.5]))
        session.wait_sent(observer)  # routed: on their way to agents 2 and 4 before agent 1 exists
        run.agent(1)
        codes = run.wait_agents()
    finally:
        session.close()
        observer.close()
    # agent 1's out-neighbours (2 and 4) both hold forged values; whichever hears the real agent 1 first names it
    named = {i: result(run.tmp, i) for i in (2, 4) if codes[i] == 3 and result(run.tmp, i)["fault"] == "conflict"}
    assert named, {i: (codes[i], result(run.tmp, i)["fault"], result(run.tmp, i)["error"]) for i in IDS}
    for r in named.values():
        assert r["culprit"] == 1, r
        assert "two processes claim id 1, or an injector" in r["error"] and r["conflicts"], r
    assert any(result(run.tmp, i)["status"] != "done" for i in IDS)  # the run did not pass the forged values off


def test_forged_answers_racing_the_real_ones_are_a_conflict(tmp_run):
    run = tmp_run("race")
    run.start_all()
    run.wait_running()
    session = run.attacker()
    sent = []

    env = protocol.Envelope(run.run_id, run.spec.digest)

    def echo(sample) -> None:  # answer every real (k, s) of agent 1 at once with a forged (k, s + 1)
        try:
            msg = protocol.decode_z(sample.payload.to_bytes(), env, key_sender=1, m=1)
        except Exception:
            return
        if isinstance(msg, protocol.StageMessage) and msg.step >= 0 and msg.stage < 3:
            forger = protocol.Writer(env, protocol.Origin(1, msg.incarnation))  # the real incarnation, copied
            forger.seq = msg.seq + 1
            session.put(keys.z_key(run.run_id, 1), forger.stage(msg.step, msg.stage + 1, [123.0]))
            sent.append(1)

    sub = session.declare_subscriber(keys.z_key(run.run_id, 1), echo)
    try:
        codes = run.wait_agents()
    finally:
        sub.undeclare()
        session.close()
    assert sent, "the attacker saw agent 1's messages"
    faults = {i: result(run.tmp, i) for i in (2, 4) if codes[i] != 0}  # agent 1's out-neighbours in G1 / G2
    assert faults, "a forged value was taken silently"
    for i, r in faults.items():
        if r["fault"] == "conflict":
            assert r["culprit"] == 1 and "agent 1" in r["error"], r
    assert any(r["fault"] == "conflict" for r in faults.values()), faults


def test_two_processes_claiming_one_id_are_named(tmp_run):
    run = tmp_run("twins", realtime=4.0)
    run.start_all()
    run.agent(1, "agent-1-twin", result="twin.json")
    codes = run.wait_agents()
    twin = run.procs.wait("agent-1-twin", 120)
    if run.direct:  # agent 1's direct endpoint is one: only one of the two can listen there, the other says so
        ones = {"agent-1": (codes[1], result(run.tmp, 1)),
                "twin": (twin, json.loads((run.tmp / "twin.json").read_text()))}
        lost = [n for n, (c, r) in ones.items() if c != 0]
        assert len(lost) == 1, ones
        code, r = ones[lost[0]]
        assert code == 4 and r["fault"] == "transport", r
        assert "direct session" in r["error"] and run.direct[1] in r["error"] and "another process" in r["error"], r
        winner = ones[next(n for n in ones if n not in lost)][1]
        assert winner["status"] == "done" and all(codes[i] == 0 for i in (2, 3, 4)), (winner, codes)
        np.testing.assert_array_equal(np.array(winner["final_state"]), run.reference_states()[1])
        return
    conflicts = [result(run.tmp, i) for i in IDS if result(run.tmp, i)["fault"] == "conflict"]
    assert conflicts, {i: result(run.tmp, i)["status"] for i in IDS}
    assert all(r["culprit"] == 1 and "two processes claim id 1" in r["error"] for r in conflicts), conflicts
    assert any(c != 0 for c in codes.values())


# --------------------------------------------------------------------------- presence


def test_tokens_of_strangers_and_forged_departures_change_nothing(tmp_run):
    run = tmp_run("tokens")
    session = run.attacker()
    try:
        live = session.liveliness()
        strangers = [live.declare_token(keys.alive_key(run.run_id, 9, "deadbeef")),
                     live.declare_token(keys.alive_key(run.run_id, 2, "zz"))]  # another digest
        run.start_all()
        with run.watch() as watch:
            run.wait_under_way(watch)
        for i in IDS:  # declare, then delete, each agent's own token key (the digest is public without TLS)
            live.declare_token(keys.alive_key(run.run_id, i, run.spec.digest)).undeclare()
        codes = run.wait_agents()
        for t in strangers:
            t.undeclare()
    finally:
        session.close()
    assert codes == {i: 0 for i in IDS}, {i: run.procs.log(f"agent-{i}")[-800:] for i in IDS}
    run.assert_identical_to_reference()


NO_ROUTE = "agent {i}: no route to the monitor's telemetry subscriber at step"


@MONITOR_PATH
def test_a_fake_monitor_token_starts_the_run_unwatched_and_a_late_monitor_still_gets_every_row(tmp_run):
    # 20 s at the wall clock's pace: the real monitor, started late (seconds to start on a loaded machine), must
    # still find the run going, or it hears no agent at all and gives up at its barrier
    run = tmp_run("fakemon", t_final="20.0", realtime=1.0, monitor=True)
    session = run.attacker()
    try:
        tok = session.liveliness().declare_token(keys.monitor_key(run.run_id, run.spec.digest))
        for i in IDS:
            run.agent(i)
        for i in IDS:  # their first rows went out while nobody read them (no watch either: it reads telemetry)
            wait_for(lambda i=i: NO_ROUTE.format(i=i) in run.procs.log(f"agent-{i}"),
                     f"agent {i} saying that its rows have no reader", 120, alive=run.procs.procs)
        run.start_monitor()  # the real monitor, late
        codes = run.wait_agents()
        mcode = run.procs.wait("monitor", 60)
        tok.undeclare()
    finally:
        session.close()
    logs = {i: run.procs.log(f"agent-{i}") for i in IDS}
    assert codes == {i: 0 for i in IDS}, {i: text[-800:] for i, text in logs.items()}
    run.assert_identical_to_reference()
    # the token let every agent start, and every agent said that its rows had no reader ...
    for i, text in logs.items():
        assert NO_ROUTE.format(i=i) in text, text[-1500:]
        assert f"agent {i}: the monitor's route is back" in text, text[-1500:]
    # ... and kept them: the late monitor's recording holds every row from step 0 on (TelemetryStream)
    summary = MonitorSummary.read(RunFolder.at(run.tmp).monitor_summary)
    assert mcode == 0 and summary.complete, summary
    assert summary.rows == {str(i): summary.expected_rows for i in IDS}, summary.rows


# --------------------------------------------------------------------------- the monitor's inputs


@MONITOR_PATH
def test_forged_events_and_telemetry_are_refused_counted_and_fail_the_recording(tmp_run):
    run = tmp_run("forgemon", monitor=True)
    run.start_all()
    run.wait_running()
    session = run.attacker()
    try:
        w3, w2 = run.writer(3), run.writer(2)
        events, telemetry = (session.declare_publisher(keys.event_key(run.run_id, 3)),
                             session.declare_publisher(keys.telemetry_key(run.run_id, 2)))
        for pub in (events, telemetry):
            wait_matching(pub, "the monitor's subscriptions")  # every forged message goes out
        events.put(w3.event(EventKind.DONE, 2000, 20.0, "agent 3 done at step 2000"))
        events.put(w3.event(EventKind.FAULT, 100, 1.0, "agent 3 died"))
        h = run.spec.h
        batches = range(300, 2000, 50)
        for k0 in batches:
            rows = list(range(k0, k0 + 50))
            telemetry.put(w2.telemetry(k0, [k * h for k in rows], [9.0] * 50, [9.0] * 50, [0.0] * 50, None, None))
        codes = run.wait_agents()
        mcode = run.procs.wait("monitor", 60)
    finally:
        session.close()
    assert codes == {i: 0 for i in IDS}
    run.assert_identical_to_reference()
    summary = MonitorSummary.read(RunFolder.at(run.tmp).monitor_summary)
    assert summary.rows == {str(i): run.spec.n_steps + 1 for i in IDS}  # every real step, once
    assert summary.rejected.get(str(Reject.INCARNATION), 0) >= 3, summary.rejected
    assert any("telemetry from two incarnations of agent 2" in c for c in summary.conflicts), summary.conflicts
    assert any("events from two incarnations of agent 3" in c for c in summary.conflicts), summary.conflicts
    assert mcode == 1 and not summary.complete, "a recording with forged rows offered is not called complete"
    # each forged message refused for its incarnation, the fault event ("agent 3 died") among them, and nothing else
    assert summary.rejected == {str(Reject.INCARNATION): 2 + len(batches)}, summary.rejected


@MONITOR_PATH
def test_a_monitor_that_rejected_anything_exits_1_and_says_why(tmp_run):
    """By hand, plain TCP: junk and foreign messages on the monitor's keys change no row, and still fail it.

    Every real step arrives once and nothing conflicts (the rows are complete), but someone else spoke on
    the run's keys: the recording is not clean, the monitor exits 1 and its summary and last line say why.
    """
    run = tmp_run("rejectmon", monitor=True)
    run.start_all()
    run.wait_running()
    session = run.attacker()
    try:
        session.put(keys.telemetry_key(run.run_id, 2), os.urandom(64))  # junk
        other = protocol.Writer(protocol.Envelope(run.run_id, "0" * len(run.spec.digest)), protocol.Origin.new(2))
        h = run.spec.h
        session.put(keys.telemetry_key(run.run_id, 2),  # well formed, another scenario's digest
                    other.telemetry(100, [k * h for k in range(100, 110)], [9.0] * 10, [9.0] * 10, [0.0] * 10,
                                    None, None))
        stranger = protocol.Writer(protocol.Envelope("another-run", run.spec.digest), protocol.Origin.new(3))
        session.put(keys.event_key(run.run_id, 3), stranger.event(EventKind.DONE, 10, 0.1, "agent 3 done"))
        codes = run.wait_agents()
        mcode = run.procs.wait("monitor", 60)
    finally:
        session.close()
    assert codes == {i: 0 for i in IDS}
    run.assert_identical_to_reference()
    summary = MonitorSummary.read(RunFolder.at(run.tmp).monitor_summary)
    assert summary.rows == {str(i): run.spec.n_steps + 1 for i in IDS} and summary.complete, summary
    assert summary.rejected == {str(Reject.MALFORMED): 1, str(Reject.DIGEST): 1, str(Reject.RUN): 1}, summary.rejected
    assert not summary.clean and summary.status == "rejected" and not summary.conflicts
    assert mcode == 1, run.procs.log("monitor")[-2000:]
    last = run.procs.log("monitor").strip().splitlines()[-1]
    assert "recording NOT CLEAN: every step is in, but it rejected 3 messages" in last, last
    for reason in (Reject.MALFORMED, Reject.DIGEST, Reject.RUN):
        assert f"1 {reason}" in last, last


@MONITOR_PATH
def test_forged_events_with_a_copied_incarnation_are_a_conflict_named_in_the_summary(tmp_run):
    """The attacker reads agent 3's incarnation from its telemetry (plain TCP) and sends events first, with
    higher numbers: they cannot be told from the real ones when they come, but the real stream that follows
    goes back in its numbers: a conflict, named, and the recording is not clean (the monitor exits 1)."""
    # 20 s of wall time: the forged events must come while agent 3 still has its real DONE to send (at 5 s, a
    # loaded machine let agent 3 finish first, and then nothing follows the forgery to betray it)
    run = tmp_run("copyev", monitor=True, t_final="40.0")
    run.start_all()
    run.wait_running()
    session = run.attacker()
    env = protocol.Envelope(run.run_id, run.spec.digest)
    seen: list[int] = []

    def learn(sample) -> None:
        try:
            b = protocol.decode_telemetry(sample.payload.to_bytes(), env, key_sender=3, m=1,
                                          max_rows=run.spec.telemetry_every)
        except Exception:
            return
        seen.append(b.incarnation)

    sub = session.declare_subscriber(keys.telemetry_key(run.run_id, 3), learn)
    try:
        poll_until(lambda: seen, 60)
        assert seen, "the attacker read agent 3's incarnation on the wire"
        forger = protocol.Writer(env, protocol.Origin(3, seen[0]))
        forger.seq = 1000  # above anything agent 3 itself sends in a run
        events = session.declare_publisher(keys.event_key(run.run_id, 3))
        wait_matching(events, "the monitor's subscription")
        events.put(forger.event(EventKind.FAULT, 100, 1.0, "agent 3 died"))
        events.put(forger.event(EventKind.DONE, 2000, 20.0, "agent 3 done at step 2000"))
        status_then = result(run.tmp, 3)["status"]
        codes = run.wait_agents()
        mcode = run.procs.wait("monitor", 60)
    finally:
        sub.undeclare()
        session.close()
    assert codes == {i: 0 for i in IDS}
    run.assert_identical_to_reference()
    summary = MonitorSummary.read(RunFolder.at(run.tmp).monitor_summary)
    assert summary.rows == {str(i): run.spec.n_steps + 1 for i in IDS}  # every real step, once
    assert status_then == "running", "agent 3 had finished before the forgery went out: the race did not happen"
    out_of_order = [c for c in summary.conflicts if "events of agent 3 out of order" in c]
    assert out_of_order and "agent 3 done at step 2000" in out_of_order[0], summary.conflicts
    assert summary.rejected.get(str(Reject.SEQUENCE), 0) >= 1, summary.rejected
    assert mcode == 1 and not summary.complete and not summary.clean, run.procs.log("monitor")[-2000:]


# --------------------------------------------------------------------------- open membership (plain TCP)


@pytest.fixture
def ring_run(tmp_path):
    """The membership ring (on_departure = "continue", six agents), by hand, routed, at twice the wall clock's
    pace: ``ring_run(run_id)`` starts it."""
    runs = []

    def make(run_id: str, **kw) -> Run:
        runs.append(Run(tmp_path, run_id, scenario=RING, **kw))
        runs[-1].start_all()
        return runs[-1]
    yield make
    for r in runs:
        r.procs.kill_all()


def test_a_forged_drop_of_a_live_agent_is_a_conflict_naming_the_key_it_came_on(ring_run):
    run = ring_run("fdrop")
    session = run.attacker()
    forger = run.writer(2)  # agent 2's key, a random incarnation: what anyone who reads the wire can write
    try:
        with run.watch() as watch:
            run.wait_under_way(watch)
            step = watch.step(1)
        poll_until(lambda: session.put(keys.z_key(run.run_id, 2), forger.member(MemberKind.DROP, step, 1))
                   or run.procs.procs["agent-1"].poll() is not None, 60, period=0.1)
        codes = run.wait_agents()
    finally:
        session.close()
    r1 = result(run.tmp, 1)
    assert codes[1] == 3 and (r1["fault"], r1["culprit"]) == ("conflict", 2), r1  # not "dropped by agent 2"
    assert "two incarnations of agent 2" in r1["error"] and "dropped" not in r1["error"], r1["error"]
    assert r1["conflicts"], r1


def test_a_forged_left_with_a_copied_incarnation_and_a_used_number_is_a_conflict(ring_run):
    run = ring_run("fleft")
    session = run.attacker()
    env = protocol.Envelope(run.run_id, run.spec.digest)
    sent: list[int] = []

    def echo(sample) -> None:  # once: agent 1's own incarnation and the number of a message it just sent
        try:
            msg = protocol.decode_z(sample.payload.to_bytes(), env, key_sender=1, m=1)
        except Exception:
            return
        if not sent and isinstance(msg, protocol.StageMessage) and msg.step >= 200:
            forger = protocol.Writer(env, protocol.Origin(1, msg.incarnation))
            forger.seq = msg.seq
            session.put(keys.z_key(run.run_id, 1), forger.abort(msg.step + 1, protocol.FaultKind.LEFT, None))
            sent.append(msg.seq)

    sub = session.declare_subscriber(keys.z_key(run.run_id, 1), echo)
    try:
        codes = run.wait_agents()
    finally:
        sub.undeclare()
        session.close()
    assert sent, "the attacker saw agent 1's messages"
    named = {i: result(run.tmp, i) for i in (2, 6) if codes[i] != 0}  # agent 1's out-neighbours
    assert named, "a forged 'left' ended agent 1's edges silently"
    for i, r in named.items():
        assert (r["fault"], r["culprit"]) == ("conflict", 1), r
        assert f"sequence number {sent[0]}" in r["error"] and "two processes claim id 1" in r["error"], r["error"]


def test_stage_values_after_the_senders_own_left_are_a_conflict(ring_run):
    """Agent 1 leaves as it should; then stage values with its incarnation (copied from the wire) and newer
    numbers come on its key: one of two writers is not agent 1, and its neighbours say so."""
    run = ring_run("afterleft")
    session = run.attacker()
    env = protocol.Envelope(run.run_id, run.spec.digest)
    last: list[protocol.StageMessage | protocol.AbortMessage] = []

    def learn(sample) -> None:
        try:
            last.append(protocol.decode_z(sample.payload.to_bytes(), env, key_sender=1, m=1))
        except Exception:
            pass

    sub = session.declare_subscriber(keys.z_key(run.run_id, 1), learn)
    try:
        with run.watch() as watch:
            run.wait_under_way(watch)
            os.kill(run.procs.procs["agent-1"].pid, signal.SIGTERM)
            assert run.procs.wait("agent-1", 60) == 0, run.procs.log("agent-1")
        left = [m for m in last if isinstance(m, protocol.AbortMessage) and m.fault == protocol.FaultKind.LEFT]
        assert left, "the attacker saw agent 1's 'left'"
        forger = protocol.Writer(env, protocol.Origin(1, left[0].incarnation))
        forger.seq = max(m.seq for m in last) + 1  # its numbers go on from agent 1's last
        step = left[0].step + 10
        poll_until(lambda: session.put(keys.z_key(run.run_id, 1), forger.stage(step, 0, [100.0]))
                   or all(run.procs.procs[f"agent-{i}"].poll() is not None for i in (2, 6)), 60, period=0.1)
        codes = run.wait_agents(ids=(2, 6))
    finally:
        sub.undeclare()
        session.close()
    for i in (2, 6):  # agent 1's neighbours
        r = result(run.tmp, i)
        assert codes[i] == 3 and (r["fault"], r["culprit"]) == ("conflict", 1), r
        assert f"after it said it leaves at step {left[0].step}" in r["error"], r["error"]


def test_a_rejoin_on_plain_tcp_is_refused_and_the_survivors_keep_their_own_average(ring_run):
    """Agent 1 leaves (SIGTERM, what `consensus leave` sends); a process that is not agent 1 then asks to join
    on its key.  Without TLS nothing proves who it is: the survivors refuse it, count it, offer it nothing."""
    run = ring_run("fake")
    session = run.attacker()
    env = protocol.Envelope(run.run_id, run.spec.digest)
    offers: list[protocol.MemberMessage] = []

    def spy(sample) -> None:
        j = keys.key_agent(str(sample.key_expr))
        try:
            msg = protocol.decode_z(sample.payload.to_bytes(), env, key_sender=j, m=1)
        except Exception:
            return
        if isinstance(msg, protocol.MemberMessage) and msg.kind is MemberKind.OFFER and msg.target == 1:
            offers.append(msg)

    subs = [session.declare_subscriber(keys.z_key(run.run_id, j), spy) for j in (2, 6)]
    fake = run.writer(1)  # a new incarnation on agent 1's key
    try:
        with run.watch() as watch:
            run.wait_under_way(watch)
            os.kill(run.procs.procs["agent-1"].pid, signal.SIGTERM)
            assert run.procs.wait("agent-1", 60) == 0, run.procs.log("agent-1")
            for i in (2, 6):
                watch.wait_event(lambda e, i=i: e.sender == i and e.kind == EventKind.LEFT and e.neighbour == 1,
                                 f"agent {i} saying that agent 1 left", alive=run.alive())

            def refused() -> bool:
                session.put(keys.z_key(run.run_id, 1), fake.member(MemberKind.JOIN, protocol.HELLO_STEP, 1))
                return all(any(e.sender == i and e.kind == EventKind.REJECTED and "rejoin" in e.text
                               for e in watch.events()) for i in (2, 6))
            assert poll_until(refused, 60, period=0.1), [e.text for e in watch.events(EventKind.REJECTED)]
        codes = run.wait_agents(ids=(2, 3, 4, 5, 6))
    finally:
        for sub in subs:
            sub.undeclare()
        session.close()
    assert codes == {i: 0 for i in (2, 3, 4, 5, 6)}, codes
    assert not offers, offers
    survivors = [2, 3, 4, 5, 6]
    for i in (2, 6):
        r = result(run.tmp, i)
        assert r["rejected"].get(str(Reject.REJOIN), 0) >= 1, r["rejected"]
        assert r["membership"]["edges"]["1"][-1][2] is not None and len(r["membership"]["edges"]["1"]) == 1, r
    total = sum(result(run.tmp, i)["final_z"][0] for i in survivors)  # the exact sum: no one else's value got in
    expected = sum(float((np.asarray(run.spec.agent(i).plant.C) @ np.asarray(run.spec.agent(i).x0))[0])
                   for i in survivors)
    assert abs(total - expected) < 1e-12 * len(survivors) * max(1.0, abs(expected)) * 100, (total, expected)


# --------------------------------------------------------------------------- floods and junk


def test_a_flood_of_junk_slows_a_run_but_never_hangs_it(tmp_run):
    run = tmp_run("flood", realtime=4.0)
    run.start_all()
    run.wait_running()
    session = run.attacker()
    junk = os.urandom(64)
    pub = session.heard(keys.z_key(run.run_id, 1))
    t0, sent = time.monotonic(), 0
    try:
        while time.monotonic() - t0 < 1.0 and sent < 300_000:
            pub.put(junk)
            sent += 1
    finally:
        session.close()
    codes = run.wait_agents(timeout=120)  # the guard against a hang
    print(f"{sent} junk messages in {time.monotonic() - t0:.2f} s; exit codes {codes}")
    res = run.results()
    for i in (2, 4):  # agent 1's out-neighbours got the junk
        r = res[i]
        if r["status"] == "done":
            assert r["rejected"].get(str(Reject.MALFORMED), 0) + r["rejected"].get(str(Reject.FLOOD), 0) > 0, r
        else:
            assert keys.z_key(run.run_id, 1) in r["error"] or r["culprit"] in IDS, r
    if all(c == 0 for c in codes.values()):
        run.assert_identical_to_reference()


def test_a_huge_valid_message_is_refused_without_building_it(tmp_run):
    run = tmp_run("huge", realtime=4.0)
    for i in (2, 3, 4):
        run.agent(i)
    session, observer = run.attacker(), client(run.endpoint)
    try:
        run.wait_present(session, (2, 3, 4))  # agent 1's out-neighbours wait for it: the message cannot be late
        import zenoh

        session.heard(keys.z_key(run.run_id, 1), congestion_control=zenoh.CongestionControl.BLOCK).put(
            msgpack.packb(list(range(5_000_000))))
        session.wait_sent(observer)  # routed: 25 MB in fragments have left (direct: the session stays open)
        run.agent(1)
        codes = run.wait_agents()
    finally:
        session.close()
        observer.close()
    assert codes == {i: 0 for i in IDS}
    run.assert_identical_to_reference()
    for i in (2, 4):
        r = result(run.tmp, i)
        assert r["rejected"] == {str(Reject.TOO_LARGE): 1}, r
        assert r["rss_mb"] < 150, r["rss_mb"]


# --------------------------------------------------------------------------- secure mode


@pytest.fixture
def bundle(tmp_path):
    scen = paper_variant(tmp_path / "securerun.toml", t_final="10.0")
    out = tmp_path / "bundle"
    proc = subprocess.run(consensus("secure", "init", str(scen), str(out), "--run-id", "securerun",
                                    "--direct-port", str(free_port_block(len(IDS)))),
                          capture_output=True, text=True, timeout=60)
    assert proc.returncode == 0, proc.stderr
    return out


def test_in_secure_mode_a_stranger_cannot_connect_and_an_agent_cannot_speak_for_another(tmp_run, bundle):
    run = tmp_run("securerun", monitor=True, secure=bundle)
    with pytest.raises(ConnectionError):  # plain TCP to a TLS router, no certificate
        open_session(ZenohOptions(mode="client", connect=(run.endpoint.replace("tls/", "tcp/"),), listen=()))
    run.start_all()
    run.wait_running()
    if run.direct:  # plain TCP to an agent's direct listener, no certificate
        with pytest.raises(ConnectionError):
            open_session(ZenohOptions(mode="peer", connect=(run.direct[2].replace("tls/", "tcp/"),), listen=()),
                         [("connect/timeout_ms", "0"), ("connect/exit_on_failure", "true")])
    session = run.attacker(cert_role="agent-3")  # a real certificate of this run, for agent 3
    watch = run.watch()
    try:
        if run.direct:  # its certificate is good: agent 1's out-neighbours let it link to them directly
            deadline = time.monotonic() + 30
            while not {"agent-2", "agent-4"} <= {ln.auth_identifier for ln in session.direct.info.links()}:
                assert time.monotonic() < deadline, session.direct.info.links()
                time.sleep(0.05)
        forger = run.writer(1)
        live = session.liveliness()
        tokens = [live.declare_token(keys.alive_key(run.run_id, 9, run.spec.digest)),
                  live.declare_token(keys.monitor_key(run.run_id, run.spec.digest))]

        def forge() -> bool:  # step 500's values for agent 1, until every agent has gone past step 500
            for s in range(4):
                session.put(keys.z_key(run.run_id, 1), forger.stage(500, s, [123.0]))
            session.put(keys.telemetry_key(run.run_id, 1), forger.telemetry_hello())
            return all(watch.step(i) > 500 for i in IDS) or any(p.poll() is not None for p in run.alive().values())
        poll_until(forge, 120, period=0.01)
        codes = run.wait_agents()
        mcode = run.procs.wait("monitor", 60)
        for t in tokens:
            t.undeclare()
    finally:
        watch.close()
        session.close()
    assert codes == {i: 0 for i in IDS}, {i: run.procs.log(f"agent-{i}")[-600:] for i in IDS}
    assert mcode == 0
    run.assert_identical_to_reference()
    for i, r in run.results().items():
        assert r["rejected"] == {}, (i, r["rejected"])  # denied by the policies: nothing even arrived
    assert MonitorSummary.read(RunFolder.at(run.tmp).monitor_summary).complete


@pytest.fixture
def ring_bundle(tmp_path):
    out = tmp_path / "ring-bundle"
    proc = subprocess.run(consensus("secure", "init", str(RING), str(out), "--run-id", "securering"),
                          capture_output=True, text=True, timeout=60)
    assert proc.returncode == 0, proc.stderr
    return out


def test_in_secure_mode_a_second_live_session_with_an_agents_certificate_is_a_conflict_naming_it(ring_run,
                                                                                                 ring_bundle):
    """Agent 3's certificate in a second process may put on z/3 (the router cannot tell two sessions of one
    certificate apart), but its neighbours see two incarnations at once on z/3: a conflict naming 3, not a
    drop of agent 2."""
    run = ring_run("securering", secure=ring_bundle)
    session = run.attacker(cert_role="agent-3")
    second = run.writer(3)  # a second incarnation of agent 3, live while the first one steps
    try:
        with run.watch() as watch:
            run.wait_under_way(watch)
            step = watch.step(2)
        poll_until(lambda: session.put(keys.z_key(run.run_id, 3), second.member(MemberKind.DROP, step, 2))
                   or run.procs.procs["agent-2"].poll() is not None, 60, period=0.1)
        codes = run.wait_agents()
    finally:
        session.close()
    r2 = result(run.tmp, 2)
    assert codes[2] == 3 and (r2["fault"], r2["culprit"]) == ("conflict", 3), r2
    assert "two incarnations of agent 3" in r2["error"] and "dropped" not in r2["error"], r2["error"]
