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

With ``--all-into DIR`` it is the launcher's *designs ahead*: started before
the agents, it computes every distinct (plant, options) of the run into the
design cache DIR in this one process, scipy imported once, by the cache's own
protocol (the key's lock, a design slot, the checked file), so an agent that
starts later finds its design there (checked against its own plant and
options, as any cached design) instead of starting a design process of its
own.  It only saves time: an agent whose design is not there yet (its lock
free, no file) computes its own as before, and one whose design is being
computed waits for it.  A refusal is stored like a design (each agent with
that plant reports it); anything else is left to the agents.

    python -m agent_runtime.agent.design_process SCENARIO --id I [--controller KIND] [--t-final T]
    python -m agent_runtime.agent.design_process SCENARIO --all-into DIR [--controller KIND] [--t-final T]
"""
from __future__ import annotations

import argparse
import logging
import signal
import sys
import time

from agent_runtime.contract import protocol
from agent_runtime.contract.exit_codes import ExitCode
from agent_runtime.contract.run_options import SCENARIO_OPTIONS, add_run_arguments
from agent_runtime.core.errors import ConsensusError

AHEAD_TIMEOUT = 300.0  # s each wait of the designs ahead may take (a key's lock, a slot): the agents' own bound


def designs_ahead(spec, directory: str) -> dict[str, int]:
    """Every agent's design into the cache ``directory``, in id order, in this process: how many were computed,
    already there (another agent's plant and options, or an agent was first) and refused."""
    from agent_runtime.agent.design_cache import DesignRefused, cached_design
    from agent_runtime.core.agent_designs import design_one_body

    counts = {"computed": 0, "there": 0, "refused": 0}
    for agent in spec.agents:
        def compute(agent=agent):
            try:
                dyn, body = design_one_body(agent)
            except ConsensusError as err:  # what the design process of this agent would say (exit status 2)
                raise DesignRefused.said(f"agent {agent.id}", str(err)) from None
            return dyn.to_dict(), body
        try:
            got = cached_design(directory, agent.id, agent.plant, agent.options, compute, timeout=AHEAD_TIMEOUT)
        except DesignRefused:
            counts["refused"] += 1
            continue
        counts["computed" if got.computed else "there"] += 1
    return counts


def main(argv: list[str] | None = None) -> int:
    # The agent process blocks its stop signals and this child inherits the mask: unblock, so
    # that stopping the agent during its design stops this process too.
    signal.pthread_sigmask(signal.SIG_UNBLOCK, {signal.SIGTERM, signal.SIGINT})
    ap = argparse.ArgumentParser(prog="python -m agent_runtime.agent.design_process")
    ap.add_argument("scenario")
    who = ap.add_mutually_exclusive_group(required=True)
    who.add_argument("--id", type=int, help="design this agent: the numbers on stdout")
    who.add_argument("--all-into", metavar="DIR", help="every distinct design of the run into this design cache")
    add_run_arguments(ap, SCENARIO_OPTIONS)
    args = ap.parse_args(argv)
    if args.all_into is not None:
        return _ahead(args)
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


def _ahead(args) -> int:
    logging.basicConfig(level=logging.INFO, stream=sys.stderr, datefmt="%H:%M:%S",
                        format="%(asctime)s.%(msecs)03d designs ahead %(message)s")
    t0 = time.monotonic()
    try:
        from agent_runtime.core.scenario import load_scenario

        spec = load_scenario(args.scenario, controller=args.controller, t_final=args.t_final, timing=args.timing)
        counts = designs_ahead(spec, args.all_into)
    except ConsensusError as err:  # each agent then designs its own and says what is wrong
        logging.error("stopped: %s", err)
        return ExitCode.FAILED
    logging.info("designs: %d computed, %d already there, %d refused (stored for their agents), in %.2f s",
                 counts["computed"], counts["there"], counts["refused"], time.monotonic() - t0)
    return ExitCode.OK


if __name__ == "__main__":
    sys.exit(main())
