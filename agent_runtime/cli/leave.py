"""``consensus leave RUN_ID --id I``: one agent of a running run leaves (open membership)."""
from __future__ import annotations

from pathlib import Path

from agent_runtime.cli.common import run_id_of
from agent_runtime.contract.exit_codes import ExitCode
from agent_runtime.contract.run_folder import DEFAULT_RUNS_DIR, AgentProcesses, RunFolder
from agent_runtime.core.errors import ConsensusError


def cmd_leave(args) -> int:
    """SIGTERM to one agent of a run `consensus run` started: with open membership it announces its last step.

    Only to the process recorded for that agent, if it still is that process (``AgentProcesses``):
    a pid left over from an ended run may belong to anything by now.
    """
    import signal

    from agent_runtime.system.processes import signal_process

    run_id = run_id_of(args, "")
    agents = AgentProcesses.read(RunFolder(Path(args.runs_dir), run_id).agents, run_id)
    ident = agents.agents.get(args.id)
    if ident is None:
        raise ConsensusError(f"run {run_id!r} has no agent {args.id}; its agents are {sorted(agents.agents)}")
    why = agents.entry_problem(args.id) or signal_process(ident, signal.SIGTERM)
    if why is not None:
        raise ConsensusError(f"agent {args.id} of run {run_id!r}: {why}; nothing was signalled")
    print(f"asked agent {args.id} of run {run_id!r} to leave (SIGTERM to pid {ident.pid}); with on_departure = "
          '"continue" it announces its last step and the others go on without it')
    return ExitCode.OK


def register(command, common) -> None:
    """Add the subcommand: ``command(name, **kw)`` makes its subparser, ``common`` holds the shared flags."""
    p = command("leave", help="one agent of a running `consensus run` leaves (open membership)",
                description="Send SIGTERM to agent ID of a run started by `consensus run`. With on_departure = "
                            "\"continue\" the agent announces its last step, its neighbours subtract its flow and "
                            "the run goes on among the survivors (docs/membership.md); with \"stop\" the run stops. "
                            "Only the process recorded for that agent gets the signal, if it still is that process "
                            "(same pid, start time and command line); the record goes when the run ends. "
                            "An agent started by hand leaves the same way on Ctrl-C or SIGTERM.")
    p.add_argument("run_id", metavar="RUN_ID", help="the run's id (its folder under --runs-dir)")
    p.add_argument("--id", type=int, required=True, help="the agent that leaves")
    p.add_argument("--runs-dir", default=DEFAULT_RUNS_DIR,
                   help=f"where `consensus run` put the run (default: {DEFAULT_RUNS_DIR}/)")
    p.set_defaults(func=cmd_leave)
