"""This agent's design from its own plant: by its short-lived design process, or shared through the cache.

The design needs scipy (and python-control, cvxpy for some laws), which the
stepping process must not import: it runs ``design_process.py`` as a child and
reads the numbers back (``protocol.unpack_design``: the closed loop and the
report's body, which this agent titles with its own name).  With a design cache
(``RunOptions.design_cache``; ``consensus run`` gives ``<run>/designs``) agents
with the same plant and design options compute it once.
"""
from __future__ import annotations

import logging
import subprocess

from agent_runtime.agent.design_cache import DesignRefused, cached_design
from agent_runtime.contract import protocol
from agent_runtime.contract.exit_codes import ExitCode
from agent_runtime.contract.run_options import RunOptions, design_argv
from agent_runtime.core.control_law import LocalDynamics
from agent_runtime.core.design import titled_report
from agent_runtime.core.errors import ConsensusError, WireError
from agent_runtime.core.scenario import ScenarioSpec
from agent_runtime.system.processes import die_with_parent

log = logging.getLogger("consensus.agent")

DESIGN_TIMEOUT = 300.0  # s for the design process of one agent


def run_design_process(opts: RunOptions, agent_id: int, digest: str) -> tuple[dict, str]:
    """Run the design in a child process, keep only its numbers: (``LocalDynamics.to_dict()``, report body)."""
    try:
        proc = subprocess.run(design_argv(opts, agent_id), capture_output=True, timeout=DESIGN_TIMEOUT,
                              preexec_fn=die_with_parent)
    except subprocess.TimeoutExpired:
        raise ConsensusError(f"agent {agent_id}: the design process did not finish within "
                             f"{DESIGN_TIMEOUT:g} s") from None
    said = proc.stderr.decode(errors="replace").strip()
    if proc.returncode == ExitCode.INVALID:  # the worker's own verdict on this plant and these options
        raise DesignRefused.said(f"agent {agent_id}", said)
    if proc.returncode != ExitCode.OK:
        raise ConsensusError(f"agent {agent_id}: design failed:\n{said}")
    try:
        return protocol.unpack_design(proc.stdout, digest)
    except WireError as err:
        raise ConsensusError(f"agent {agent_id}: the design process answered badly: {err}") from None


def own_design(opts: RunOptions, agent_id: int, spec: ScenarioSpec) -> tuple[LocalDynamics, str]:
    """This agent's closed loop and design report."""
    agent = spec.agent(agent_id)
    if opts.design_cache is None:
        dynamics, body = run_design_process(opts, agent_id, spec.digest)
        return LocalDynamics.from_dict(dynamics), titled_report(agent.plant.label, agent.controller, body)
    got = cached_design(opts.design_cache, agent.id, agent.plant, agent.options,
                        lambda: run_design_process(opts, agent_id, spec.digest), timeout=DESIGN_TIMEOUT)
    if got.computed:
        log.info("agent %d: design computed (design key %s)", agent.id, got.key[:16])
    elif got.origin == agent.plant.label:  # made for this agent ahead of its start (the launcher's designs ahead)
        log.info("agent %d: design made ahead for it, from the design cache (design key %s)", agent.id, got.key[:16])
    else:
        log.info("agent %d: design shared by %s (the same plant and design options, design key %s)", agent.id,
                 got.origin, got.key[:16])
    return LocalDynamics.from_dict(got.dynamics), got.report
