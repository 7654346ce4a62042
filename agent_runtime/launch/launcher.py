"""``consensus run``: one process per agent plus the monitor, progress, a verdict, Ctrl-C.

The launcher is a convenience over what a user can do by hand in separate
terminals (see the README): it opens a Zenoh router in its own process
(unless ``--connect`` names one), creates the run's secure bundle (a CA and
one certificate per process, mutual TLS and a default-deny access-control
policy: ``security.py``; ``--insecure`` for plain TCP), starts the monitor
and the agents as child processes pointed at the router, shows progress,
and prints a summary whose verdict is the exit code (``verdict.py`` computes
every check once; ``ExitCode`` names the codes):

* 0  every agent finished, the numbers equal the in-process reference, the
     invariant sum kept within its tolerance, nothing was rejected or
     conflicting, and the recording holds every step exactly once;
* 1  any of that failed (the summary says which, under ``FAILED``);
* 130 interrupted (the partial recording is kept and named).

Every file it writes is named by the run's ``RunFolder``.

Children are killed with the launcher (PR_SET_PDEATHSIG) and stopped with
SIGTERM, then SIGKILL, on Ctrl-C: no orphan survives.
"""
from __future__ import annotations

import logging
import os
import secrets
import signal
import subprocess
import sys
import threading
import time
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path

from agent_runtime.contract import keys, protocol
from agent_runtime.contract.exit_codes import ExitCode
from agent_runtime.contract.presence import Presence
from agent_runtime.contract.protocol import MonitorStatus, MonitorSummary
from agent_runtime.contract.run_folder import AgentProcesses, RunFolder, ViewerReady
from agent_runtime.contract.run_options import (DEFAULT_AGENT_MODE, DEFAULT_START, DIRECT, ROUTED, RunOptions,
                                                agent_argv, consensus_argv, designs_ahead_argv, monitor_argv)
from agent_runtime.contract.zenoh_options import ZenohOptions
from agent_runtime.core.errors import ConsensusError
from agent_runtime.core.scenario import ScenarioSpec
from agent_runtime.launch.forks import ForkServer
from agent_runtime.launch.verdict import Verdict, judge, read_run
from agent_runtime.system.files import write_json_atomic
from agent_runtime.system.processes import (die_with_parent, free_listen_ports, free_port, stop_process_groups,
                                            wait_listening)
from agent_runtime.transport.zenoh_session import open_session, router_capacity

log = logging.getLogger("consensus.run")

MONITOR_GRACE = 30.0  # s the monitor may take to close its recording after the agents left
STOP_GRACE = 3.0  # s a child may take to close its files after SIGTERM before SIGKILL
MONITOR_READY_TIMEOUT = 90.0  # s the monitor may take to attach its live viewers (a spawned viewer starts slowly)
#: s past the stage timeout, after the first agent failed, before the launcher stops the rest: each of them
#: notices within the stage timeout and stops by itself, then needs a moment to send its abort and write its result
FAULT_SETTLE = 3.0
#: agents between their start and the start barrier at once; the next starts when one of them is there.  At 256
#: agents started together on two cores the router's TLS handshakes fell behind the clients' connect timeout
#: (each got a sliver of CPU); a bounded number starting at once are each quick.
START_AT_ONCE = max(16, 8 * (os.cpu_count() or 1))
#: a run of this many agents or more gets LARGE_LEASE (ms) as the zenoh lease of every link to a router, unless
#: ``--zenoh-cfg transport/link/tx/lease=...`` says otherwise: at 256 agents on two cores (load 50-180) a router
#: starved of CPU missed the default 10 s lease of some agents' links, closed them, and their tokens and last
#: telemetry batches were lost (20-70 of 256 agents incomplete in every run); with 30 s, complete
LARGE_RUN, LARGE_LEASE = 64, 30000
LEASE_KEY = "transport/link/tx/lease"
#: s the launcher waits for a router it started to listen before it dials it anyway (the dial then says what is wrong)
ROUTER_LISTEN_TIMEOUT = 30.0
#: s the launcher waits for the sites' routers to link to each other (they dial again within 1 s: DIAL_RETRY)
ROUTER_LINK_TIMEOUT = 30.0


@dataclass(frozen=True)
class LaunchOptions:
    """What ``consensus run`` adds to the run's shared options."""

    run: RunOptions
    folder: RunFolder
    rrd: str | None = None
    viewer_args: tuple[str, ...] = ()
    own_router: bool = True  # False: the agents join the router named by run.zenoh (--connect)
    agent_mode: str = DEFAULT_AGENT_MODE
    insecure: bool = False
    check_reference: bool = True
    progress: bool = True
    extra_agent_args: dict[int, tuple[str, ...]] = field(default_factory=dict)
    live_viewers: bool = False  # agents start once the monitor's live viewers took the recording (its ready file)
    start: str = DEFAULT_START  # "fork": agents forked by one fork server (launch/forks.py); "exec": one exec each
    #: routers, one per site on loopback, linked to each other (the agents split in id order, each a client of its
    #: site's router, the monitor and the launcher on the first): a layout of several sites rehearsed on one machine
    sites: int = 1


@dataclass(frozen=True)
class Launched:
    """How a launch ended: its exit code and, unless it was interrupted, its verdict."""

    exit_code: ExitCode
    verdict: Verdict | None


def large_run_zenoh(zenoh: ZenohOptions, n_agents: int) -> ZenohOptions:
    """The sessions' options for a run of ``n_agents`` on one machine: LARGE_LEASE from LARGE_RUN agents on,
    unless the lease was given (then, and below LARGE_RUN, ``zenoh`` itself)."""
    if n_agents < LARGE_RUN or any(key == LEASE_KEY for key, _ in zenoh.settings):
        return zenoh
    return zenoh.override(settings=((LEASE_KEY, str(LARGE_LEASE)), *zenoh.settings))


def new_run_id(name: str) -> str:
    return f"{keys.run_id_from(name)}-{time.strftime('%Y%m%d-%H%M%S')}-{secrets.token_hex(2)}"


def spawn(cmd: Sequence[str], log_path: Path) -> subprocess.Popen:
    """A child in a session of its own (the terminal's Ctrl-C reaches only the launcher), logging to a file."""
    with open(log_path, "wb") as logf:
        return subprocess.Popen(list(cmd), stdout=logf, stderr=subprocess.STDOUT, stdin=subprocess.DEVNULL,
                                preexec_fn=die_with_parent, start_new_session=True)


def stop_all(procs: dict, grace: float = STOP_GRACE) -> None:
    """SIGTERM every child still running (each leads its own process group), SIGKILL what is left after ``grace``."""
    stop_process_groups(procs.values(), grace)


class Progress:
    """What the launcher shows while a run goes: phase, who is missing, rate, ETA.

    Fed by the launcher's own session: the agents' liveliness tokens, read
    by a ``Presence`` (an agent's ``alive`` token appears once its design is
    done and it waits at the barrier; ``ready`` once its routes work) and the
    headers of their telemetry batches.
    """

    def __init__(self, session, spec: ScenarioSpec, env: protocol.Envelope, telemetry: bool) -> None:
        import zenoh

        self.spec = spec
        self.total = spec.n_steps + 1
        self.presence = Presence(spec.ids, env.digest)
        self._lock = threading.Lock()  # tokens change on Zenoh's thread while line() reads them
        self.rows = {i: 0 for i in spec.ids}
        self.started_at: float | None = None
        ids = frozenset(spec.ids)
        m, every = spec.agents[0].plant.m, spec.telemetry_every

        def on_token(sample) -> None:
            tok = keys.parse_token(str(sample.key_expr), env.run)
            if tok is not None:
                with self._lock:
                    self.presence.update(tok, sample.kind == zenoh.SampleKind.PUT)

        def on_telemetry(sample) -> None:
            j = keys.key_agent(str(sample.key_expr))
            if j not in ids:
                return
            try:
                b = protocol.decode_telemetry(sample.payload.to_bytes(), env, key_sender=j, m=m, max_rows=every)
            except Exception:
                return  # the monitor counts and reports bad telemetry; progress only shows
            if not b.is_hello:
                if self.started_at is None:
                    self.started_at = time.monotonic()
                self.rows[j] = max(self.rows[j], b.k0 + b.rows)

        self.subs = [session.liveliness().declare_subscriber(keys.tokens_all(env.run), on_token, history=True)]
        if telemetry:
            self.subs.append(session.declare_subscriber(keys.telemetry_all(env.run), on_telemetry))

    def line(self) -> str:
        n = len(self.spec.ids)
        done = min(self.rows.values())
        with self._lock:
            alive, ready = set(self.presence.alive), set(self.presence.ready)
        if done == 0 and len(ready) < n:
            if len(alive) < n:
                missing = sorted(set(self.spec.ids) - alive)
                return (f"  designing / connecting: {len(alive)}/{n} agents at the start barrier"
                        f" (waiting for agents {protocol.ids_text(missing)})")
            not_yet = sorted(set(self.spec.ids) - ready)
            return f"  start barrier: {len(ready)}/{n} agents ready (not yet {protocol.ids_text(not_yet)})"
        frac = done / self.total
        if self.spec.is_async:  # each agent its own number of steps: the least advanced by its own horizon
            frac = min(self.rows[i] / (self.spec.n_steps_of(i) + 1) for i in self.spec.ids)
            done = round(frac * self.total)
        bar = "#" * int(30 * frac)
        rate = eta = ""
        if self.started_at is not None and done > 1:
            per_s = done / max(time.monotonic() - self.started_at, 1e-6)
            rate = f"  {per_s:6.0f} steps/s"
            eta = f"  ETA {max(self.total - done, 0) / per_s:5.1f} s"
        return f"  [{bar:<30}] {100 * frac:5.1f}%  step {max(done - 1, 0)}/{self.spec.n_steps}{rate}{eta}"


def _interrupt(signum, frame):
    raise KeyboardInterrupt


def _secure_bundle(opts: LaunchOptions, spec: ScenarioSpec, router_endpoint: str | None,
                   direct: dict[int, str] | None, sites: Sequence = ()):
    """The run's own CA, certificates and policies, in ``<run folder>/secure`` (mode 0700, keys 0600)."""
    from agent_runtime.transport.security import create_bundle

    in_neighbours = {i: [j for j, _ in spec.schedule.union().in_neighbours(i)] for i in spec.ids}
    return create_bundle(opts.folder.secure, opts.run.run_id, in_neighbours, force=True,
                         router_endpoints=(router_endpoint,) if router_endpoint and not sites else None,
                         direct=direct, direct_port=None, sites=sites,
                         hosts=() if sites else ("127.0.0.1", "localhost"))


def _local_sites(opts: LaunchOptions, spec: ScenarioSpec) -> tuple:
    """``opts.sites`` sites on loopback, each on a router port of its own; () for the one-router run."""
    if opts.sites == 1:
        return ()
    problems = []
    if opts.insecure:
        problems.append("--sites needs the secure mode: each site's router enforces the policy of its site's "
                        "agents (drop --insecure)")
    if not opts.own_router:
        problems.append("--sites starts a router per site: it cannot be combined with --connect")
    if not 1 <= opts.sites <= len(spec.ids):
        problems.append(f"--sites {opts.sites}: expected 1 to {len(spec.ids)} (the scenario's agents)")
    if problems:
        raise ConsensusError("cannot lay out the sites:\n  " + "\n  ".join(problems))
    from agent_runtime.transport.layout import local_sites

    ports: set[int] = set()
    while len(ports) < opts.sites:
        ports.add(free_port())
    return local_sites(spec.ids, sorted(ports))


def _direct_endpoints(spec: ScenarioSpec, scheme: str, folder: RunFolder, insecure: bool) -> dict[int, str]:
    """A free loopback port per agent for its direct session; without TLS also the table file the agents read."""
    try:
        ports = free_listen_ports(len(spec.ids))  # below the ephemeral range: no neighbour's dial takes one first
    except ValueError as exc:  # a malformed CONSENSUS_LISTEN_PORTS: the user's input, said as such (exit 2)
        raise ConsensusError(str(exc)) from None
    table = {i: f"{scheme}/127.0.0.1:{port}" for i, port in zip(spec.ids, ports)}
    if insecure:
        write_json_atomic(folder.direct_table, {str(i): e for i, e in table.items()})
    return table


def _fresh_design_cache(folder: RunFolder) -> Path:
    """``<run folder>/designs``, empty: the agents' shared designs (design_cache.py) describe this launch only."""
    import shutil

    designs = folder.designs.resolve()
    shutil.rmtree(designs, ignore_errors=True)
    designs.mkdir()
    return designs


def launch(opts: LaunchOptions, spec: ScenarioSpec) -> Launched:
    """Run the scenario as separate processes; return the verdict and its exit code."""
    # A shell starts background jobs with SIGINT ignored, and Python keeps that: install the
    # handlers explicitly so that Ctrl-C (or a SIGTERM from a supervisor) always stops the run.
    signal.signal(signal.SIGINT, _interrupt)
    signal.signal(signal.SIGTERM, _interrupt)
    sites = _local_sites(opts, spec)  # refused before anything is written; ports only, no key or session yet
    folder = opts.folder
    folder.path.mkdir(parents=True, exist_ok=True)
    run = opts.run
    if (zenoh := large_run_zenoh(run.zenoh, len(spec.agents))) is not run.zenoh:
        run = run.with_(zenoh=zenoh)
        log.info("%d agents: a zenoh lease of %g s on the links to the router (--zenoh-cfg %s=MS to change it)",
                 len(spec.agents), LARGE_LEASE / 1000, LEASE_KEY)
    # the designs first, in one process of their own (scipy imported once, not once per agent): by the time an
    # agent asks the design cache, its design is there or being made (design_process.designs_ahead)
    designs = run.design_cache or str(_fresh_design_cache(folder))
    ahead = spawn(designs_ahead_argv(run, designs), folder.path / "designs-ahead.log")
    # first, before any certificate, key or session of the run exists: nothing of those can reach a forked agent
    forks = (ForkServer(folder.path / "fork-server.log", scenario=run.scenario, controller=run.controller,
                        t_final=run.t_final) if opts.start == "fork" else None)
    scheme = "tcp" if opts.insecure else "tls"
    router_port = free_port() if opts.own_router and not sites else None
    endpoint = f"{scheme}/127.0.0.1:{router_port}" if router_port is not None else None
    peers = opts.agent_mode == "peer"  # direct links between neighbours: every agent's direct endpoint, fixed now
    direct = _direct_endpoints(spec, scheme, folder, opts.insecure) if peers else None
    bundle = None if opts.insecure else _secure_bundle(opts, spec, endpoint, direct, sites)
    own = None
    procs: dict[str, subprocess.Popen] = {"designs ahead": ahead}
    router_ports: list[tuple[str, int]] = []  # (process name, port) of the routers this launcher started
    if sites:
        # each router takes its endpoints, its links to the other sites' routers and its site's policy from
        # the bundle, as on real sites; so does every client (the launcher too: its site is the first)
        for site in sites:
            name = f"router {site.name}"
            folder.router_linked(site.name).unlink(missing_ok=True)
            procs[name] = spawn(consensus_argv("router", "--secure", str(bundle.directory), "--site", site.name,
                                               "--linked-file", str(folder.router_linked(site.name)),
                                               *run.zenoh.override(mode="router", connect=(), listen=()).to_args()),
                                folder.router_log(site.name))
            log.info("zenoh router of %s on %s (agents %d-%d), pid %d", site.name, site.endpoint(), site.agents[0],
                     site.agents[-1], procs[name].pid)
            router_ports.append((name, site.port))
        child_z = own_z = run.zenoh.override(mode="client", connect=None, listen=None)  # the bundle's endpoints
    elif opts.own_router:
        # The router is a process of its own: in the launcher's process its threads also ran the progress
        # callbacks (Python, under the GIL), and at 256 agents it accepted the agents' TLS links too slowly
        # for their connect timeout.
        router_z = run.zenoh.override(mode="router", connect=(), listen=(endpoint,))
        capacity = router_capacity(len(spec.agents) + 2)  # the monitor and the launcher dial it too
        secure = ["--secure", str(bundle.directory)] if bundle is not None else []
        procs["router"] = spawn(consensus_argv("router", *secure, *router_z.to_args(),
                                               *(f for k, v in capacity for f in ("--zenoh-cfg", f"{k}={v}"))),
                                folder.path / "router.log")
        child_z = run.zenoh.override(mode="client", connect=(endpoint,), listen=None)
        own_z = child_z.override(listen=())
        log.info("zenoh router on %s (loopback only, multicast scouting off), pid %d", endpoint,
                 procs["router"].pid)
        router_ports.append(("router", router_port))
    else:
        child_z = run.zenoh
        own_z = run.zenoh.override(mode="client", listen=())
    child_run = run.with_(secure=str(bundle.directory) if bundle is not None else None, zenoh=child_z,
                          design_cache=designs,
                          links=DIRECT if peers else ROUTED,
                          direct_table=str(folder.direct_table.resolve()) if peers and bundle is None else None)
    if run.monitor and run.telemetry:  # before the launcher's own session: the monitor's imports are the longest
        viewer_args = list(opts.viewer_args)
        if "--out" in viewer_args:  # whoever launched the run decided about an existing file already
            viewer_args.append("--force")
        if opts.live_viewers:
            folder.viewer_ready.unlink(missing_ok=True)
            viewer_args += ["--ready-file", str(folder.viewer_ready)]
        procs["monitor"] = spawn(monitor_argv(child_run, summary=str(folder.monitor_summary),
                                              viewer_args=viewer_args), folder.monitor_log)
    for name, port in router_ports:  # the launcher's first dial then finds them (a refused one waits 250 ms+)
        wait_listening(port, procs[name], timeout=ROUTER_LISTEN_TIMEOUT)
    if sites:
        try:
            wait_for_router_links({s.name: procs[f"router {s.name}"] for s in sites}, folder)
        except ConsensusError:
            stop_all(procs)
            if forks is not None:
                forks.close()
            raise
    own_entries = ()
    if bundle is not None:
        from agent_runtime.transport.security import LAUNCHER

        own_entries = bundle.config_entries(LAUNCHER, connect=list(own_z.connect or ()))
    try:
        own = open_session(own_z, own_entries)
    except ConnectionError:
        stop_all(procs)
        if forks is not None:
            forks.close()
        raise
    t0 = time.monotonic()
    env = protocol.Envelope(run.run_id, spec.digest)
    try:
        # the tokens tell the staggered start who is up; shown only with opts.progress
        watch = Progress(own, spec, env, run.telemetry and opts.progress)
        progress = watch if opts.progress else None
        if "monitor" in procs and opts.live_viewers:
            wait_for_viewer(procs["monitor"], folder)
        starting: set[int] = set()  # started, not yet at the barrier (no alive token), still running
        for a in spec.agents:
            while True:
                with watch._lock:
                    starting -= watch.presence.alive
                starting = {i for i in starting if procs[f"agent {i}"].poll() is None}
                if len(starting) < START_AT_ONCE:
                    break
                time.sleep(0.02)
            cmd = agent_argv(child_run, a.id, result=str(folder.agent_result(a.id)),
                             steps_log=str(folder.async_log(a.id)) if spec.is_async else None)
            cmd += list(opts.extra_agent_args.get(a.id, ()))
            name = f"agent {a.id}"
            procs[name] = forks.fork(name, cmd, folder.agent_log(a.id)) if forks else spawn(cmd, folder.agent_log(a.id))
            starting.add(a.id)
        AgentProcesses.started(run.run_id, {a.id: (procs[f"agent {a.id}"].pid, procs[f"agent {a.id}"].args)
                                            for a in spec.agents},
                               shown=forks.argv if forks else None).write(folder.agents)
        security = "plain TCP (--insecure: no authentication)" if bundle is None else "mutual TLS + access control"
        security += ", agents linked directly to their neighbours" if peers else ", stage values through the router"
        if sites:
            security += f"; {len(sites)} sites, a router each: " + ", ".join(
                f"{s.name} agents {s.agents[0]}-{s.agents[-1]}" for s in sites)
        print(f"run {run.run_id}: {len(spec.agents)} agent processes + "
              f"{'monitor' if 'monitor' in procs else 'no monitor'}, {_steps_text(spec, run)} "
              f"(t_final = {spec.t_final:g}), {security}; logs in {folder.path}", file=sys.stderr, flush=True)
        _wait(opts, spec, procs, progress)
    except KeyboardInterrupt:
        print("\ninterrupted: stopping every agent and the monitor", file=sys.stderr)
        stop_all(procs)
        kept = opts.rrd if opts.rrd and Path(opts.rrd).exists() else None
        print(f"the partial recording is kept: {kept}" if kept else "no recording was written", file=sys.stderr)
        return Launched(ExitCode.INTERRUPTED, None)
    finally:
        stop_all({name: p for name, p in procs.items() if not name.startswith("router")})
        folder.agents.unlink(missing_ok=True)  # its pids mean nothing now: `consensus leave` must not signal them
        if own is not None:
            try:
                own.close()
            except Exception:
                pass
        stop_all(procs)  # the router last: the launcher's session closes over a live link
        if forks is not None:
            forks.close()
    if (ahead.returncode or 0) > 0:  # it only saves time: the agents designed what it did not
        log.warning("the designs ahead stopped with status %d (the agents designed their own; see %s)",
                    ahead.returncode, folder.path / "designs-ahead.log")
    exit_codes = {a.id: procs[f"agent {a.id}"].returncode for a in spec.agents}
    verdict = judge(spec, folder, read_run(folder, spec, monitor="monitor" in procs, exit_codes=exit_codes),
                    wall=time.monotonic() - t0, controller=run.controller, recording=opts.rrd,
                    check_reference=opts.check_reference, live_viewer=opts.live_viewers)
    text = verdict.render()
    print(text)
    folder.summary.write_text(text + "\n")
    return Launched(verdict.exit_code, verdict)


def _steps_text(spec: ScenarioSpec, run: RunOptions) -> str:
    if not spec.is_async:
        return f"{spec.n_steps} RK4 steps of h = {spec.h:g}"
    from agent_runtime.contract.run_options import faults_of

    hs = ", ".join(f"{h:g}" for h in sorted({spec.h_of(i) for i in spec.ids}))
    return (f"timing async: own clocks, own RK4 steps h in {{{hs}}} at {run.realtime or 1.0:g}x the wall clock, "
            f"injected faults: {faults_of(run, spec.ids).describe()}")


def wait_for_router_links(routers: dict[str, subprocess.Popen], folder: RunFolder,
                          timeout: float = ROUTER_LINK_TIMEOUT) -> None:
    """Before any agent starts: every site's router is linked to every other's (its linked file), so that no
    route changes under the run (``cli.router.await_other_routers``); or the run stops, naming the router."""
    deadline = time.monotonic() + timeout
    waiting = dict(routers)
    while waiting:
        for site, proc in list(waiting.items()):
            if folder.router_linked(site).exists():
                del waiting[site]
            elif proc.poll() is not None:
                raise ConsensusError(f"the router of {site} exited with code {proc.returncode} before it was linked "
                                     f"to the other sites' routers; no agent was started (see "
                                     f"{folder.router_log(site)})")
        if waiting and time.monotonic() > deadline:
            raise ConsensusError(f"the router of {', '.join(sorted(waiting))} was not linked to every other site's "
                                 f"router within {timeout:g} s; no agent was started (see "
                                 + ", ".join(str(folder.router_log(s)) for s in sorted(waiting)) + ")")
        if waiting:
            time.sleep(0.02)


def wait_for_viewer(monitor: subprocess.Popen, folder: RunFolder, timeout: float = MONITOR_READY_TIMEOUT) -> None:
    """Before any agent starts: the monitor's live viewers took the recording (its ready file), or the run stops
    with the monitor's own words, read from its summary."""
    deadline = time.monotonic() + timeout
    while not folder.viewer_ready.exists():
        if monitor.poll() is not None:
            raise ConsensusError(f"{_monitor_failure(folder, monitor.returncode)} (no agent was started; monitor log: "
                                 f"{folder.monitor_log})")
        if time.monotonic() > deadline:
            raise ConsensusError(f"the monitor did not attach its viewer within {timeout:g} s; no agent "
                                 f"was started (see {folder.monitor_log})")
        time.sleep(0.05)
    try:
        urls = ViewerReady.read(folder.viewer_ready).urls
    except ConsensusError as err:  # the viewers are attached all the same: only their URLs are not shown
        log.warning("%s", err)
        urls = {}
    for what, url in sorted(urls.items()):
        if what != "serve":  # the served URL was printed when the server started
            print(f"viewer ({what}): streaming to {url}", file=sys.stderr, flush=True)


def _monitor_failure(folder: RunFolder, code: int) -> str:
    """Why the monitor stopped, as its summary says."""
    try:
        summary = MonitorSummary.read(folder.monitor_summary)
    except ConsensusError as err:
        return f"the monitor exited with status {code} and left no summary ({err})"
    if summary.status is MonitorStatus.FAILED and summary.error:
        return summary.error
    return f"the monitor exited with status {code} before its viewers took the recording (status {summary.status})"


def _wait(opts: LaunchOptions, spec: ScenarioSpec, procs: dict[str, subprocess.Popen],
          progress: Progress | None) -> None:
    agents = {name: p for name, p in procs.items() if name.startswith("agent ")}
    tty = sys.stderr.isatty()
    last_print = 0.0
    first_failure: float | None = None
    while True:
        codes = {name: p.poll() for name, p in agents.items()}
        if all(c is not None for c in codes.values()):
            break
        failed = [n for n, c in codes.items() if c not in (None, 0)]
        if failed and first_failure is None:
            first_failure = time.monotonic()
            log.warning("%s exited with status %s first; the others stop within the stage timeout",
                        failed[0], codes[failed[0]])
        # Agents stop by themselves when a neighbour fails; past a grace period, stop the rest. With open
        # membership a failed agent is a departure: the others go on (each of their waits is bounded).
        if (first_failure is not None and not spec.open_membership
                and time.monotonic() - first_failure > opts.run.stage_timeout + FAULT_SETTLE):
            stop_all(agents)
            break
        now = time.monotonic()
        if progress is not None and now - last_print > (0.2 if tty else 5.0):
            line = progress.line()
            print(("\r\033[K" + line) if tty else line, end="" if tty else "\n", file=sys.stderr, flush=True)
            last_print = now
        time.sleep(0.05)
    if progress is not None and all(c == 0 for c in (p.returncode for p in agents.values())):
        progress.rows = {i: spec.n_steps_of(i) + 1 for i in spec.ids}  # every agent finished: its last batch is in
        line = progress.line()
        print(("\r\033[K" + line) if tty else line, file=sys.stderr, flush=True)
    elif progress is not None and tty:
        print(file=sys.stderr)
    if "monitor" in procs:
        try:
            procs["monitor"].wait(timeout=MONITOR_GRACE)
        except subprocess.TimeoutExpired:
            procs["monitor"].terminate()
