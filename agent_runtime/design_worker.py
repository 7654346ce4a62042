"""The short-lived design process of one agent.

An agent computes its interface from its own plant alone (the paper's
decentralized construction), but the design needs scipy, python-control and
cvxpy, which would make every stepping process ~150 MB.  So the agent runs
this module as a child process, reads the numbers back (msgpack on stdout),
and the child exits, taking those libraries with it.

    python -m agent_runtime.design_worker SCENARIO --id I [--controller KIND]
"""
from __future__ import annotations

import argparse
import sys

from typing import TYPE_CHECKING

import msgpack

from agent_runtime.errors import ConsensusError

if TYPE_CHECKING:
    from agent_runtime.control_law import LocalDynamics
    from agent_runtime.scenario import AgentSpec, ScenarioSpec


def design_one(agent: "AgentSpec") -> tuple["LocalDynamics", str]:
    """The interface of one agent from its own plant alone: its closed loop and its report."""
    from agent_runtime.control_law import LocalDynamics
    from agent_runtime.design import design_agent, design_report

    design = design_agent(agent.plant, agent.options)
    return LocalDynamics.from_design(agent.id, agent.plant, design), design_report(agent.plant, design)


def design_network(spec: "ScenarioSpec") -> dict[int, tuple["LocalDynamics", str]]:
    """Every agent's design (in one process: for the reference simulation and ``consensus design``).

    Problems of all agents are collected into one error.
    """
    from agent_runtime.errors import DesignError

    out: dict[int, tuple] = {}
    problems: list[str] = []
    for agent in spec.agents:
        try:
            out[agent.id] = design_one(agent)
        except ConsensusError as err:
            problems.extend(err.problems)
    if problems:
        raise DesignError(problems, header=f"{spec.source}: the design failed for some agents")
    return out


def design_payload(scenario: str, agent_id: int, controller: str | None, t_final: float | None) -> dict:
    from agent_runtime.scenario import load_scenario

    spec = load_scenario(scenario, controller=controller, t_final=t_final)
    dyn, report = design_one(spec.agent(agent_id))
    return {"dynamics": dyn.to_dict(), "report": report, "digest": spec.digest}


def main(argv: list[str] | None = None) -> int:
    import signal

    # The agent process blocks its stop signals and this child inherits the mask: unblock, so
    # that stopping the agent during its design stops this process too.
    signal.pthread_sigmask(signal.SIG_UNBLOCK, {signal.SIGTERM, signal.SIGINT})
    ap = argparse.ArgumentParser(prog="python -m agent_runtime.design_worker")
    ap.add_argument("scenario")
    ap.add_argument("--id", type=int, required=True)
    ap.add_argument("--controller")
    ap.add_argument("--t-final", type=float)
    args = ap.parse_args(argv)
    try:
        payload = design_payload(args.scenario, args.id, args.controller, args.t_final)
    except ConsensusError as err:
        print(str(err), file=sys.stderr)
        return 2
    sys.stdout.buffer.write(msgpack.packb(payload))
    sys.stdout.buffer.flush()
    return 0


if __name__ == "__main__":
    sys.exit(main())
