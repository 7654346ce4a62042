"""The agent process's entry: load, design, run; signals to a thread of their own; the exit code."""
from __future__ import annotations

import logging
import signal
import threading

from agent_runtime.agent.agent import Agent, AgentConfig, Stopped
from agent_runtime.agent.link import check_direct
from agent_runtime.agent.own_design import own_design
from agent_runtime.contract.exit_codes import ExitCode
from agent_runtime.contract.protocol import AgentResult, AgentStatus, FaultKind
from agent_runtime.contract.run_options import faults_of
from agent_runtime.core.errors import AgentFault, ConsensusError
from agent_runtime.core.scenario import load_scenario
from agent_runtime.transport.zenoh_session import use_agent_threads

log = logging.getLogger("consensus.agent")

STOP_SIGNALS = {signal.SIGTERM, signal.SIGINT}


def block_stop_signals() -> None:
    """Before any thread starts (numpy's BLAS threads included): a stop signal must reach only the thread
    that waits for it, never kill the process through a thread that does not."""
    signal.pthread_sigmask(signal.SIG_BLOCK, STOP_SIGNALS)


def stop_on_signals(agent: Agent) -> None:
    """Deliver SIGTERM/SIGINT to a thread of their own, which wakes the stepping loop.

    A Python signal handler runs only when the main thread returns to the
    interpreter; so the signals are blocked in every thread and taken with
    ``sigwait`` here.
    """
    block_stop_signals()  # in case the caller did not

    def wait() -> None:
        signum = signal.sigwait(STOP_SIGNALS)
        agent.stop(Stopped(f"agent {agent.i}: stopped by {signal.Signals(signum).name} at step {agent.step}",
                           FaultKind.STOPPED))

    threading.Thread(target=wait, name="signals", daemon=True).start()


def run_agent(cfg: AgentConfig) -> ExitCode:
    """Entry point of ``consensus agent``: returns the process exit code."""
    result = AgentResult(agent=cfg.agent_id)
    try:
        spec = load_scenario(cfg.run.scenario, controller=cfg.run.controller, t_final=cfg.run.t_final,
                           timing=cfg.run.timing)
        spec.agent(cfg.agent_id)
        if spec.is_async:
            faults_of(cfg.run, spec.ids)  # every problem with the fault options, before anything starts
        check_direct(cfg.run, cfg.agent_id, spec.ids)
        dyn, report = own_design(cfg.run, cfg.agent_id, spec)
    except ConsensusError as err:
        log.error("%s", err)
        result.status, result.error = AgentStatus.INVALID, str(err)
        result.write(cfg.result)
        return ExitCode.INVALID
    if spec.is_async:
        from agent_runtime.agent.async_loop import AsyncAgentProcess

        agent = AsyncAgentProcess(cfg, spec, dyn, report)
    else:
        use_agent_threads()  # before its first session (zenoh reads it once); async agents keep zenoh's pools
        agent = Agent(cfg, spec, dyn, report)
    stop_on_signals(agent)
    try:
        agent.run()
        return ExitCode.OK
    except Stopped as stopped:
        log.warning("%s", stopped)
        return ExitCode.INTERRUPTED
    except AgentFault as fault:
        log.error("%s", fault)
        return ExitCode.FAULT
    except ConnectionError as err:
        log.error("agent %d: %s", cfg.agent_id, err)
        agent.result.status, agent.result.error = AgentStatus.FAULT, str(err)
        agent.result.fault = FaultKind.TRANSPORT
        agent.result.write(cfg.result)
        return ExitCode.TRANSPORT
