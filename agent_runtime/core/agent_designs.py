"""The design of each agent of a scenario, from its own plant alone (the paper's decentralized step).

``design_one`` is one agent's design and report, ``design_one_body`` what one
agent's design process computes (the report without the header that names
the agent: agents with the same plant share it); ``design_network`` designs
every agent in one process (for the in-process reference and ``consensus
design``), listing the problems of all agents in one error.
"""
from __future__ import annotations

from typing import TYPE_CHECKING

from agent_runtime.core.errors import ConsensusError, DesignError

if TYPE_CHECKING:
    from agent_runtime.core.control_law import LocalDynamics
    from agent_runtime.core.scenario import AgentSpec, ScenarioSpec


def design_one(agent: "AgentSpec") -> tuple["LocalDynamics", str]:
    """The interface of one agent from its own plant alone: its closed loop and its report."""
    from agent_runtime.core.design import titled_report

    dyn, body = design_one_body(agent)
    return dyn, titled_report(agent.plant.label, agent.controller, body)


def design_one_body(agent: "AgentSpec") -> tuple["LocalDynamics", str]:
    """Like :func:`design_one`, with the report's body only (``design.report_body``: it names no agent)."""
    from agent_runtime.core.control_law import LocalDynamics
    from agent_runtime.core.design import design_agent, report_body

    design = design_agent(agent.plant, agent.options)
    return LocalDynamics.from_design(agent.id, agent.plant, design), report_body(agent.plant, design)


def design_network(spec: "ScenarioSpec") -> dict[int, tuple["LocalDynamics", str]]:
    """Every agent's design, in this process; problems of all agents in one ``DesignError``."""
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


def dynamics_of(spec: "ScenarioSpec") -> dict[int, "LocalDynamics"]:
    """Only the closed loops of ``design_network`` (what the reference simulation needs)."""
    return {i: d for i, (d, _) in design_network(spec).items()}
