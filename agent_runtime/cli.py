"""The ``consensus`` command: one entry point, one subcommand per job.

    consensus run SCENARIO          all agents as processes + the monitor (the main job)
    consensus design SCENARIO       check the scenario, design every agent, print the reports
    consensus simulate SCENARIO     the in-process reference simulation (no Zenoh)
    consensus agent SCENARIO --id I one agent process (start one per terminal or machine)
    consensus monitor SCENARIO      the monitor process: telemetry -> Rerun recording
    consensus router                a Zenoh router for agents on several machines
    consensus secure init SCENARIO DIR   certificates and configs for a run across machines
    consensus export RUN.rrd        the recording as a tidy CSV / Parquet table
    consensus plot RUN.rrd ...      the paper's figure fig:simu as a PNG
    consensus screenshot RUN.rrd    what the Rerun viewer shows, as a PNG (headless)

The options every process of a run shares are defined once in
``run_options.py``; the Zenoh flags once in ``zenoh_session.py``; the viewer
flags once in ``viewer/sinks.py``.  Common flags (``-v``) work before or
after the subcommand.
"""
from __future__ import annotations

import argparse
import logging
import os
import sys
from pathlib import Path

from agent_runtime import keys
from agent_runtime.errors import AgentFault, ConsensusError, raise_if
from agent_runtime.run_options import (AGENT_OPTIONS, MONITOR_OPTIONS, SCENARIO_OPTIONS, RunOptions,
                                       add_run_arguments, from_args)
from agent_runtime.zenoh_session import add_zenoh_arguments, options_from_args

EPILOG = """examples:
  consensus run scenarios/paper.toml                      # 4 agent processes, writes runs/<run-id>.rrd
  consensus run scenarios/paper.toml --controller output  # the observer-based law ctr:output
  consensus run scenarios/paper.toml --realtime --viewer serve   # watch it live: open the URL it prints
  consensus design scenarios/paper.toml                   # the per-agent design reports
  rerun runs/<run-id>.rrd                                 # open the recording in the Rerun viewer
"""


def version() -> str:
    from importlib import metadata  # only for --version: about 80 ms of start-up for every agent otherwise

    try:
        return metadata.version("consensus-runtime")
    except metadata.PackageNotFoundError:  # running from a source tree that is not installed
        return "unknown (not installed)"


# --------------------------------------------------------------------------- shared pieces


def _common() -> argparse.ArgumentParser:
    """Flags every subcommand takes, before or after its name."""
    p = argparse.ArgumentParser(add_help=False)
    p.add_argument("-v", "--verbose", action="store_true", default=argparse.SUPPRESS, help="debug logging")
    return p


def _scenario_args(p: argparse.ArgumentParser) -> None:
    p.add_argument("scenario", help="a scenario TOML file, e.g. scenarios/paper.toml")
    add_run_arguments(p, SCENARIO_OPTIONS, group="scenario overrides")


def _run_id(args, default: str) -> str:
    try:
        return keys.check_run_id(args.run_id or default)
    except ValueError as exc:
        raise ConsensusError(f"--run-id: {exc}") from None


def _run_id_arg(p: argparse.ArgumentParser, default_help: str) -> None:
    p.add_argument("--run-id", help=f"keeps runs on the same Zenoh network apart ({default_help}); "
                                    f"letters, digits, '_', '.', '-', at most {keys.MAX_RUN_ID} characters")


def _load(args):
    from agent_runtime.budget import check_run_budget
    from agent_runtime.scenario import load_scenario

    spec = load_scenario(args.scenario, controller=args.controller, t_final=args.t_final)
    check_run_budget(spec, allow_large=getattr(args, "allow_large", False))
    return spec


def _default_run_id(args) -> str:
    return keys.run_id_from(Path(args.scenario).stem)


def _run_options(args, run_id: str) -> RunOptions:
    return from_args(args, scenario=args.scenario, run_id=run_id, zenoh=options_from_args(args))


def _warn_insecure(args, who: str) -> None:
    if not getattr(args, "secure", None):
        logging.getLogger("consensus").warning(
            "%s: plain TCP without authentication: any process on the network can read and forge this run's "
            "messages (use --secure DIR from `consensus secure init`)", who)


def _check_out(out: str | None, scenario: str, force: bool) -> None:
    """``--out`` is checked before anything starts: never the scenario, never a silent overwrite."""
    if not out:
        return
    p = Path(out)
    problems = []
    if p.exists() and p.is_dir():
        problems.append(f"--out {out}: is a directory, expected a .rrd file path")
    elif p.exists() and Path(scenario).exists() and p.resolve() == Path(scenario).resolve():
        problems.append(f"--out {out}: is the scenario file itself")
    elif p.exists() and not force:
        problems.append(f"--out {out}: exists; pass --force to overwrite it")
    parent = p.parent if str(p.parent) else Path(".")
    if not problems:
        if not parent.exists():
            try:
                parent.mkdir(parents=True, exist_ok=True)
            except OSError as exc:
                problems.append(f"--out {out}: cannot create its folder {parent} ({exc.strerror})")
        if parent.exists() and not (parent.is_dir() and os.access(parent, os.W_OK | os.X_OK)):
            problems.append(f"--out {out}: its folder {parent} is not writable")
    raise_if(problems, ConsensusError)


# --------------------------------------------------------------------------- commands


def cmd_design(args) -> int:
    import numpy as np

    from agent_runtime.designs import design_network

    spec = _load(args)
    designs = design_network(spec)
    print(f"scenario {spec.name} ({spec.source}), digest {spec.digest}")
    print(f"  {len(spec.agents)} agents, h = {spec.h:g}, t_final = {spec.t_final:g} ({spec.n_steps} steps)")
    for line in spec.schedule_report:
        print("  " + line)
    print(f"  y(0) = {np.array2string(spec.initial_outputs().ravel(), precision=4)}; {spec.target_label} = "
          f"{np.array2string(spec.target(), precision=6)}")
    if spec.unbalanced:
        from agent_runtime import invariant

        q = np.ones(len(spec.agents)) if spec.weights is None else np.asarray(spec.weights)
        print(f"  the graph is unbalanced (allowed): the outputs reach the predicted limit above, "
              f"not the average {np.array2string(invariant.target(q, spec.initial_outputs()), precision=6)} "
              "(cor:state)")
    for a in spec.agents:
        print()
        print(designs[a.id][1])
    return 0


def cmd_simulate(args) -> int:
    import numpy as np

    from agent_runtime import invariant
    from agent_runtime.designs import dynamics_of
    from agent_runtime.fast_reference import simulate_fast
    from agent_runtime.network import simulate

    fast = getattr(args, "fast", False)  # callers that build their own Namespace may omit it
    if args.csv:
        from viewer.table import check_output_path

        check_output_path(args.csv, "--csv")  # before the simulation, not after
    spec = _load(args)
    dyn = dynamics_of(spec)
    res = (simulate_fast if fast else simulate)(spec, dyn)
    err = np.abs(res.error())
    q = spec.consensus_weights()
    drift = float(invariant.drift(q, res.z, res.z[0]).max())
    mode = " (fast mode: equal to the lockstep kernel up to round-off, not bit for bit)" if fast else ""
    print(f"in-process reference{mode}: {spec.name}, {len(spec.ids)} agents, {spec.n_steps} RK4 steps of h = {spec.h:g}")
    print(f"  target {spec.target_label} = {np.array2string(res.target, precision=6)}")
    if any(spec.window(i) != (0, spec.n_steps) for i in spec.ids):
        _print_membership(spec, res)
    else:
        for n, i in enumerate(spec.ids):
            print(f"  agent {i:>3}: y(T) = {np.array2string(res.y[-1, n], precision=6):<14} "
                  f"|e(T)| = {err[-1, n].max():.2e}")
        print(f"  largest |e_i(T)| = {err[-1].max():.3e}; drift of sum q_i z_i = {drift:.3e}")
    if args.csv:
        from viewer.table import reference_table, write_csv

        write_csv(reference_table(res, dyn), args.csv)
        print(f"  wrote {args.csv}")
    return 0


def _print_membership(spec, res) -> None:
    """Scheduled joins and leaves: who was a member when, and each final component against its own average."""
    import numpy as np

    from agent_runtime import invariant
    from agent_runtime.membership import component_targets, final_components, plan_from_scenario

    plan = plan_from_scenario(spec)
    for i in spec.ids:
        first, last = plan.windows[i]
        joined = f"joins at t = {first * spec.h:g}" if first > 0 else ""
        left = f"leaves at t = {(last + 1) * spec.h:g}" if last < spec.n_steps else ""
        n = spec.ids.index(i)
        state = (f"y(T) = {np.array2string(res.y[-1, n], precision=6)}" if last == spec.n_steps
                 else f"y at its last step = {np.array2string(res.y[last, n], precision=6)}")
        print(f"  agent {i:>3}: {state}" + "".join(f"; {w}" for w in (joined, left) if w))
    q, y0 = spec.consensus_weights(), spec.initial_outputs()
    comps = final_components(spec, plan)
    targets = component_targets(spec, comps)
    for comp in comps:
        idx = [spec.ids.index(i) for i in comp]
        value = targets[comp[0]]
        worst = float(np.abs(res.y[-1, idx] - value).max())
        drift = float(invariant.drift(q[idx], res.z[-1, idx], y0[idx]))
        print(f"  component {comp}: the average of its own entry values {np.round(value, 6).tolist()}, "
              f"largest |e_i(T)| = {worst:.3e}, drift of its sum {drift:.3e}")


def cmd_agent(args) -> int:
    import signal

    # Before numpy starts its BLAS threads: a stop signal must reach only the thread that waits
    # for it (agent._stop_on_signals), never kill the process through a thread that does not.
    signal.pthread_sigmask(signal.SIG_BLOCK, {signal.SIGTERM, signal.SIGINT})
    from agent_runtime.agent import AgentConfig, run_agent

    run_id = _run_id(args, _default_run_id(args))
    _warn_insecure(args, f"agent {args.id}")
    code = run_agent(AgentConfig(run=_run_options(args, run_id), agent_id=args.id, result=args.result))
    # The session is closed and the result written: leave at once. A normal interpreter exit
    # was measured to add about a second (tearing down zenoh's threads).
    logging.shutdown()
    sys.stdout.flush()
    sys.stderr.flush()
    os._exit(code)


def _write_ready(path: str, urls: dict[str, str]) -> None:
    """Tell the launcher that the viewer sinks are attached (atomically: it only looks for the file)."""
    import json

    tmp = Path(f"{path}.tmp")
    tmp.write_text(json.dumps({"urls": urls}))
    tmp.replace(path)


def _linger_text(seconds: float) -> str:
    import math

    return "until Ctrl-C" if math.isinf(seconds) else f"for {seconds:g} s (Ctrl-C stops it sooner; --serve-linger)"


def _serving_text(linger: float) -> str:
    import math

    if math.isinf(linger):
        return "  serving from now until Ctrl-C"
    if linger <= 0:
        return "  serving from now until the run ends (--serve-linger 0)"
    return f"  serving from now until {linger:g} s after the run (Ctrl-C stops it sooner)"


def cmd_monitor(args) -> int:
    import dataclasses
    import signal

    from viewer.sinks import check_sinks, sinks_from_args

    spec = _load(args)
    run_id = _run_id(args, _default_run_id(args))
    sinks = sinks_from_args(args, run_id)
    check_sinks(sinks)  # a viewer that cannot work is one line and exit 2, before anything starts
    _warn_insecure(args, "monitor")
    opts = _run_options(args, run_id)
    role_entries = ()
    if opts.secure:
        from agent_runtime.security import MONITOR, load_bundle

        role_entries = load_bundle(Path(opts.secure)).config_entries(MONITOR)
    mlog = logging.getLogger("consensus.monitor")

    def interrupt(signum, frame):  # the monitor's loop polls, so this runs at once; run() closes the file
        raise KeyboardInterrupt

    signal.signal(signal.SIGTERM, interrupt)
    signal.signal(signal.SIGINT, interrupt)
    server = None
    try:
        if sinks.serve and not sinks.serve_url:  # on its own (not under consensus run): host the run itself
            from viewer.server import WebViewerServer

            log_dir = Path(sinks.save).parent if sinks.save else Path("runs")
            server = WebViewerServer.start(sinks, log_dir / f"{run_id}.server.log")
            for line in server.lines() + [_serving_text(sinks.serve_linger)]:
                print(f"monitor: {line}", file=sys.stderr, flush=True)
            sinks = dataclasses.replace(sinks, serve_url=server.grpc_url)
        return _monitor(args, spec, run_id, sinks, opts, role_entries, mlog, server)
    except KeyboardInterrupt:
        print("monitor: stopped before the recording began", file=sys.stderr)
        return 130
    finally:
        if server is not None:
            server.stop()


def _monitor(args, spec, run_id, sinks, opts, role_entries, mlog, server) -> int:
    from viewer.monitor import Monitor, MonitorConfig
    from viewer.recording import AgentInfo, Recording

    def factory(target, reports):
        infos = [AgentInfo(id=a.id, name=a.name, m=a.plant.m, controller=a.controller,
                           report=reports.get(a.id, "(design report not received yet)")) for a in spec.agents]
        rec = Recording(run_id=run_id, scenario_name=spec.name, agents=infos, average=target,
                        average_label=spec.target_label, sinks=sinks, t_final=spec.t_final)
        for what, url in rec.urls.items():
            mlog.info("monitor: live viewer (%s): %s", what, url)
        if args.ready_file:
            _write_ready(args.ready_file, rec.urls)
        return rec

    mon = Monitor(spec, MonitorConfig(run_id=run_id, zenoh=opts.zenoh, barrier_timeout=opts.barrier_timeout,
                                      stage_timeout=opts.stage_timeout, summary_path=args.summary,
                                      role_entries=tuple(role_entries)), factory)
    mlog.info("monitor: run %r, waiting for %d agents", run_id, len(spec.agents))
    try:
        summary = mon.run()
    except KeyboardInterrupt:
        print(f"monitor: stopped; the recording holds what arrived -> {sinks.save or 'the viewer'}", file=sys.stderr)
        return 130
    where = sinks.save or "the viewer"
    print(f"monitor: recording {'complete' if summary.complete else 'INCOMPLETE'} -> {where}; rows per agent "
          f"{summary.rows}" + (f"; conflicts {summary.conflicts}" if summary.conflicts else "")
          + (f"; viewer: {summary.viewer_error}" if summary.viewer_error else ""), file=sys.stderr)
    if server is not None and sinks.serve_linger > 0:
        print(f"monitor: serving the run at {server.web_url} {_linger_text(sinks.serve_linger)}", file=sys.stderr,
              flush=True)
        print(f"monitor: viewer server {server.linger(sinks.serve_linger)}", file=sys.stderr)
    return 0 if summary.complete and not summary.viewer_error else 1


def cmd_run(args) -> int:
    import dataclasses

    from agent_runtime.launch import LaunchOptions, launch, new_run_id
    from viewer.sinks import check_sinks, sinks_from_args, viewer_argv

    spec = _load(args)
    run_id = _run_id(args, new_run_id(spec.name))
    runs_dir = Path(args.runs_dir)
    out_dir = runs_dir / run_id
    if out_dir.resolve().parent != runs_dir.resolve():
        raise ConsensusError(f"--run-id {run_id}: its folder {out_dir} would not be inside --runs-dir {runs_dir}")
    sinks = sinks_from_args(args, run_id, default_dir=runs_dir)
    if sinks.save:
        _check_out(sinks.save, args.scenario, args.force)
    if args.agent_mode == "peer" and not args.insecure:
        raise ConsensusError("--agent-mode peer needs --insecure: in secure mode every process is a client of the "
                             "router, which enforces the access-control policy (peers could link around it)")
    check_sinks(sinks)  # before any process starts: a viewer that cannot work is one line and exit 2
    server = None
    if sinks.serve:  # first thing: the URL works from now on, before the monitor and the agents exist
        from viewer.server import WebViewerServer

        out_dir.mkdir(parents=True, exist_ok=True)
        server = WebViewerServer.start(sinks, out_dir / "viewer-server.log")
        for line in server.lines() + [_serving_text(sinks.serve_linger)]:
            print(line, file=sys.stderr, flush=True)
        sinks = dataclasses.replace(sinks, serve_url=server.grpc_url)
    try:
        viewer_args = viewer_argv(sinks)
        ready = None
        if sinks.live():  # agents start only once the monitor's viewer took the recording
            out_dir.mkdir(parents=True, exist_ok=True)
            ready = out_dir / "viewer-ready.json"
            ready.unlink(missing_ok=True)
            viewer_args += ["--ready-file", str(ready)]
        opts = LaunchOptions(run=_run_options(args, run_id), out_dir=out_dir, rrd=sinks.save,
                             viewer_args=tuple(viewer_args), own_router=not args.connect, agent_mode=args.agent_mode,
                             insecure=args.insecure, check_reference=not args.no_check, monitor_ready=ready)
        if args.insecure:
            print("warning: --insecure: plain TCP, no authentication: any process that reaches the router can read "
                  "and forge this run's messages", file=sys.stderr)
        code = launch(opts, spec)
        if server is not None and code != 130 and sinks.serve_linger > 0:
            print(f"serving run {run_id} at {server.web_url} {_linger_text(sinks.serve_linger)}", file=sys.stderr,
                  flush=True)
            print(f"viewer server {server.linger(sinks.serve_linger)}", file=sys.stderr)
        return code
    finally:
        if server is not None:
            server.stop()


def cmd_router(args) -> int:
    import time

    from agent_runtime.zenoh_session import open_session

    opts = options_from_args(args)
    role_entries = ()
    if args.secure:
        from agent_runtime.security import ROUTER, load_bundle

        role_entries = load_bundle(Path(args.secure)).config_entries(ROUTER, listen=list(opts.listen or ()))
    else:
        _warn_insecure(args, "router")
    session = open_session(opts, role_entries)
    print(f"zenoh router ({opts.describe()}) running; Ctrl-C to stop", file=sys.stderr, flush=True)
    try:
        while True:
            time.sleep(3600)
    except KeyboardInterrupt:
        pass
    finally:
        session.close()
    return 0


def cmd_secure_init(args) -> int:
    from agent_runtime.security import secure_init

    run_id = _run_id(args, _default_run_id(args))
    bundle = secure_init(args.scenario, Path(args.directory), run_id=run_id, hosts=tuple(args.host or ("127.0.0.1", "localhost")))
    print(f"wrote a secure bundle for run {run_id!r} to {bundle.directory}: a CA, one certificate and one zenoh "
          f"config per process ({', '.join(bundle.roles)}); key files are readable by you only.")
    print(f"  use it with: consensus router --secure {bundle.directory} --listen tls/0.0.0.0:7447")
    print(f"               consensus agent {args.scenario} --id I --run-id {run_id} --secure DIR "
          "--connect tls/<router host>:7447")
    return 0


def cmd_leave(args) -> int:
    """SIGTERM to one agent of a run `consensus run` started: with open membership it announces its last step."""
    import json
    import signal

    from agent_runtime.launch import AGENTS_FILE

    run_id = _run_id(args, "")
    path = Path(args.runs_dir) / run_id / AGENTS_FILE
    try:
        pids = json.loads(path.read_text())
    except (OSError, ValueError):
        raise ConsensusError(f"{path}: no agents file: is {run_id!r} a run of `consensus run` in {args.runs_dir}?") from None
    pid = pids.get(str(args.id))
    if pid is None:
        raise ConsensusError(f"run {run_id!r} has no agent {args.id}; its agents are {sorted(map(int, pids))}")
    try:
        os.kill(int(pid), signal.SIGTERM)
    except ProcessLookupError:
        raise ConsensusError(f"agent {args.id} of run {run_id!r} (pid {pid}) is not running") from None
    print(f"asked agent {args.id} of run {run_id!r} to leave (SIGTERM to pid {pid}); with on_departure = "
          '"continue" it announces its last step and the others go on without it')
    return 0


def cmd_export(args) -> int:
    from viewer.readback import export

    result = export(args.recording, csv=args.csv, parquet=args.parquet)
    for path in result.written:
        print(f"wrote {path}")
    if result.warning:
        print(f"warning: {result.warning}", file=sys.stderr)
    return result.exit_code


def cmd_plot(args) -> int:
    from viewer.plot import plot_figure

    result = plot_figure(args.recordings, args.output)
    print(f"wrote {result.path}")
    for warning in result.warnings:
        print(f"warning: {warning}", file=sys.stderr)
    return result.exit_code


def _window_size(text: str) -> tuple[int, int]:
    w, sep, h = text.lower().partition("x")
    if not (sep and w.isdigit() and h.isdigit() and int(w) > 0 and int(h) > 0):
        raise argparse.ArgumentTypeError(f"expected WIDTHxHEIGHT such as 1400x900, got {text!r}")
    return int(w), int(h)


def cmd_screenshot(args) -> int:
    from viewer.screenshot import screenshot

    views = screenshot(args.recording, args.output, window_size=args.size)
    print(f"wrote {args.output} ({len(views)} views)")
    return 0


# --------------------------------------------------------------------------- the parser


def build_parser() -> argparse.ArgumentParser:
    from viewer.sinks import add_viewer_arguments

    common = _common()
    ap = argparse.ArgumentParser(
        prog="consensus", formatter_class=argparse.RawDescriptionHelpFormatter, epilog=EPILOG, parents=[common],
        description="Output average consensus over heterogeneous linear agents (two-level design): "
                    "every agent is its own process with its own Zenoh session; a monitor streams the run "
                    "to a Rerun recording.")
    ap.add_argument("--version", action="version", version=f"consensus {version()}")
    sub = ap.add_subparsers(dest="command", required=True, metavar="COMMAND")

    def command(name: str, **kw) -> argparse.ArgumentParser:
        return sub.add_parser(name, parents=[common], **kw)

    p = command("run", help="run a scenario: one process per agent plus the monitor",
                description="Spawn one agent process per agent and the monitor, show progress, print a summary "
                            "(final outputs, the target, the largest error, the drift of the invariant sum, the "
                            "deviation from the in-process reference). Exit code 0 only when every agent finished, "
                            "the numbers equal the reference, nothing was rejected and the recording is complete; "
                            "1 otherwise (the summary says why); 2 for a refused scenario or option. The launcher "
                            "opens its own Zenoh router on a free loopback port with mutual TLS and a default-deny "
                            "access-control policy (a fresh CA per run); with --connect the agents and the monitor "
                            "join that router instead.")
    _scenario_args(p)
    _run_id_arg(p, "default: <scenario name>-<time>-<random>")
    p.add_argument("--runs-dir", default="runs", help="where recordings and logs go (default: runs/)")
    p.add_argument("--force", action="store_true", help="overwrite --out if it exists")
    p.add_argument("--no-check", action="store_true", help="skip the comparison with the in-process reference")
    p.add_argument("--insecure", action="store_true",
                   help="plain TCP without certificates or access control (prints a warning)")
    p.add_argument("--agent-mode", choices=("peer", "client"), default="client",
                   help="zenoh mode of the agents when the launcher starts the router: clients of the router "
                        "(default: every message and token goes through it, robust at any N) or peers that find "
                        "each other by gossip and link directly (one hop less; discovery can lag under load)")
    add_run_arguments(p, [n for n in AGENT_OPTIONS if n not in SCENARIO_OPTIONS and n != "secure"])
    add_viewer_arguments(p)
    add_zenoh_arguments(p, default_mode="client")
    p.set_defaults(func=cmd_run)

    p = command("design", aliases=["validate"], help="check a scenario and print every agent's design",
                description="Check shapes, the plant assumptions (minimal, no zero at s = 0), the graphs and the "
                            "schedule; design X, U, k, l, R for every agent; print the reports.")
    _scenario_args(p)
    p.set_defaults(func=cmd_design)

    p = command("simulate", help="the in-process reference simulation (same RK4 kernel, no Zenoh)",
                description="Step the whole network in this process with the lockstep kernel every agent uses "
                            "(the exact mode, which `consensus run` reproduces bit for bit), or with --fast as one "
                            "linear system; print the final outputs and the drift of the invariant sum.")
    _scenario_args(p)
    p.add_argument("--csv", metavar="FILE", help="write the trajectories as a tidy CSV table "
                                                 "(the same columns as `consensus export --csv`)")
    p.add_argument("--fast", action="store_true",
                   help="one matrix per RK4 step for the whole network (agent_runtime.fast_reference), "
                        "about 100x faster; equal to the default exact mode only up to round-off. "
                        "`consensus run` checks the agents against the exact mode, bit for bit")
    p.set_defaults(func=cmd_simulate)

    p = command("agent", help="one agent process",
                description="Run one agent: design its interface from its own plant, wait at the start barrier for "
                            "every agent (and the monitor), then step in lockstep with its in-neighbours over Zenoh. "
                            "Exit code 0 done, 2 refused input, 3 fault (the message names the neighbour), "
                            "4 no Zenoh session, 130 stopped.")
    _scenario_args(p)
    p.add_argument("--id", type=int, required=True, help="the agent id in the scenario")
    _run_id_arg(p, "default: the scenario file's stem; every agent of a run must use the same")
    p.add_argument("--result", metavar="FILE", help="write a JSON result (status, final state, counters)")
    add_run_arguments(p, [n for n in AGENT_OPTIONS if n not in SCENARIO_OPTIONS])
    add_zenoh_arguments(p, default_mode="client")
    p.set_defaults(func=cmd_agent)

    p = command("monitor", help="the monitor: a run's telemetry -> Rerun recording",
                description="Record a run: every step of every agent exactly once, the target, the errors, the "
                            "drift of the invariant sum, the graph and the events. Exit code 0 when the recording "
                            "is complete.")
    _scenario_args(p)
    _run_id_arg(p, "default: the scenario file's stem")
    p.add_argument("--summary", metavar="FILE", help="write a JSON summary (rows per agent, completeness)")
    # consensus run waits for this file before it starts the agents: the live viewers took the recording
    p.add_argument("--ready-file", metavar="FILE", help=argparse.SUPPRESS)
    add_run_arguments(p, [n for n in MONITOR_OPTIONS if n not in SCENARIO_OPTIONS])
    add_viewer_arguments(p)
    add_zenoh_arguments(p, default_mode="client")
    p.set_defaults(func=cmd_monitor)

    p = command("router", help="a Zenoh router (agents on other machines connect to it)",
                description="A Zenoh router for a run across machines. With --secure DIR it takes the router "
                            "certificate and the access-control policy from a bundle of `consensus secure init`.")
    add_run_arguments(p, ["secure"])
    add_zenoh_arguments(p, default_mode="router")
    p.set_defaults(func=cmd_router)

    p = command("leave", help="one agent of a running `consensus run` leaves (open membership)",
                description="Send SIGTERM to agent ID of a run started by `consensus run`. With on_departure = "
                            "\"continue\" the agent announces its last step, its neighbours subtract its flow and "
                            "the run goes on among the survivors (docs/membership.md); with \"stop\" the run stops. "
                            "An agent started by hand leaves the same way on Ctrl-C or SIGTERM.")
    p.add_argument("run_id", metavar="RUN_ID", help="the run's id (its folder under --runs-dir)")
    p.add_argument("--id", type=int, required=True, help="the agent that leaves")
    p.add_argument("--runs-dir", default="runs", help="where `consensus run` put the run (default: runs/)")
    p.set_defaults(func=cmd_leave)

    p = command("secure", help="certificates and configs for a secure run across machines")
    secure = p.add_subparsers(dest="secure_command", required=True, metavar="ACTION")
    p = secure.add_parser("init", parents=[common], help="write a CA, one certificate and one config per process",
                          description="Write a secure bundle for SCENARIO: a certificate authority, one certificate "
                                      "per process (router, monitor, launcher, each agent; the identity in the common "
                                      "name), and one zenoh config per process with mutual TLS and the run's "
                                      "default-deny access-control policy. Copy the bundle to every machine.")
    p.add_argument("scenario", help="a scenario TOML file")
    p.add_argument("directory", help="an empty or new directory for the bundle")
    _run_id_arg(p, "default: the scenario file's stem; the policy names it")
    p.add_argument("--host", action="append", default=None, metavar="HOST",
                   help="a name or address the router is reached at, repeatable (default: 127.0.0.1 and localhost)")
    p.set_defaults(func=cmd_secure_init)

    p = command("export", help="a recording as a tidy table (t, agent, y, z, e, ...)",
                description="Write the recording's tidy table, one row per (t, agent, channel), the same columns "
                            "as simulate --csv. A truncated or damaged recording is salvaged: the rows before the "
                            "damage are written and a warning on stderr says how many and up to which t. Exit code "
                            "0: complete; 1: written from a damaged recording; 2: nothing written (bad path, not "
                            "an .rrd, nothing readable).")
    p.add_argument("recording", help="a .rrd file written by the monitor")
    p.add_argument("--csv", metavar="FILE", help="write the table as CSV")
    p.add_argument("--parquet", metavar="FILE", help="write the table as Parquet")
    p.set_defaults(func=cmd_export)

    p = command("plot", help="the paper's figure fig:simu from one or more recordings",
                description="Draw fig:simu, one panel per recording. A damaged recording is drawn up to the "
                            "damage with a warning on stderr; exit code 0: complete, 1: drawn from a damaged "
                            "recording, 2: nothing written.")
    p.add_argument("recordings", nargs="+", help=".rrd files, one panel each (e.g. ctr:state and ctr:output)")
    p.add_argument("-o", "--output", required=True, metavar="FIG.png", help="the PNG to write")
    p.set_defaults(func=cmd_plot)

    p = command("screenshot", help="a PNG of a recording as the real Rerun viewer shows it (headless)",
                description="Open the recording in a headless Rerun viewer with its default layout, wait for the "
                            "data and save a screenshot (needs a Vulkan adapter; Debian's mesa-vulkan-drivers "
                            "provides a software one).")
    p.add_argument("recording", help="a .rrd file")
    p.add_argument("-o", "--output", required=True, metavar="SHOT.png", help="the PNG to write")
    p.add_argument("--size", type=_window_size, default=(1400, 900), metavar="WxH",
                   help="viewer size in logical points (default: 1400x900)")
    p.set_defaults(func=cmd_screenshot)
    return ap


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    who = {"agent": f"agent {getattr(args, 'id', '')}", "monitor": "monitor"}.get(args.command, "consensus")
    logging.basicConfig(level=logging.DEBUG if getattr(args, "verbose", False) else logging.INFO, stream=sys.stderr,
                        format=f"%(asctime)s {who} %(levelname)s %(message)s", datefmt="%H:%M:%S")
    try:
        return args.func(args)
    except ConsensusError as err:
        print(f"error: {err}", file=sys.stderr)
        return 2
    except AgentFault as err:
        print(f"error: {err}", file=sys.stderr)
        return 3
    except ConnectionError as err:
        print(f"error: {err}", file=sys.stderr)
        return 4


if __name__ == "__main__":
    sys.exit(main())
