"""``consensus run SCENARIO``: the main job (router, monitor, one process per agent, verdict)."""
from __future__ import annotations

import sys
from pathlib import Path

from agent_runtime.cli.common import (check_writable, linger_text, load, run_id_arg, run_id_of, run_options,
                                      scenario_args, serving_text)
from agent_runtime.contract.exit_codes import ExitCode
from agent_runtime.contract.run_folder import DEFAULT_RUNS_DIR, RunFolder
from agent_runtime.contract.run_options import (AGENT_MODES, AGENT_OPTIONS, DEFAULT_AGENT_MODE, DEFAULT_START,
                                                SCENARIO_OPTIONS, START_MODES, add_run_arguments, rejoin_note)
from agent_runtime.contract.zenoh_options import add_zenoh_arguments
from agent_runtime.core.errors import ConsensusError
from agent_runtime.system.outputs import Output
from viewer.sinks import add_viewer_arguments


def cmd_run(args) -> int:
    import dataclasses

    from agent_runtime.launch.launcher import LaunchOptions, launch, new_run_id
    from viewer.sinks import check_sinks, sinks_from_args, viewer_argv

    spec = load(args)
    run_id = run_id_of(args, new_run_id(spec.name))
    folder = RunFolder(Path(args.runs_dir), run_id)
    if not folder.inside_runs_dir():
        raise ConsensusError(f"--run-id {run_id}: its folder {folder.path} would not be inside --runs-dir "
                             f"{folder.runs_dir}")
    sinks = sinks_from_args(args, run_id, default_dir=folder.runs_dir)
    # every path the run writes, tried now: a monitor that cannot write its file would die after the start
    check_writable([Output(folder.path, "--runs-dir", folder=True),
                    Output(sinks.save, "--out", keep=None if args.force else "pass --force to overwrite it"),
                    Output(args.design_cache, "--design-cache", folder=True)], args.scenario)
    check_sinks(sinks)  # before any process starts: a viewer that cannot work is one line and exit 2
    server = None
    if sinks.serve:  # first thing: the URL works from now on, before the monitor and the agents exist
        from viewer.server import WebViewerServer

        folder.path.mkdir(parents=True, exist_ok=True)
        server = WebViewerServer.start(sinks, folder.viewer_server_log)
        for line in server.lines() + [serving_text(sinks.serve_linger)]:
            print(line, file=sys.stderr, flush=True)
        sinks = dataclasses.replace(sinks, serve_url=server.grpc_url)
    try:
        # with live viewers, agents start only once the monitor's viewer took the recording
        opts = LaunchOptions(run=run_options(args, run_id), folder=folder, rrd=sinks.save,
                             viewer_args=tuple(viewer_argv(sinks)), own_router=not args.connect,
                             agent_mode=args.agent_mode, insecure=args.insecure, check_reference=not args.no_check,
                             live_viewers=sinks.live(), start=args.start, sites=args.sites)
        if args.insecure:
            print("warning: --insecure: plain TCP, no authentication: any process that reaches the router can read "
                  "and forge this run's messages", file=sys.stderr)
            if spec.open_membership:
                print(f"warning: {rejoin_note(opts.run.with_(secure=None))}", file=sys.stderr)
        code = launch(opts, spec).exit_code
        if server is not None and code != ExitCode.INTERRUPTED and sinks.serve_linger > 0:
            print(f"serving run {run_id} at {server.web_url} {linger_text(sinks.serve_linger)}", file=sys.stderr,
                  flush=True)
            print(f"viewer server {server.linger(sinks.serve_linger)}", file=sys.stderr)
        return code
    finally:
        if server is not None:
            server.stop()


def _site_count(text: str) -> int:
    import argparse

    if not text.isdigit() or int(text) < 1:
        raise argparse.ArgumentTypeError(f"expected a whole number of sites, 1 or more; got {text!r}")
    return int(text)


def register(command, common) -> None:
    """Add the subcommand: ``command(name, **kw)`` makes its subparser, ``common`` holds the shared flags."""
    p = command("run", help="run a scenario: one process per agent plus the monitor",
                description="Spawn one agent process per agent and the monitor, show progress, print a summary "
                            "(final outputs, the target, the largest error, the drift of the invariant sum, the "
                            "deviation from the in-process reference). Exit code 0 only when every agent finished, "
                            "the numbers equal the reference, nothing was rejected and the recording is complete; "
                            "1 otherwise (the summary says why); 2 for a refused scenario or option. The launcher "
                            "opens its own Zenoh router on a free loopback port with mutual TLS and a default-deny "
                            "access-control policy (a fresh CA per run); with --connect the agents and the monitor "
                            "join that router instead.")
    scenario_args(p)
    run_id_arg(p, "default: <scenario name>-<time>-<random>")
    p.add_argument("--runs-dir", default=DEFAULT_RUNS_DIR,
                   help=f"where recordings and logs go (default: {DEFAULT_RUNS_DIR}/)")
    p.add_argument("--force", action="store_true", help="overwrite --out if it exists")
    p.add_argument("--no-check", action="store_true", help="skip the comparison with the in-process reference")
    p.add_argument("--insecure", action="store_true",
                   help="plain TCP without certificates or access control (prints a warning)")
    p.add_argument("--agent-mode", choices=AGENT_MODES, default=DEFAULT_AGENT_MODE,
                   help="how the agents exchange their stage values: as peers, each linked directly to its "
                        "neighbours only (with TLS each link is mutually authenticated and each agent's own "
                        "default-deny policy takes z/j only from agent j's certificate), or as clients of the "
                        "router (every message goes through it); tokens, telemetry and events go through the "
                        "router either way (default %(default)s)")
    p.add_argument("--start", choices=START_MODES, default=DEFAULT_START,
                   help="how the agent processes start: forked by one fork server that imported their code once "
                        "(before any certificate or session of the run exists; each child reseeded, its signals, "
                        "descriptors and logging its own), or each exec'd as a fresh `consensus agent` "
                        "(default %(default)s)")
    p.add_argument("--sites", type=_site_count, default=1, metavar="K",
                   help="rehearse a deployment on K sites on this machine: K routers on loopback, each with the "
                        "access-control policy of its own site's agents and linked to the others, as `consensus "
                        "secure init --site` lays them out; the agents split in id order into K blocks, each a "
                        "client of its own site's router, the monitor and the launcher on the first site "
                        "(secure mode only; default %(default)s: one router)")
    add_run_arguments(p, [n for n in AGENT_OPTIONS if n not in SCENARIO_OPTIONS
                          and n not in ("secure", "links", "direct_table")])
    add_viewer_arguments(p)
    add_zenoh_arguments(p, default_mode="client")
    p.set_defaults(func=cmd_run)
