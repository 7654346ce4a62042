"""``consensus agent SCENARIO --id I``: one agent process (its imports stay light: no scipy, no rerun)."""
from __future__ import annotations

import logging
import os
import sys

from agent_runtime.cli.common import (check_writable, default_run_id, run_id_arg, run_id_of, run_options, scenario_args,
                                      warn_insecure)
from agent_runtime.contract.run_options import AGENT_OPTIONS, SCENARIO_OPTIONS, add_run_arguments
from agent_runtime.contract.zenoh_options import add_zenoh_arguments
from agent_runtime.system.outputs import Output


def cmd_agent(args) -> int:
    import signal

    # Before numpy starts its BLAS threads: a stop signal must reach only the thread that waits
    # for it (agent.main.stop_on_signals), never kill the process through a thread that does not.
    signal.pthread_sigmask(signal.SIG_BLOCK, {signal.SIGTERM, signal.SIGINT})
    from agent_runtime.agent.agent import AgentConfig
    from agent_runtime.agent.main import run_agent

    run_id = run_id_of(args, default_run_id(args))
    check_writable([Output(args.result, "--result"), Output(args.steps_log, "--steps-log"),
                    Output(args.design_cache, "--design-cache", folder=True)], args.scenario)
    warn_insecure(args, f"agent {args.id}")
    code = run_agent(AgentConfig(run=run_options(args, run_id), agent_id=args.id, result=args.result,
                                 steps_log=args.steps_log))
    # The session is closed and the result written: leave at once. A normal interpreter exit
    # was measured to add about a second (tearing down zenoh's threads).
    logging.shutdown()
    sys.stdout.flush()
    sys.stderr.flush()
    os._exit(code)


def register(command, common) -> None:
    """Add the subcommand: ``command(name, **kw)`` makes its subparser, ``common`` holds the shared flags."""
    p = command("agent", help="one agent process",
                description="Run one agent: design its interface from its own plant, wait at the start barrier for "
                            "every agent (and the monitor), then step in lockstep with its in-neighbours over Zenoh. "
                            "Exit code 0 done, 2 refused input, 3 fault (the message names the neighbour), "
                            "4 no Zenoh session, 130 stopped.")
    scenario_args(p)
    p.add_argument("--id", type=int, required=True, help="the agent id in the scenario")
    run_id_arg(p, "default: the scenario file's stem; every agent of a run must use the same")
    p.add_argument("--result", metavar="FILE", help="write a JSON result (status, final state, counters)")
    p.add_argument("--steps-log", metavar="FILE", help="timing async: write the step log (what the agent computed and "
                                                       "which neighbour values it used), which `consensus run` replays")
    add_run_arguments(p, [n for n in AGENT_OPTIONS if n not in SCENARIO_OPTIONS])
    add_zenoh_arguments(p, default_mode="client")
    p.set_defaults(func=cmd_agent)
