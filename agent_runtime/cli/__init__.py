"""The ``consensus`` command: one entry point, one subcommand per job.

    consensus run SCENARIO          all agents as processes + the monitor (the main job)
    consensus scenarios             the bundled scenarios (SCENARIO may be one's name: consensus run paper)
    consensus design SCENARIO       check the scenario, design every agent, print the reports
    consensus simulate SCENARIO     the in-process reference simulation (no Zenoh)
    consensus agent SCENARIO --id I one agent process (start one per terminal or machine)
    consensus monitor SCENARIO      the monitor process: telemetry -> Rerun recording
    consensus router                a Zenoh router for agents on several machines
    consensus secure init SCENARIO DIR   certificates and configs for a run across machines
    consensus export RUN.rrd        the recording as a tidy CSV / Parquet table
    consensus plot RUN.rrd ...      the paper's figure fig:simu as a PNG
    consensus screenshot RUN.rrd    what the Rerun viewer shows, as a PNG (headless)

Each subcommand is a module of this package with ``register(command, common)``
(its flags) and its ``cmd_*`` function; this module only assembles the parser
and maps exceptions to exit codes (``contract/exit_codes.py``).  The options every process of a run shares
are defined once in ``contract/run_options.py``; the Zenoh flags once in
``contract/zenoh_options.py``; the viewer flags once in ``viewer/sinks.py``.
Common flags (``-v``) work before or after the subcommand.
"""
from __future__ import annotations

import argparse
import logging
import sys

from agent_runtime.cli import (agent, design, export, leave, monitor, plot, router, run, scenarios, screenshot, secure,
                               simulate)
from agent_runtime.contract.exit_codes import ExitCode
from agent_runtime.core.errors import AgentFault, ConsensusError

EPILOG = """examples:
  consensus run scenarios/paper.toml                      # 4 agent processes, writes runs/<run-id>.rrd
  consensus run paper                                     # the same bundled scenario, from any directory
  consensus scenarios                                     # the bundled scenarios, one line each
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


def _common() -> argparse.ArgumentParser:
    """Flags every subcommand takes, before or after its name."""
    p = argparse.ArgumentParser(add_help=False)
    p.add_argument("-v", "--verbose", action="store_true", default=argparse.SUPPRESS, help="debug logging")
    return p


#: the subcommands, in the order ``--help`` lists them; each module has ``register`` and its ``cmd_*``
COMMANDS = (run, scenarios, design, simulate, agent, monitor, router, leave, secure, export, plot, screenshot)


def build_parser() -> argparse.ArgumentParser:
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

    for module in COMMANDS:
        module.register(command, common)
    return ap


def main(argv: list[str] | None = None) -> int:
    from agent_runtime.system.processes import pin_own_code

    pin_own_code()  # before any child: every process of a run imports this code
    args = build_parser().parse_args(argv)
    who = {"agent": f"agent {getattr(args, 'id', '')}", "monitor": "monitor"}.get(args.command, "consensus")
    logging.basicConfig(level=logging.DEBUG if getattr(args, "verbose", False) else logging.INFO, stream=sys.stderr,
                        format=f"%(asctime)s.%(msecs)03d {who} %(levelname)s %(message)s", datefmt="%H:%M:%S")
    try:
        return args.func(args)
    except ConsensusError as err:
        print(f"error: {err}", file=sys.stderr)
        return ExitCode.INVALID
    except AgentFault as err:
        print(f"error: {err}", file=sys.stderr)
        return ExitCode.FAULT
    except ConnectionError as err:
        print(f"error: {err}", file=sys.stderr)
        return ExitCode.TRANSPORT


if __name__ == "__main__":
    sys.exit(main())
