"""The short-lived design process of one agent.

An agent computes its interface from its own plant alone (the paper's
decentralized construction), but the design needs scipy (and python-control
for pole placement, cvxpy for the static certificate: ``design.py`` imports
each only where it is used), which would make every stepping process 60-140
MB larger.  So the agent runs this module as a child process
(``run_options.design_argv``), reads the numbers back
(``protocol.pack_design`` on stdout: the closed loop and the report's body,
which the agent titles with its own name) and the child exits, taking those
libraries with it.  With ``--design-cache`` the agent runs it only if no
agent with the same plant and options did (``design_cache.py``).

    python -m agent_runtime.agent.design_process SCENARIO --id I [--controller KIND] [--t-final T]
"""
from __future__ import annotations

import argparse
import signal
import sys

from agent_runtime.contract import protocol
from agent_runtime.contract.exit_codes import ExitCode
from agent_runtime.contract.run_options import SCENARIO_OPTIONS, add_run_arguments
from agent_runtime.core.errors import ConsensusError


def main(argv: list[str] | None = None) -> int:
    # The agent process blocks its stop signals and this child inherits the mask: unblock, so
    # that stopping the agent during its design stops this process too.
    signal.pthread_sigmask(signal.SIG_UNBLOCK, {signal.SIGTERM, signal.SIGINT})
    ap = argparse.ArgumentParser(prog="python -m agent_runtime.agent.design_process")
    ap.add_argument("scenario")
    ap.add_argument("--id", type=int, required=True)
    add_run_arguments(ap, SCENARIO_OPTIONS)
    args = ap.parse_args(argv)
    try:
        from agent_runtime.core.agent_designs import design_one_body
        from agent_runtime.core.scenario import load_scenario

        spec = load_scenario(args.scenario, controller=args.controller, t_final=args.t_final, timing=args.timing)
        dyn, body = design_one_body(spec.agent(args.id))
    except ConsensusError as err:
        print(str(err), file=sys.stderr)
        return ExitCode.INVALID  # the agent keeps this answer about its plant (design_cache.DesignRefused)
    sys.stdout.buffer.write(protocol.pack_design(dyn.to_dict(), body, spec.digest))
    sys.stdout.buffer.flush()
    return ExitCode.OK


if __name__ == "__main__":
    sys.exit(main())
