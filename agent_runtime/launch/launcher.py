"""``consensus run``: one process per agent plus the monitor, progress, a verdict, Ctrl-C.

The launcher is a convenience over what a user can do by hand in separate
terminals (see the README): it opens a Zenoh router in its own process
(unless ``--connect`` names one), creates the run's secure bundle (a CA and
one certificate per process, mutual TLS and a default-deny access-control
policy: ``security.py``; ``--insecure`` for plain TCP), starts the monitor
and the agents as child processes pointed at the router, shows progress,
and prints a summary whose verdict is the exit code:

* 0  every agent finished, the numbers equal the in-process reference, the
     invariant sum kept within its tolerance, nothing was rejected or
     conflicting, and the recording holds every step exactly once;
* 1  any of that failed (the summary says which, under ``FAILED``);
* 130 interrupted (the partial recording is kept and named).

Children are killed with the launcher (PR_SET_PDEATHSIG) and stopped with
SIGTERM, then SIGKILL, on Ctrl-C: no orphan survives.
"""
from __future__ import annotations

import json
import logging
import secrets
import signal
import subprocess
import sys
import time
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from agent_runtime.contract import keys, protocol
from agent_runtime.contract.protocol import AgentResult, AgentStatus, MonitorSummary
from agent_runtime.contract.run_options import DEFAULT_AGENT_MODE, DIRECT, ROUTED, RunOptions, agent_argv, monitor_argv
from agent_runtime.core import invariant
from agent_runtime.core.errors import ConsensusError
from agent_runtime.core.membership import Plan, component_targets, final_components, plan_from_records
from agent_runtime.core.scenario import ScenarioSpec
from agent_runtime.system.processes import die_with_parent, free_listen_ports, free_port
from agent_runtime.transport.zenoh_session import open_session

log = logging.getLogger("consensus.run")

SUMMARY_FILE = "summary.txt"
DIRECT_TABLE = "direct.json"  # --agent-mode peer without TLS: every agent's direct endpoint, for the agents
AGENTS_FILE = "agents.json"  # agent id -> pid, for `consensus leave`  # the summary as printed, kept in the run's folder
DESIGNS_DIR = "designs"  # the agents' shared designs, in the run's folder (unless --design-cache names one)
MONITOR_GRACE = 30.0  # s the monitor may take to close its recording after the agents left
MONITOR_READY_TIMEOUT = 90.0  # s the monitor may take to attach its live viewers (a spawned viewer starts slowly)


@dataclass(frozen=True)
class LaunchOptions:
    """What ``consensus run`` adds to the run's shared options."""

    run: RunOptions
    out_dir: Path
    rrd: str | None = None
    viewer_args: tuple[str, ...] = ()
    own_router: bool = True  # False: the agents join the router named by run.zenoh (--connect)
    agent_mode: str = DEFAULT_AGENT_MODE
    insecure: bool = False
    check_reference: bool = True
    progress: bool = True
    extra_agent_args: dict[int, tuple[str, ...]] = field(default_factory=dict)
    monitor_ready: Path | None = None  # the monitor's --ready-file: agents start once it exists (live viewers)


def new_run_id(name: str) -> str:
    return f"{keys.run_id_from(name)}-{time.strftime('%Y%m%d-%H%M%S')}-{secrets.token_hex(2)}"


def spawn(cmd: Sequence[str], log_path: Path) -> subprocess.Popen:
    """A child in a session of its own (the terminal's Ctrl-C reaches only the launcher), logging to a file."""
    with open(log_path, "wb") as logf:
        return subprocess.Popen(list(cmd), stdout=logf, stderr=subprocess.STDOUT, stdin=subprocess.DEVNULL,
                                preexec_fn=die_with_parent, start_new_session=True)


def stop_all(procs: dict[str, subprocess.Popen], grace: float = 3.0) -> None:
    """SIGTERM every child still running, then SIGKILL what is left after ``grace`` seconds."""
    for p in procs.values():
        if p.poll() is None:
            p.send_signal(signal.SIGTERM)
    deadline = time.monotonic() + grace
    for p in procs.values():
        try:
            p.wait(timeout=max(0.05, deadline - time.monotonic()))
        except subprocess.TimeoutExpired:
            p.kill()
            p.wait()


def _tail(path: Path, lines: int = 6) -> str:
    try:
        return "\n".join(path.read_text(errors="replace").strip().splitlines()[-lines:])
    except OSError:
        return ""


class Progress:
    """What the launcher shows while a run goes: phase, who is missing, rate, ETA.

    Fed by the launcher's own session: the agents' liveliness tokens (an
    agent's ``alive`` token appears once its design is done and it waits at
    the barrier; ``ready`` once its routes work) and the headers of their
    telemetry batches.
    """

    def __init__(self, session, spec: ScenarioSpec, env: protocol.Envelope, telemetry: bool) -> None:
        import zenoh

        self.spec = spec
        self.total = spec.n_steps + 1
        self.alive: set[int] = set()
        self.ready: set[int] = set()
        self.rows = {i: 0 for i in spec.ids}
        self.started_at: float | None = None
        ids = frozenset(spec.ids)
        m, every = spec.agents[0].plant.m, spec.telemetry_every

        def on_token(sample) -> None:
            tok = keys.parse_token(str(sample.key_expr), env.run)
            if tok is None or tok.agent not in ids:
                return
            held = {keys.TokenKind.ALIVE: self.alive, keys.TokenKind.READY: self.ready}.get(tok.kind)
            if held is not None and (tok.kind != keys.TokenKind.ALIVE or tok.digest == env.digest):
                (held.add if sample.kind == zenoh.SampleKind.PUT else held.discard)(tok.agent)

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
        if done == 0 and len(self.ready) < n:
            if len(self.alive) < n:
                missing = sorted(set(self.spec.ids) - self.alive)
                return (f"  designing / connecting: {len(self.alive)}/{n} agents at the start barrier"
                        f"{_some(' (waiting for agents ', missing, ')')}")
            return f"  start barrier: {len(self.ready)}/{n} agents ready{_some(' (not yet ', sorted(set(self.spec.ids) - self.ready), ')')}"
        frac = done / self.total
        bar = "#" * int(30 * frac)
        rate = eta = ""
        if self.started_at is not None and done > 1:
            per_s = done / max(time.monotonic() - self.started_at, 1e-6)
            rate = f"  {per_s:6.0f} steps/s"
            eta = f"  ETA {max(self.total - done, 0) / per_s:5.1f} s"
        return f"  [{bar:<30}] {100 * frac:5.1f}%  step {max(done - 1, 0)}/{self.spec.n_steps}{rate}{eta}"


def _some(prefix: str, ids: list[int], suffix: str) -> str:
    if not ids:
        return ""
    shown = ", ".join(map(str, ids[:8])) + (", ..." if len(ids) > 8 else "")
    return f"{prefix}{shown}{suffix}"


def _interrupt(signum, frame):
    raise KeyboardInterrupt


def _secure_bundle(opts: LaunchOptions, spec: ScenarioSpec, router_endpoint: str | None,
                   direct: dict[int, str] | None):
    """The run's own CA, certificates and policies, in ``<out_dir>/secure`` (mode 0700, keys 0600)."""
    from agent_runtime.transport.security import create_bundle

    in_neighbours = {i: [j for j, _ in spec.schedule.union().in_neighbours(i)] for i in spec.ids}
    return create_bundle(opts.out_dir / "secure", opts.run.run_id, in_neighbours, force=True,
                         router_endpoints=(router_endpoint,) if router_endpoint else None, direct=direct,
                         direct_port=None)


def _direct_endpoints(spec: ScenarioSpec, scheme: str, out_dir: Path, insecure: bool) -> dict[int, str]:
    """A free loopback port per agent for its direct session; without TLS also the table file the agents read."""
    ports = free_listen_ports(len(spec.ids))  # below the ephemeral range: no neighbour's dial takes one first
    table = {i: f"{scheme}/127.0.0.1:{port}" for i, port in zip(spec.ids, ports)}
    if insecure:
        (out_dir / DIRECT_TABLE).write_text(json.dumps({str(i): e for i, e in table.items()}, indent=1) + "\n")
    return table


def _fresh_design_cache(out_dir: Path) -> Path:
    """``<run folder>/designs``, empty: the agents' shared designs (design_cache.py) describe this launch only."""
    import shutil

    folder = (out_dir / DESIGNS_DIR).resolve()
    shutil.rmtree(folder, ignore_errors=True)
    folder.mkdir()
    return folder


def launch(opts: LaunchOptions, spec: ScenarioSpec) -> int:
    """Run the scenario as separate processes; return the verdict as an exit code."""
    # A shell starts background jobs with SIGINT ignored, and Python keeps that: install the
    # handlers explicitly so that Ctrl-C (or a SIGTERM from a supervisor) always stops the run.
    signal.signal(signal.SIGINT, _interrupt)
    signal.signal(signal.SIGTERM, _interrupt)
    opts.out_dir.mkdir(parents=True, exist_ok=True)
    run = opts.run
    scheme = "tcp" if opts.insecure else "tls"
    endpoint = f"{scheme}/127.0.0.1:{free_port()}" if opts.own_router else None
    peers = opts.agent_mode == "peer"  # direct links between neighbours: every agent's direct endpoint, fixed now
    direct = _direct_endpoints(spec, scheme, opts.out_dir, opts.insecure) if peers else None
    bundle = None if opts.insecure else _secure_bundle(opts, spec, endpoint, direct)
    own = None
    if opts.own_router:
        router_entries = ()
        if bundle is not None:
            from agent_runtime.transport.security import ROUTER

            router_entries = bundle.config_entries(ROUTER, listen=[endpoint])
        own = open_session(run.zenoh.override(mode="router", connect=(), listen=(endpoint,)), router_entries)
        child_z = run.zenoh.override(mode="client", connect=(endpoint,), listen=None)
        log.info("zenoh router on %s (loopback only, multicast scouting off)", endpoint)
    else:
        child_z = run.zenoh
        own_entries = ()
        if bundle is not None:
            from agent_runtime.transport.security import LAUNCHER

            own_entries = bundle.config_entries(LAUNCHER, connect=list(run.zenoh.connect or ()))
        own = open_session(run.zenoh.override(mode="client", listen=()), own_entries)
    child_run = run.with_(secure=str(bundle.directory) if bundle is not None else None, zenoh=child_z,
                          design_cache=run.design_cache or str(_fresh_design_cache(opts.out_dir)),
                          links=DIRECT if peers else ROUTED,
                          direct_table=str((opts.out_dir / DIRECT_TABLE).resolve()) if peers and bundle is None else None)
    procs: dict[str, subprocess.Popen] = {}
    t0 = time.monotonic()
    code = 1
    env = protocol.Envelope(run.run_id, spec.digest)
    try:
        progress = Progress(own, spec, env, run.telemetry) if opts.progress else None
        if run.monitor and run.telemetry:
            procs["monitor"] = spawn(monitor_argv(child_run, summary=str(opts.out_dir / "monitor.json"),
                                                  viewer_args=opts.viewer_args), opts.out_dir / "monitor.log")
            if opts.monitor_ready is not None:
                _wait_for_viewer(procs["monitor"], opts.monitor_ready, opts.out_dir / "monitor.log")
        for a in spec.agents:
            cmd = agent_argv(child_run, a.id, result=str(opts.out_dir / f"agent-{a.id}.json"))
            procs[f"agent {a.id}"] = spawn(cmd + list(opts.extra_agent_args.get(a.id, ())),
                                           opts.out_dir / f"agent-{a.id}.log")
        (opts.out_dir / AGENTS_FILE).write_text(json.dumps({str(a.id): procs[f"agent {a.id}"].pid
                                                            for a in spec.agents}))
        security = "plain TCP (--insecure: no authentication)" if bundle is None else "mutual TLS + access control"
        security += ", agents linked directly to their neighbours" if peers else ", stage values through the router"
        print(f"run {run.run_id}: {len(spec.agents)} agent processes + "
              f"{'monitor' if 'monitor' in procs else 'no monitor'}, {spec.n_steps} RK4 steps of h = {spec.h:g} "
              f"(t_final = {spec.t_final:g}), {security}; logs in {opts.out_dir}", file=sys.stderr, flush=True)
        code = _wait(opts, spec, procs, progress)
    except KeyboardInterrupt:
        print("\ninterrupted: stopping every agent and the monitor", file=sys.stderr)
        stop_all(procs)
        kept = opts.rrd if opts.rrd and Path(opts.rrd).exists() else None
        print(f"the partial recording is kept: {kept}" if kept else "no recording was written", file=sys.stderr)
        code = 130
    finally:
        stop_all(procs)
        if own is not None:
            try:
                own.close()
            except Exception:
                pass
    if code != 130:
        text, ok = summary(opts, spec, time.monotonic() - t0)
        print(text)
        (opts.out_dir / SUMMARY_FILE).write_text(text + "\n")
        code = 0 if ok and code == 0 else 1
    return code


def _wait_for_viewer(monitor: subprocess.Popen, ready: Path, log_path: Path) -> None:
    """Before any agent starts: the monitor's live viewers took the recording, or the run stops with its words."""
    import json

    deadline = time.monotonic() + MONITOR_READY_TIMEOUT
    while not ready.exists():
        if monitor.poll() is not None:
            text = Path(log_path).read_text(errors="replace").strip() if Path(log_path).exists() else ""
            lines = text.splitlines()
            at = max((n for n, ln in enumerate(lines) if ln.startswith("error: ")), default=None)
            why = "\n".join(lines[at:]).removeprefix("error: ") if at is not None else _tail(log_path, 3)
            raise ConsensusError(f"{why} (no agent was started; monitor log: {log_path})")
        if time.monotonic() > deadline:
            raise ConsensusError(f"the monitor did not attach its viewer within {MONITOR_READY_TIMEOUT:g} s; no agent "
                                 f"was started (see {log_path})")
        time.sleep(0.05)
    try:
        urls = json.loads(ready.read_text()).get("urls", {})
    except (OSError, ValueError):
        urls = {}
    for what, url in sorted(urls.items()):
        if what != "serve":  # the served URL was printed when the server started
            print(f"viewer ({what}): streaming to {url}", file=sys.stderr, flush=True)


def _wait(opts: LaunchOptions, spec: ScenarioSpec, procs: dict[str, subprocess.Popen],
          progress: Progress | None) -> int:
    agents = {name: p for name, p in procs.items() if name != "monitor"}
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
        # Agents stop by themselves when a neighbour fails; past a grace period, stop the rest. With open
        # membership a failed agent is a departure: the others go on (each of their waits is bounded).
        if (first_failure is not None and not spec.open_membership
                and time.monotonic() - first_failure > opts.run.stage_timeout + 3.0):
            stop_all(agents)
            break
        now = time.monotonic()
        if progress is not None and now - last_print > (0.2 if tty else 5.0):
            line = progress.line()
            print(("\r\033[K" + line) if tty else line, end="" if tty else "\n", file=sys.stderr, flush=True)
            last_print = now
        time.sleep(0.05)
    if progress is not None and all(c == 0 for c in (p.returncode for p in agents.values())):
        progress.rows = {i: progress.total for i in spec.ids}  # every agent finished: its last batch is in
        line = progress.line()
        print(("\r\033[K" + line) if tty else line, file=sys.stderr, flush=True)
    elif progress is not None and tty:
        print(file=sys.stderr)
    if "monitor" in procs:
        try:
            procs["monitor"].wait(timeout=MONITOR_GRACE)
        except subprocess.TimeoutExpired:
            procs["monitor"].terminate()
    if spec.open_membership:
        return 0  # departures are part of the run: the verdict judges each final component
    return 0 if all(p.returncode == 0 for p in agents.values()) else 1


def _read_result(path: Path) -> AgentResult | str:
    try:
        return AgentResult.read(path)
    except ConsensusError as err:
        return str(err)


def summary(opts: LaunchOptions, spec: ScenarioSpec, wall: float) -> tuple[str, bool]:
    """The run's summary and verdict: (text, every check passed)."""
    run = opts.run
    results = {a.id: _read_result(opts.out_dir / f"agent-{a.id}.json") for a in spec.agents}
    target = spec.target()
    q = spec.consensus_weights()
    # open membership: who computed what, edge by edge, from what the agents recorded (once for every check)
    plan = plan_from_records(spec, _records(results)) if spec.open_membership else None
    comps = final_components(spec, plan) if plan is not None else []
    targets = component_targets(spec, comps)
    lines = [f"run {run.run_id} ({spec.name}, {len(spec.agents)} agents, "
             f"{run.controller or 'scenario'} controllers) finished in {wall:.1f} s"]
    lines.append(f"  target {spec.target_label} = {np.array2string(target, precision=6)}")
    failures: list[str] = []
    worst = 0.0
    done: dict[int, AgentResult] = {}
    for a in spec.agents:
        r = results[a.id]
        agent_log = opts.out_dir / f"agent-{a.id}.log"
        if isinstance(r, str):
            if spec.open_membership:
                lines.append(f"  agent {a.id:>3}: left the run without a result (killed?): {r}")
                continue
            failures.append(f"agent {a.id}: {r} (see {agent_log})")
            continue
        if spec.open_membership and r.status != AgentStatus.DONE:
            # open membership: a departure is the run going on without it, not a failure
            if r.status == AgentStatus.LEFT:
                done[a.id] = r
            if r.status == AgentStatus.RUNNING:  # its last word was "running": the process was killed
                lines.append(f"  agent {a.id:>3}: ended without a final result (killed?); its neighbours "
                             "dropped it")
                continue
            lines.append(f"  agent {a.id:>3}: {r.status} at step {r.step} (t = {r.t:g})"
                         + (f": {r.error}" if r.error else ""))
            continue
        if r.status != AgentStatus.DONE:
            failures.append(f"agent {a.id}: {r.status}: {r.error or 'no error text'}\n      log: {agent_log}\n      "
                            + _tail(agent_log, 3).replace("\n", "\n      "))
            continue
        done[a.id] = r
        y = np.array(r.final_y)
        err = float(np.abs(y - targets.get(a.id, target)).max())
        worst = max(worst, err)
        rej = sum(r.rejected.values())
        lines.append(f"  agent {a.id:>3}: y(T) = {np.array2string(y, precision=6):<16} |e| = {err:.2e}  "
                     f"{r.steps_per_second or 0:8.0f} steps/s  {r.rss_mb or 0:5.1f} MB"
                     + (f"  rejected {rej} messages {r.rejected}" if rej else ""))
        for c in r.conflicts:
            failures.append(f"agent {a.id}: {c}")
        if rej:
            failures.append(f"agent {a.id} rejected {rej} messages ({_reasons(r.rejected)}): a spoofing attempt, "
                            "a second process with a run's id, or a misconfigured process on this run id")
    if spec.open_membership:
        _membership_lines(spec, results, comps, targets, lines, failures)
    elif len(done) == len(spec.agents):
        z_final = np.array([done[i].final_z for i in spec.ids])
        drift = float(invariant.drift(q, z_final, spec.initial_outputs()))
        tol = invariant.drift_tolerance(q, spec.initial_outputs())
        lines.append(f"  largest |e_i(T)| = {worst:.3e};  drift of sum q_i z_i = {drift:.3e} (tolerance {tol:.1e})")
        if not drift <= tol:
            failures.append(f"the invariant sum q_i z_i drifted by {drift:.3e}, beyond the tolerance {tol:.1e} "
                            "that round-off explains: the numbers are wrong")
    if run.monitor and run.telemetry:
        lines.append("  " + _recording_line(opts, failures))
    if opts.check_reference and (len(done) == len(spec.agents) or (spec.open_membership and done)):
        line, same = _reference_check(spec, done, plan)
        lines.append("  " + line)
        if not same:
            failures.append("the final states differ from the in-process reference (same RK4, same arithmetic)")
    if failures:
        lines.append("FAILED:")
        lines.extend("  " + f for f in failures)
    return "\n".join(lines), not failures


def _reasons(counts: dict[str, int]) -> str:
    return ", ".join(f"{n} {r}" for r, n in sorted(counts.items()))


def _recording_line(opts: LaunchOptions, failures: list[str]) -> str:
    where = opts.rrd or "(viewer only)"
    try:
        mon = MonitorSummary.read(opts.out_dir / "monitor.json")
    except ConsensusError as err:
        failures.append(f"recording {where}: the monitor left no summary ({err}); see {opts.out_dir / 'monitor.log'}")
        return f"recording {where}: the monitor left no summary: the recording may be missing or incomplete"
    state = "complete" if mon.complete else "INCOMPLETE"
    if not mon.complete:
        expected = mon.expected_rows
        short = {i: n for i, n in mon.rows.items() if n != expected}
        failures.append(f"recording {where} is incomplete: rows per agent {short or mon.rows} of {expected}"
                        + (f"; conflicts: {mon.conflicts}" if mon.conflicts else ""))
    if mon.rejected:
        failures.append(f"the monitor rejected {sum(mon.rejected.values())} messages ({_reasons(mon.rejected)})")
    if mon.viewer_error:
        failures.append(f"viewer: {mon.viewer_error}")
    changes = "".join(f"\n  membership: {change}" for change in mon.membership)
    return f"recording {where}: {state}, rows per agent {mon.rows}{changes}"


def _records(results: dict[int, AgentResult | str]) -> dict[int, dict | None]:
    return {i: (r.membership if isinstance(r, AgentResult) else None) for i, r in results.items()}


def _membership_lines(spec: ScenarioSpec, results, comps: list[list[int]], targets: dict[int, np.ndarray],
                      lines: list[str], failures: list[str]) -> None:
    """Open membership: each final component, the average it reached, the drift of its sum."""
    q = spec.consensus_weights()
    for comp in comps:
        value = targets[comp[0]]
        finished = [i for i in comp if isinstance(results[i], AgentResult) and results[i].status == AgentStatus.DONE]
        if len(finished) != len(comp):
            failures.append(f"component {sorted(comp)}: agents {sorted(set(comp) - set(finished))} did not finish")
            continue
        idx = [spec.ids.index(i) for i in comp]
        z = np.array([results[i].final_z for i in comp])
        drift = float(invariant.drift(q[idx], z, spec.initial_outputs()[idx]))
        tol = invariant.drift_tolerance(q[idx], spec.initial_outputs()[idx])
        worst = max(float(np.abs(np.array(results[i].final_y) - np.array(value)).max()) for i in comp)
        lines.append(f"  component {sorted(comp)}: the average of its own entry values {np.round(value, 6).tolist()}, "
                     f"largest |e_i(T)| = {worst:.3e}, drift of its sum {drift:.3e} (tolerance {tol:.1e})")
        if not drift <= tol:
            failures.append(f"component {sorted(comp)}: its sum drifted by {drift:.3e}, beyond {tol:.1e}")


def _reference_check(spec: ScenarioSpec, results: dict[int, AgentResult], plan: Plan | None) -> tuple[str, bool]:
    """Compare the final states with the in-process reference (same kernel, in one process).

    With open membership the reference replays the run's membership, edge by edge, from what
    the agents recorded (``plan``, from ``membership.plan_from_records``).
    """
    from agent_runtime.core.agent_designs import dynamics_of
    from agent_runtime.core.network import simulate

    ref = simulate(spec, dynamics_of(spec), plan=plan)
    dev = max(float(np.abs(np.array(results[i].final_state) - ref.final_states[i]).max()) for i in results)
    verdict = "identical" if dev == 0 else ("agrees" if dev <= 1e-12 else "DIFFERS")
    return f"in-process reference: largest state deviation {dev:.1e} ({verdict})", dev <= 1e-12
