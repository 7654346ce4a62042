"""``consensus monitor SCENARIO``: the monitor process, telemetry -> Rerun recording."""
from __future__ import annotations

import argparse
import logging
import sys
from pathlib import Path

from agent_runtime.cli.common import (check_writable, default_run_id, linger_text, load, run_id_arg, run_id_of,
                                      run_options, scenario_args, serving_text, warn_insecure)
from agent_runtime.contract.exit_codes import ExitCode
from agent_runtime.contract.protocol import MonitorStatus, MonitorSummary, rows_text
from agent_runtime.contract.run_folder import DEFAULT_RUNS_DIR, RunFolder, ViewerReady
from agent_runtime.contract.run_options import MONITOR_OPTIONS, SCENARIO_OPTIONS, add_run_arguments
from agent_runtime.contract.zenoh_options import add_zenoh_arguments
from agent_runtime.system.outputs import Output
from viewer.sinks import add_viewer_arguments


def cmd_monitor(args) -> int:
    run_id = run_id_of(args, default_run_id(args))
    if args.summary:
        Path(args.summary).unlink(missing_ok=True)  # a summary of an earlier run must not speak for this one
    try:
        return _cmd_monitor(args, run_id)
    except Exception as err:
        if args.summary and not Path(args.summary).exists():  # it stopped before the monitor wrote its own
            from agent_runtime.monitor.process import failure_text

            try:
                MonitorSummary(run=run_id, status=MonitorStatus.FAILED, error=failure_text(err)).write(args.summary)
            except OSError:  # the summary's own path is what was refused: the error says so on the terminal
                pass
        raise


def _cmd_monitor(args, run_id: str) -> int:
    import dataclasses
    import signal

    from viewer.sinks import check_sinks, sinks_from_args

    spec = load(args)
    sinks = sinks_from_args(args, run_id)
    check_writable([Output(sinks.save, "--out", keep=None if args.force else "pass --force to overwrite it"),
                    Output(args.summary, "--summary")], args.scenario)
    check_sinks(sinks)  # a viewer that cannot work is one line and exit 2, before anything starts
    warn_insecure(args, "monitor")
    opts = run_options(args, run_id)
    role_entries = ()
    if opts.secure:
        from agent_runtime.transport.security import MONITOR, load_bundle

        role_entries = load_bundle(Path(opts.secure), roles=[MONITOR]).config_entries(MONITOR)
    mlog = logging.getLogger("consensus.monitor")

    def interrupt(signum, frame):  # the monitor's loop polls, so this runs at once; run() closes the file
        raise KeyboardInterrupt

    signal.signal(signal.SIGTERM, interrupt)
    signal.signal(signal.SIGINT, interrupt)
    server = None
    try:
        if sinks.serve and not sinks.serve_url:  # on its own (not under consensus run): host the run itself
            from viewer.server import WebViewerServer

            runs_dir = Path(sinks.save).parent if sinks.save else Path(DEFAULT_RUNS_DIR)
            server = WebViewerServer.start(sinks, RunFolder(runs_dir, run_id).monitor_server_log)
            for line in server.lines() + [serving_text(sinks.serve_linger)]:
                print(f"monitor: {line}", file=sys.stderr, flush=True)
            sinks = dataclasses.replace(sinks, serve_url=server.grpc_url)
        return _monitor(args, spec, run_id, sinks, opts, role_entries, mlog, server)
    except KeyboardInterrupt:
        print("monitor: stopped before the recording began", file=sys.stderr)
        return ExitCode.INTERRUPTED
    finally:
        if server is not None:
            server.stop()


def _monitor(args, spec, run_id, sinks, opts, role_entries, mlog, server) -> int:
    from agent_runtime.monitor.process import Monitor, MonitorConfig

    def factory(target, reports):
        from viewer.recording import AgentInfo, Recording  # Rerun: imported when the recording is made

        infos = [AgentInfo(id=a.id, name=a.name, m=a.plant.m, controller=a.controller,
                           report=reports.get(a.id, "(design report not received yet)")) for a in spec.agents]
        rec = Recording(run_id=run_id, scenario_name=spec.name, agents=infos, average=target,
                        average_label=spec.target_label, sinks=sinks, t_final=spec.t_final,
                        asynchronous=spec.is_async)
        for what, url in rec.urls.items():
            mlog.info("monitor: live viewer (%s): %s", what, url)
        if args.ready_file:  # the launcher starts the agents once this file exists
            ViewerReady(urls=rec.urls).write(args.ready_file)
        return rec

    # a live viewer, or a launcher waiting for the ready file, takes the recording before any agent starts
    first = sinks.live() or bool(args.ready_file)
    mon = Monitor(spec, MonitorConfig.of(opts, summary_path=args.summary, role_entries=tuple(role_entries),
                                         recording_first=first), factory)
    mlog.info("monitor: run %r, waiting for %d agents", run_id, len(spec.agents))
    try:
        summary = mon.run()
    except KeyboardInterrupt:
        print(f"monitor: stopped; the recording holds what arrived -> {sinks.save or 'the viewer'}", file=sys.stderr)
        return ExitCode.INTERRUPTED
    where = sinks.save or "the viewer"
    print(f"monitor: recording {summary.verdict()} -> {where}; rows per agent "
          f"{rows_text(summary.rows)}" + (f"; conflicts {summary.conflicts}" if summary.conflicts else "")
          + (f"; viewer: {summary.viewer_error}" if summary.viewer_error else ""), file=sys.stderr)
    if server is not None and sinks.serve_linger > 0:
        print(f"monitor: serving the run at {server.web_url} {linger_text(sinks.serve_linger)}", file=sys.stderr,
              flush=True)
        print(f"monitor: viewer server {server.linger(sinks.serve_linger)}", file=sys.stderr)
    return ExitCode.OK if summary.clean and not summary.viewer_error else ExitCode.FAILED  # a refused message fails it, as under `run`


def register(command, common) -> None:
    """Add the subcommand: ``command(name, **kw)`` makes its subparser, ``common`` holds the shared flags."""
    p = command("monitor", help="the monitor: a run's telemetry -> Rerun recording",
                description="Record a run: every step of every agent exactly once, the target, the errors, the "
                            "drift of the invariant sum, the graph and the events. Exit code 0 when the recording "
                            "is complete and nothing was rejected; 1 otherwise (it says why).")
    scenario_args(p)
    run_id_arg(p, "default: the scenario file's stem")
    p.add_argument("--force", action="store_true", help="overwrite --out if it exists")
    p.add_argument("--summary", metavar="FILE", help="write a JSON summary (rows per agent, completeness)")
    # consensus run waits for this file before it starts the agents: the live viewers took the recording
    p.add_argument("--ready-file", metavar="FILE", help=argparse.SUPPRESS)
    add_run_arguments(p, [n for n in MONITOR_OPTIONS if n not in SCENARIO_OPTIONS])
    add_viewer_arguments(p)
    add_zenoh_arguments(p, default_mode="client")
    p.set_defaults(func=cmd_monitor)
