"""Several hosts, tested: a secure run across Linux network namespaces, and cuts of the link between them.

Four namespaces stand for four machines on one switch::

    R  10.77.0.1 (br0)   the router and the monitor (the one-router tests)
    |-- pA <-veth-> A 10.77.0.2 (eth0)   agents 1 and 2
    |-- pB <-veth-> B 10.77.0.3 (eth0)   agents 3 and 4
    `-- pC <-veth-> C 10.77.0.4 (eth0)   (only the three-site test)

The three-site test makes A, B and C three sites, each with its own router
(``consensus secure init --site``), its agents clients of it, the monitor on
site A, eighteen agents on a ring (six per site, so three ring edges cross
sites).  A cut *between two sites* drops every packet between A and B with
nftables inside A (both directions), leaving A-C and B-C up.

The bridge br0 in R is the switch; pA and pB are its ports.  Every interface
is created inside these namespaces (``ip -n NS link add ...``), none in the
host's, so nothing here can touch the host's interfaces or routes and no
packet can leave the namespaces.  The paper's union graph links 1-2-3-4 (and
agent 4 hears agent 1), so the A/B cut severs real edges.

A cut is ``ip -n R link set pB down``: B's cable pulled at the switch.  B's
eth0 loses its carrier; packets either way are dropped, nothing is refused,
so both sides see silence, as with a real cable (this kernel has no netem,
and this needs no nftables).

Every process runs with the run's secure bundle (mutual TLS and the
access-control policy), the router certificate made for the router's address
in R, so the TLS name check is the real one.

What a 20 s cut of B must do: every process stops within the stage timeout
plus a few seconds, and each fault names the side that became unreachable.
Two facts of zenoh 1.10 shaped the runtime's answer (``Agent._router_reachable``
and the abort sent before the grace in ``Agent.await_stage``): a client cut
off from its router still answers a liveliness query from its subscriber's
copy of the others' tokens until its lease expires (about 9 s after the cut),
but such a query then runs to its timeout, while the router's own answer ends
it at once; and two agents waiting on each other's neighbours time out in the
same millisecond, so the one that is committed to stop says so first.

An asynchronous run (``timing = "async"``, five agents, A holding 1 and 2 and B holding 3, 4 and 5)
must instead go on through a 20 s cut of B and reach the exact average after it: a vanished token
is no departure within the silence grace (docs/async.md, "A cut, and the grace").

Needs root and ``ip netns``; without them the tests skip, saying why (one
check per module).
"""
from __future__ import annotations

import json
import math
import os
import re
import shutil
import subprocess
import sys
import time
from collections.abc import Iterator, Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pytest

from agent_runtime.contract.run_folder import RunFolder
from agent_runtime.core.agent_designs import dynamics_of
from agent_runtime.core.network import simulate
from agent_runtime.core.scenario import load_scenario
from tests.procs import (ROOT, Procs, agent_cmd, consensus, endpoint_port, monitor_cmd, paper_ring, paper_variant,
                         poll_until, result, router_cmd, wait_for, wait_listening, wait_running)

pytestmark = [pytest.mark.processes, pytest.mark.timeout(150)]

ADDR = {"R": "10.77.0.1", "A": "10.77.0.2", "B": "10.77.0.3", "C": "10.77.0.4"}
PREFIX = 24
PORT = {"A": "pA", "B": "pB", "C": "pC"}  # the switch port in R of each side
ENDPOINT = f"tls/{ADDR['R']}:7447"
SIDE = {1: "A", 2: "A", 3: "B", 4: "B"}
STAGE_TIMEOUT = 5.0  # the runtime's default, passed explicitly so the bound below stays true
BLIP = 2.0  # s the cable is out in the short cut: the experiment's length (shorter than the stage timeout)
NS_PREFIX = "cns"    # namespace names: cns<pid of the pytest process>-<R|A|B>


def ip(*args: str, check: bool = True) -> subprocess.CompletedProcess:
    proc = subprocess.run(["ip", *args], capture_output=True, text=True, timeout=30, check=False)
    if check and proc.returncode != 0:
        raise RuntimeError(f"`ip {' '.join(args)}` failed (exit {proc.returncode}): {proc.stderr.strip()}")
    return proc


NFT_TABLE = "cnscut"


def nft(ns: str, *args: str, stdin: str | None = None, check: bool = True) -> subprocess.CompletedProcess:
    proc = subprocess.run(["ip", "netns", "exec", ns, "nft", *args], input=stdin, capture_output=True, text=True,
                          timeout=30, check=False)
    if check and proc.returncode != 0:
        raise RuntimeError(f"`nft {' '.join(args)}` in {ns} failed (exit {proc.returncode}): {proc.stderr.strip()}")
    return proc


def _netns_names() -> list[str]:
    return [line.split()[0] for line in ip("netns", "list").stdout.splitlines() if line.strip()]


def _kill_inside(ns: str) -> None:
    """SIGKILL every process left in one of our namespaces (only ours are there)."""
    for pid in ip("netns", "pids", ns, check=False).stdout.split():
        try:
            os.kill(int(pid), 9)
        except (ProcessLookupError, ValueError):
            pass


def _remove(names: Sequence[str]) -> None:
    """Kill what runs inside, then delete: deleting a namespace destroys its veth ends and the bridge."""
    for ns in names:
        _kill_inside(ns)
    for ns in names:  # a killed process may hold the namespace for a moment
        poll_until(lambda ns=ns: ns not in _netns_names() or ip("netns", "del", ns, check=False).returncode == 0,
                   5.0, period=0.1)


def _stale_namespaces() -> list[str]:
    """Namespaces of an earlier session of these tests whose pytest process no longer exists."""
    stale = []
    for ns in _netns_names():
        m = re.fullmatch(rf"{NS_PREFIX}(\d+)-[RABC]", ns)
        if m and not Path(f"/proc/{m.group(1)}").exists():
            stale.append(ns)
    return stale


@dataclass(frozen=True)
class Fabric:
    """The three namespaces and the switch between them."""

    names: dict[str, str]  # "R" | "A" | "B" -> the namespace's name

    def cut(self, side: str) -> None:
        ip("-n", self.names["R"], "link", "set", PORT[side], "down")

    def restore(self, side: str) -> None:
        ip("-n", self.names["R"], "link", "set", PORT[side], "up")

    def cut_for(self, side: str, seconds: float) -> None:
        """The cable of ``side`` out for ``seconds`` (the length of the cut, not a wait for anything), then back."""
        self.cut(side)
        try:
            assert not self.is_up(side)
            time.sleep(seconds)
        finally:
            self.restore(side)

    def cut_between(self, side: str, other: str) -> None:
        """Drop every packet between two sites, both ways, with nftables inside ``side`` (the rest stays up)."""
        rules = (f"table inet {NFT_TABLE} {{\n"
                 f"  chain i {{ type filter hook input priority 0; ip saddr {ADDR[other]} drop; }}\n"
                 f"  chain o {{ type filter hook output priority 0; ip daddr {ADDR[other]} drop; }}\n}}\n")
        nft(self.names[side], "-f", "-", stdin=rules)

    def uncut(self, side: str) -> None:
        nft(self.names[side], "delete", "table", "inet", NFT_TABLE, check=False)

    def is_cut(self, side: str) -> bool:
        return nft(self.names[side], "list", "tables", check=False).stdout.find(NFT_TABLE) >= 0

    def is_up(self, side: str) -> bool:
        return ",UP" in ip("-n", self.names["R"], "-o", "link", "show", PORT[side]).stdout.split(">")[0]

    def inside(self, ns: str, argv: list[str]) -> list[str]:
        """``argv`` (a ``consensus`` command line) run inside namespace ns, importing this checkout."""
        path = os.pathsep.join(p for p in (str(ROOT), os.environ.get("PYTHONPATH")) if p)
        return ["ip", "netns", "exec", self.names[ns], "env", f"PYTHONPATH={path}", *argv]

    def kill_everything(self) -> None:
        for ns in self.names.values():
            _kill_inside(ns)


def _why_no_netns() -> str | None:
    if sys.platform != "linux":
        return f"network namespaces are Linux only (this is {sys.platform})"
    if os.geteuid() != 0:
        return "creating network namespaces needs root (euid is not 0)"
    missing = [c for c in ("ip", "ss") if shutil.which(c) is None]
    if missing:
        return f"the commands {missing} (iproute2) are not installed"
    probe = f"{NS_PREFIX}{os.getpid()}-probe"
    made = ip("netns", "add", probe, check=False)
    if made.returncode != 0:
        return f"`ip netns add` does not work here: {made.stderr.strip()}"
    ip("netns", "del", probe, check=False)
    return None


def _build(names: dict[str, str]) -> None:
    r = names["R"]
    for ns in names.values():
        ip("netns", "add", ns)
        ip("-n", ns, "link", "set", "lo", "up")
    ip("-n", r, "link", "add", "br0", "type", "bridge")
    ip("-n", r, "addr", "add", f"{ADDR['R']}/{PREFIX}", "dev", "br0")
    ip("-n", r, "link", "set", "br0", "up")
    for side, ns in ((k, v) for k, v in names.items() if k != "R"):
        # both ends are born inside the namespaces: the host's namespace never holds one
        ip("-n", r, "link", "add", PORT[side], "type", "veth", "peer", "name", "eth0", "netns", ns)
        ip("-n", r, "link", "set", PORT[side], "master", "br0")
        ip("-n", r, "link", "set", PORT[side], "up")
        ip("-n", ns, "addr", "add", f"{ADDR[side]}/{PREFIX}", "dev", "eth0")
        ip("-n", ns, "link", "set", "eth0", "up")


def _reach(fabric: Fabric, src: str, dst: str, timeout: float = 10.0) -> None:
    """A TCP connection from namespace src to a listener in dst: the fabric carries traffic."""
    serve = (f"import socket; s = socket.socket(); s.bind(({ADDR[dst]!r}, 0)); s.listen(); "
             f"print(s.getsockname()[1], flush=True); s.settimeout({timeout}); s.accept()")
    listener = subprocess.Popen(["ip", "netns", "exec", fabric.names[dst], sys.executable, "-c", serve],
                                stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    try:
        port = listener.stdout.readline().strip()
        assert port.isdigit(), f"no listener in {dst}: {listener.stderr.read() if listener.poll() is not None else ''}"
        client = subprocess.run(
            ["ip", "netns", "exec", fabric.names[src], sys.executable, "-c",
             f"import socket; socket.create_connection(({ADDR[dst]!r}, {port}), timeout={timeout}).close()"],
            capture_output=True, text=True, timeout=timeout + 10, check=False)
        assert client.returncode == 0, f"namespace {src} cannot reach {dst} at {ADDR[dst]}: {client.stderr}"
    finally:
        listener.kill()
        listener.wait()


@pytest.fixture(scope="module")
def fabric(request) -> Iterator[Fabric]:
    why = _why_no_netns()
    if why:
        pytest.skip(why)
    _remove(_stale_namespaces())
    names = {k: f"{NS_PREFIX}{os.getpid()}-{k}" for k in ("R", "A", "B", "C")}
    request.addfinalizer(lambda: _remove(list(names.values())))  # before building: a half-built fabric goes too
    _build(names)
    fab = Fabric(names)
    _reach(fab, "A", "R")
    _reach(fab, "B", "R")
    _reach(fab, "C", "A")
    yield fab


@pytest.fixture
def procs(fabric, tmp_path) -> Iterator[Procs]:
    """Processes of one test; afterwards none is left and both cables are back in."""
    p = Procs(tmp_path)
    try:
        yield p
    finally:
        try:
            p.kill_all()
        finally:
            fabric.kill_everything()  # children of our processes (design workers) too
            for side in PORT:
                fabric.restore(side)
                fabric.uncut(side)


def start_run(fabric: Fabric, procs: Procs, folder: Path, scenario: Path, run_id: str,
              sides: dict[int, str] = SIDE, steps_logs: bool = False, **agent_options) -> None:
    """A secure bundle for the router's address in R, then router and monitor in R, agents on their sides
    (``steps_logs``: timing async, each agent writes its step log where ``RunFolder.at(folder)`` reads it)."""
    bundle = folder / "bundle"
    made = subprocess.run(consensus("secure", "init", str(scenario), str(bundle), "--run-id", run_id,
                                    "--host", ADDR["R"]), capture_output=True, text=True, timeout=120, check=False)
    assert made.returncode == 0, made.stderr
    router = procs.start("router", fabric.inside("R", router_cmd(ENDPOINT, "--secure", str(bundle))))
    # read in R's namespace through the router's /proc entry: the port listens there, held by the router
    wait_listening(endpoint_port(ENDPOINT), router, "router", lambda: procs.log("router"), timeout=30)
    procs.start("monitor", fabric.inside("R", monitor_cmd(scenario, run_id, ENDPOINT, "run.rrd", secure=str(bundle))))
    for i, side in sides.items():
        steps = RunFolder.at(folder).async_log(i).name if steps_logs else None
        procs.start(f"agent-{i}", fabric.inside(side, agent_cmd(scenario, i, run_id, ENDPOINT, secure=str(bundle),
                                                                steps_log=steps, **agent_options)))


def wait_started(procs: Procs, folder: Path) -> None:
    """Until every agent has passed the start barrier (its result file says so): a cut now falls inside the run."""
    wait_running(folder, SIDE, timeout=90, alive=procs.procs, log=lambda i: procs.log(f"agent-{i}"))


def assert_bit_identical(procs: Procs, folder: Path, scenario: Path) -> None:
    spec = load_scenario(scenario)
    ref = simulate(spec, dynamics_of(spec))
    for i in spec.ids:
        r = result(folder, i)
        assert r["status"] == "done", (i, r, procs.log(f"agent-{i}"))
        np.testing.assert_array_equal(np.array(r["final_state"]), ref.states[i][-1], err_msg=f"agent {i}")
    s = json.loads(RunFolder.at(folder).monitor_summary.read_text())
    assert s["status"] == "complete" and s["complete"], s
    assert all(n == spec.n_steps + 1 for n in s["rows"].values()), s["rows"]


def test_secure_run_across_namespaces_is_bit_identical(fabric, procs, tmp_path):
    scen = paper_variant(tmp_path / "short.toml", t_final="4.0")
    start_run(fabric, procs, tmp_path, scen, "netns-ok", stage_timeout=STAGE_TIMEOUT)
    for i in SIDE:
        assert procs.wait(f"agent-{i}", 120) == 0, procs.log(f"agent-{i}")
    assert procs.wait("monitor", 60) == 0, procs.log("monitor")
    assert_bit_identical(procs, tmp_path, scen)


def test_two_second_cut_mid_run_is_survived_bit_identical(fabric, procs, tmp_path):
    scen = paper_variant(tmp_path / "mid.toml", t_final="12.0")
    # 12 s of simulated time at 3x the wall clock: a 4 s window for the cut
    start_run(fabric, procs, tmp_path, scen, "netns-blip", stage_timeout=STAGE_TIMEOUT, realtime=3.0)
    wait_started(procs, tmp_path)
    fabric.cut_for("B", BLIP)
    still = [n for n in ("agent-1", "agent-2", "agent-3", "agent-4") if procs.procs[n].poll() is None]
    assert len(still) == 4, f"the cut did not fall inside the run: only {still} were still running"
    for i in SIDE:
        assert procs.wait(f"agent-{i}", 90) == 0, procs.log(f"agent-{i}")
    assert procs.wait("monitor", 60) == 0, procs.log("monitor")
    assert_bit_identical(procs, tmp_path, scen)


class WrongCulprit(AssertionError):
    """A process blamed the wrong side of the cut (the numbers and the exits were right)."""


def _blame_problems(results: dict[int, dict]) -> list[str]:
    """Every agent whose fault does not name the side that became unreachable."""
    problems = []
    for i in (3, 4):  # cut off: they say so, or were stopped by the other B agent that said so
        r = results[i]
        if not ((r["fault"] == "transport" and r["culprit"] is None and "cut off" in (r["error"] or ""))
                or (r["fault"] == "aborted" and r["culprit"] in (3, 4))):
            problems.append(f"agent {i} (cut off in B) says fault {r['fault']!r}, culprit {r['culprit']}: "
                            f"{r['error']}")
    for i in (1, 2):  # still connected: a B agent went silent or died, or an A agent stopped because of one
        r = results[i]
        named_b = r["culprit"] in (3, 4) and r["fault"] in ("silent", "died", "aborted")
        via_a = r["fault"] == "aborted" and re.search(r"because of agent [34]\b", r["error"] or "") is not None
        if not (named_b or via_a):
            problems.append(f"agent {i} (in A) says fault {r['fault']!r}, culprit {r['culprit']}: {r['error']}")
    return problems


def test_long_cut_of_namespace_b_stops_everyone_naming_the_cut(fabric, procs, tmp_path):
    cut_length = 20.0
    bound = STAGE_TIMEOUT + 15.0  # a guard against a hang, not a timing claim
    scen = paper_variant(tmp_path / "long.toml", t_final="30.0")
    start_run(fabric, procs, tmp_path, scen, "netns-cut", stage_timeout=STAGE_TIMEOUT, realtime=2.0)
    wait_started(procs, tmp_path)
    watched = ["agent-1", "agent-2", "agent-3", "agent-4", "monitor"]
    fabric.cut("B")
    cut = time.monotonic()
    exited: dict[str, float] = {}

    def all_exited() -> bool:  # each exit noted with its time since the cut
        for n in watched:
            if n not in exited and procs.procs[n].poll() is not None:
                exited[n] = time.monotonic() - cut
        return len(exited) == len(watched)
    try:
        poll_until(all_exited, cut_length)  # the cable stays out cut_length s, or until every process is gone
    finally:
        fabric.restore("B")
    restored = time.monotonic() - cut
    for n in watched:  # stragglers: how long they take once the cable is back (for the report)
        if n not in exited:
            try:
                procs.procs[n].wait(timeout=15)
            except subprocess.TimeoutExpired:
                pass
            if procs.procs[n].poll() is not None:
                exited[n] = time.monotonic() - cut
    print(f"seconds from the cut of B to each exit (cable back at {restored:.1f} s): "
          + ", ".join(f"{n} {exited[n]:.1f}" if n in exited else f"{n} still running" for n in watched))
    for n in watched:
        assert n in exited and exited[n] <= bound, (
            f"{n} exited {exited.get(n, 'never')} s after the cut (bound {bound:g} s):\n{procs.log(n)}")
    results = {i: result(tmp_path, i) for i in SIDE}
    for i, r in results.items():
        print(f"agent {i} ({SIDE[i]}): exit {procs.procs[f'agent-{i}'].returncode}, fault {r['fault']}, "
              f"culprit {r['culprit']}: {r['error']}")
        assert procs.procs[f"agent-{i}"].returncode == 3 and r["status"] == "fault", (r, procs.log(f"agent-{i}"))
    summary = json.loads(RunFolder.at(tmp_path).monitor_summary.read_text())
    assert summary["status"] == "incomplete" and not summary["complete"], summary
    problems = _blame_problems(results)
    if problems:
        raise WrongCulprit("the faults do not name the side of the cut:\n  " + "\n  ".join(problems))


# --------------------------------------------------------------------------- timing async through a 20 s cut

ASYNC_SIDE = {1: "A", 2: "A", 3: "B", 4: "B", 5: "B"}  # async-small's edges 1-5, 2-3 and 2-4 cross the cut
ASYNC_CUT = 20.0  # s the cable of B is out: longer than the zenoh lease (about 10 s), so every token vanishes
#: the run's horizon at the wall clock's pace: the cut starts after t = 3 s and ends by about t = 25 s; from
#: there the simulator re-converges to |e| ~ 1e-9 in about 20 s, and 50 s leaves room for a loaded machine
ASYNC_T_FINAL = "50.0"
#: what a message put under another agent's key, or under a key of another type, is refused as
MISROUTED = {"sender does not match the key", "unexpected message type", "malformed"}


@pytest.mark.timeout(400)
def test_an_async_run_survives_a_20_s_cut_and_reaches_the_exact_average(fabric, procs, tmp_path):
    from agent_runtime.contract.protocol import AgentResult
    from agent_runtime.launch.async_checks import async_checks, async_targets
    from tests.test_async_processes import SMALL, _steps_logged, independent_target

    scen = tmp_path / "async-cut.toml"
    scen.write_text(SMALL.read_text().replace("t_final = 16.0", f"t_final = {ASYNC_T_FINAL}", 1))
    spec = load_scenario(scen)
    assert spec.is_async and spec.t_final == float(ASYNC_T_FINAL) and not spec.open_membership  # a departure stops
    folder = RunFolder.at(tmp_path)
    start_run(fabric, procs, tmp_path, scen, "netns-async", sides=ASYNC_SIDE, steps_logs=True, realtime=1.0)
    # the cut falls inside the run: every agent has logged its steps to t = 3 s (a file, not a time)
    wait_for(lambda: all(_steps_logged(folder, i) * spec.h_of(i) >= 3.0 for i in ASYNC_SIDE), "every agent at t = 3 s",
             120, alive=procs.procs)
    fabric.cut_for("B", ASYNC_CUT)
    stopped = {i: procs.procs[f"agent-{i}"].poll() for i in ASYNC_SIDE}
    stopped = {i: code for i, code in stopped.items() if code is not None}
    assert not stopped, "agents stopped during the cut (exit codes " + ", ".join(
        f"agent {i}: {code}" for i, code in stopped.items()) + "):\n" + "\n".join(
        f"--- agent {i}, the end of its log:\n" + "\n".join(procs.log(f"agent-{i}").splitlines()[-25:])
        for i in stopped) + "\n--- monitor:\n" + "\n".join(procs.log("monitor").splitlines()[-15:]) \
        + "\n--- router:\n" + "\n".join(procs.log("router").splitlines()[-15:])
    for i in ASYNC_SIDE:
        assert procs.wait(f"agent-{i}", 150) == 0, procs.log(f"agent-{i}")
    monitor_exit = procs.wait("monitor", 60)

    target, w, y0 = independent_target(scen)
    results = {i: result(tmp_path, i) for i in ASYNC_SIDE}
    for i, r in results.items():
        a = r["asynchronous"]
        assert r["status"] == "done" and a["dropped"] == [], (i, r)
        assert abs(r["final_y"][0] - target) <= 1e-6, f"agent {i}: y(T) = {r['final_y']}, target {target}"
        assert a["flushed"] and a["unflushed"] == {}, (i, a)
        assert r["conflicts"] == [], (i, r)
        assert set(r["rejected"]) <= MISROUTED, (i, r["rejected"])  # a key's refusals only (below)
        # the silence it saw: a neighbour across the cut unheard for the whole cut at least, whose token
        # vanished (the cut outlasts the lease) and came back within the grace
        silence = a["silence"]
        print(f"agent {i} ({ASYNC_SIDE[i]}): silence {silence}")
        assert silence["longest_s"] >= ASYNC_CUT and silence["came_back"] >= 1 and silence["pending"] == [], (i, a)
        assert silence["token_losses"] >= 1 and silence["grace_s"] > ASYNC_CUT
    start = math.fsum(w[i] * y0[i] for i in w)
    end = math.fsum(w[i] * results[i]["final_z"][0] for i in w)
    assert abs(end - start) / math.fsum(abs(w[i] * y0[i]) for i in w) <= 1e-12
    # the launcher's own checks of an async run: FLOWS (target, drift, flush) and REPLAY (bit for bit)
    agent_results = {i: AgentResult.read(folder.agent_result(i)) for i in ASYNC_SIDE}
    checks = async_checks(spec, folder, agent_results, async_targets(spec, agent_results))
    assert [c.kind for c in checks] == ["flows", "replay"]
    for c in checks:
        assert c.passed, (c.kind, c.failures, c.shown)
    assert checks[1].figures["identical"] and checks[1].figures["torn"] == []
    s = json.loads(folder.monitor_summary.read_text())
    rows = {int(i): n for i, n in s["rows"].items()}
    short = {i: f"{rows.get(i, 0)} of {spec.n_steps_of(i) + 1}" for i in ASYNC_SIDE if rows.get(i) != spec.n_steps_of(i) + 1}
    refused = {f"agent {i}": r["rejected"] for i, r in results.items() if r["rejected"]}
    if s["rejected"]:
        refused["monitor"] = s["rejected"]
    assert all(set(n) <= MISROUTED for n in refused.values()), refused  # a key's refusals only (below)
    # the monitor exits 1 when it refused something itself (its recording is then not clean), else 0
    assert monitor_exit == (1 if s["rejected"] else 0), (s["rejected"], procs.log("monitor"))
    if not s["rejected"]:  # nothing misrouted reached the monitor: every row of every agent, the cut's resent
        assert s["complete"] and short == {} and s["status"] == "complete", (short, s)
    if refused:  # the numbers are right (above); what remains is zenoh's, not ours: said, not hidden
        # a misrouted telemetry batch is refused, so rows may be missing even after the resends: said too
        pytest.xfail(f"zenoh 1.10 over TLS put messages under other keys after the clients reconnected; refused at "
                     f"the boundary: {refused}; rows missing at the monitor: {short or 'none'} (docs/async.md)")


# --------------------------------------------------------------------------- three sites, a router each

SITES = {"A": range(1, 7), "B": range(7, 13), "C": range(13, 19)}  # eighteen agents on a ring, six per site
def start_sites(fabric: Fabric, procs: Procs, folder: Path, scenario: Path, run_id: str, *agent_extra: str) -> Path:
    """A bundle with one router per site (A, B, C), each router in its namespace, the agents on their sites."""
    bundle = folder / "bundle"
    sites = [f"--site=site{k}={ADDR[k]}:{ids[0]}-{ids[-1]}" for k, ids in SITES.items()]
    made = subprocess.run(consensus("secure", "init", str(scenario), str(bundle), "--run-id", run_id, *sites),
                          capture_output=True, text=True, timeout=120, check=False)
    assert made.returncode == 0, made.stderr
    for k in SITES:
        procs.start(f"router-{k}", fabric.inside(k, consensus("router", "--secure", str(bundle), "--site", f"site{k}")))
    for k in SITES:
        wait_site_listening(fabric, procs, k)
    procs.start("monitor", fabric.inside("A", consensus("monitor", str(scenario), "--run-id", run_id, "--secure",
                                                        str(bundle), "--out", "run.rrd", "--summary", "monitor.json",
                                                        "--barrier-timeout", "120")))
    cache = folder / "designs"
    cache.mkdir()
    for k, ids in SITES.items():
        for i in ids:
            procs.start(f"agent-{i}", fabric.inside(k, consensus(
                "agent", str(scenario), "--id", str(i), "--run-id", run_id, "--secure", str(bundle),
                "--result", f"agent-{i}.json", "--design-cache", str(cache), "--barrier-timeout", "120",
                *agent_extra)))
    return bundle


def wait_site_listening(fabric: Fabric, procs: Procs, site: str, timeout: float = 30.0) -> None:
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        ss = subprocess.run(["ip", "netns", "exec", fabric.names[site], "ss", "-Hltn", "sport = :7447"],
                            capture_output=True, text=True, timeout=10, check=False)
        if ss.stdout.strip():
            return
        assert procs.procs[f"router-{site}"].poll() is None, f"router {site} exited:\n{procs.log(f'router-{site}')}"
        time.sleep(0.1)
    raise AssertionError(f"the router of site {site} never listened:\n{procs.log(f'router-{site}')}")


@pytest.mark.timeout(600)
@pytest.mark.parametrize("links", ["routed", "direct"])
def test_three_sites_of_six_agents_run_bit_identical_through_a_cut_between_two_sites(fabric, procs, tmp_path, links):
    if shutil.which("nft") is None:
        pytest.skip("nftables (nft) is not installed: the cut between two sites drops packets with it")
    n = sum(len(ids) for ids in SITES.values())
    scen = paper_ring(tmp_path / "ring.toml", n, t_final=12.0)
    # 12 s of simulated time at 2x the wall clock: at least 6 s of run, room for the cut
    start_sites(fabric, procs, tmp_path, scen, "sites", "--links", links, "--stage-timeout", "10",
                "--realtime-factor", "2")
    # every agent past the start barrier (its result file says so): the cut falls inside the run
    wait_running(tmp_path, range(1, n + 1), timeout=180, alive=procs.procs, log=lambda i: procs.log(f"agent-{i}"))
    fabric.cut_between("A", "B")
    try:
        assert fabric.is_cut("A")
        time.sleep(2.0)
    finally:
        fabric.uncut("A")
    still = [i for i in range(1, n + 1) if procs.procs[f"agent-{i}"].poll() is None]
    assert len(still) == n, f"the cut did not fall inside the run: only agents {still} were still running"
    for i in range(1, n + 1):
        assert procs.wait(f"agent-{i}", 180) == 0, procs.log(f"agent-{i}")
    assert procs.wait("monitor", 90) == 0, procs.log("monitor")
    assert_bit_identical(procs, tmp_path, scen)
    for k, ids in SITES.items():  # every agent was a client of its own site's router only
        for i in ids:
            links_of = result(tmp_path, i)["links"]
            assert links_of["router"] == [f"router-site{k}"], (i, links_of)
            if links == "direct":  # and linked directly to its two ring neighbours, across sites too
                ring = {(i - 2) % n + 1, i % n + 1}
                assert links_of["direct"] == sorted(f"agent-{j}" for j in ring), (i, links_of)
