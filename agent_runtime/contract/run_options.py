"""The options every process of one run shares: each default, flag and help text stated once.

``RunOptions`` is what the launcher, an agent, the monitor and the design
process must agree on; its fields' defaults are the run's defaults (the
monitor's ``MonitorConfig`` takes them from here).  ``OPTIONS`` describes each
option's command-line flag; ``add_run_arguments`` adds them to a parser,
``from_args`` reads them back, and ``agent_argv``, ``monitor_argv`` and
``design_argv`` turn them into the argv of a child process (``option_argv``
gives the flags alone), so ``from_args(parse(agent_argv(o, i)))`` gives ``o``
again (tested).
"""
from __future__ import annotations

import argparse
import sys
from collections.abc import Iterable, Sequence
from dataclasses import dataclass, field, fields, replace
from typing import Any

from agent_runtime.contract.zenoh_options import ZenohOptions
from agent_runtime.core.async_faults import FaultSpec, fault_problems, parse_delay_ms
from agent_runtime.core.async_silence import DEFAULT_GRACE, grace_problems
from agent_runtime.core.control_law import CONTROLLERS
from agent_runtime.core.errors import ConsensusError, raise_if
from agent_runtime.core.scenario_schema import TIMINGS

CONTROLLER_CHOICES = CONTROLLERS  # core/control_law.py: the laws an agent can run
TIMING_CHOICES = TIMINGS  # core/scenario_schema.py
ROUTED, DIRECT = "routed", "direct"  # how stage values travel: through the router, or on links between neighbours
LINKS_CHOICES = (ROUTED, DIRECT)
#: ``consensus run --agent-mode``: peers link directly to their neighbours (DIRECT), clients go through the router
#: (ROUTED).  Peers are the default: faster (docs/security-policy-notes.md) and every attack-table row holds
#: (docs/security.md).  ``consensus agent`` keeps ``--links routed``: by hand, a direct link needs endpoints.
AGENT_MODES = ("peer", "client")
DEFAULT_AGENT_MODE = "peer"
#: how ``consensus run`` starts its agents: forked by one fork server that imported their code once
#: (``launch/forks.py``), or each exec'd as its own ``consensus agent`` process
START_MODES = ("fork", "exec")
DEFAULT_START = "fork"


@dataclass(frozen=True)
class RunOptions:
    """What every process of a run must agree on (the scenario's digest covers the scenario itself)."""

    scenario: str
    run_id: str
    controller: str | None = None  # override every agent's controller
    t_final: float | None = None  # override the scenario's horizon
    stage_timeout: float = 5.0
    barrier_timeout: float = 60.0
    realtime: float | None = None  # pace steps at this factor of the wall clock
    telemetry: bool = True
    monitor: bool = True  # agents wait for the monitor at the start barrier
    express: bool = False
    allow_large: bool = False  # accept runs beyond the size bounds of scenario.run_budget
    secure: str | None = None  # a secure bundle directory (security.py); None: plain TCP
    design_cache: str | None = None  # a directory the agents share identical designs in (design_cache.py)
    timing: str | None = None  # override the scenario's timing ("lockstep" | "async"); it changes the digest
    # the asynchronous mode's injected faults (docs/async.md): off unless asked for, seeded apart from x0
    loss: float = 0.0
    delay_ms: str = "0:0"  # "LO:HI" milliseconds (of the run's virtual time), checked by faults_of
    clock_drift: float = 0.0
    fault_seed: int = 0
    #: timing async: wall seconds a neighbour whose token vanished may stay silent before it counts as departed
    silence_grace: float = DEFAULT_GRACE
    links: str = ROUTED  # how stage values travel (ROUTED | DIRECT)
    direct_table: str | None = None  # without a bundle: a JSON file {agent id: endpoint} of the direct listeners
    #: open membership on plain TCP: accept a new process on a departed agent's key (docs/membership.md)
    insecure_rejoin: bool = False
    zenoh: ZenohOptions = field(default_factory=ZenohOptions)

    def with_(self, **changes: Any) -> "RunOptions":
        return replace(self, **changes)


def _positive(text: str) -> float:
    try:
        value = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a number, found {text!r}") from None
    if not value > 0 or value == float("inf"):
        raise argparse.ArgumentTypeError(f"expected a finite number > 0, found {text!r}")
    return value


@dataclass(frozen=True)
class Flag:
    """How one ``RunOptions`` field appears on a command line."""

    name: str  # the RunOptions field
    flag: str
    help: str
    kind: str = "value"  # "value" | "true" (store_true) | "false" (store_false)
    type: Any = None
    metavar: str | None = None
    choices: Sequence[str] | None = None

    def add(self, parser: argparse.ArgumentParser | argparse._ArgumentGroup, default: Any) -> None:
        dest = self.name
        text = self.help.format(default=default)
        if self.kind == "true":
            parser.add_argument(self.flag, dest=dest, action="store_true", default=False, help=text)
        elif self.kind == "false":
            parser.add_argument(self.flag, dest=dest, action="store_false", default=True, help=text)
        else:
            parser.add_argument(self.flag, dest=dest, type=self.type, metavar=self.metavar, choices=self.choices,
                                default=default, help=text)

    def argv(self, value: Any, default: Any) -> list[str]:
        if value == default:
            return []
        if self.kind in ("true", "false"):
            return [self.flag]
        return [self.flag, repr(value) if isinstance(value, float) else str(value)]


#: Every shared option's flag, once.  Help texts may use {default}.
OPTIONS: dict[str, Flag] = {f.name: f for f in (
    Flag("controller", "--controller", "use this controller for every agent (ctr:state, ctr:output, "
         "thm:static-output), overriding the file", choices=CONTROLLER_CHOICES),
    Flag("t_final", "--t-final", "override the scenario's final time", type=_positive, metavar="T"),
    Flag("stage_timeout", "--stage-timeout", "an agent stops when an in-neighbour's stage value is S seconds "
         "late (default {default:g})", type=_positive, metavar="S"),
    Flag("barrier_timeout", "--barrier-timeout", "give up when not every process is at the start barrier "
         "after S seconds (default {default:g})", type=_positive, metavar="S"),
    Flag("realtime", "--realtime-factor", "pace the steps at FACTOR x the wall clock (1 = real time) without "
         "changing the numbers; see also --realtime", type=_positive, metavar="FACTOR"),
    Flag("telemetry", "--no-telemetry", "agents send no telemetry, so there is no monitor and no recording "
         "(benchmarks)", kind="false"),
    Flag("monitor", "--no-monitor", "agents start without waiting for a monitor (no recording)", kind="false"),
    Flag("express", "--express", "send each stage message at once instead of through zenoh's batching "
         "(measured no faster here: BENCHMARKS.md)", kind="true"),
    Flag("allow_large", "--allow-large", "accept a run beyond the size bounds (steps, memory) instead of "
         "refusing it up front", kind="true"),
    Flag("secure", "--secure", "a secure bundle directory (`consensus secure init`): mutual TLS with this "
         "process's certificate and the run's access-control policy", metavar="DIR"),
    Flag("timing", "--timing", "override the scenario's timing: lockstep (every RK4 stage a barrier, bit-identical to "
         "the in-process reference) or async (own clocks, own steps, never waiting; cumulative flows keep the exact "
         "average: docs/async.md)", choices=TIMING_CHOICES),
    Flag("loss", "--loss", "timing async: drop each message with probability P (default {default:g})", type=float,
         metavar="P"),
    Flag("delay_ms", "--delay-ms", "timing async: delay each message uniformly in [LO, HI] milliseconds, which "
         "reorders them (default {default})", metavar="LO:HI"),
    Flag("clock_drift", "--clock-drift", "timing async: each agent's clock runs at a rate off by up to +-D, e.g. "
         "0.01 (default {default:g})", type=float, metavar="D"),
    Flag("fault_seed", "--fault-seed", "timing async: seeds the faults, apart from the scenario's own seed that "
         "draws x0 (default {default})", type=int, metavar="N"),
    Flag("silence_grace", "--silence-grace", "timing async: a neighbour whose liveliness token vanished counts as "
         "departed only after S wall seconds without a message of it (a link cut longer than the zenoh lease "
         "vanishes the token of a live neighbour; a crash looks the same); then on_departure acts "
         "(default {default:g})", type=_positive, metavar="S"),
    Flag("design_cache", "--design-cache", "agents with the same plant and design options compute their design "
         "once, sharing it in DIR, and at most one design process per core runs at once (consensus run gives "
         "<run folder>/designs)", metavar="DIR"),
    Flag("links", "--links", "how the stage values travel: 'routed' through the router, or 'direct' on a link to "
         "each neighbour (a peer session of the agent's own, mutually authenticated with --secure, that accepts "
         "z/j only from agent j's certificate); tokens, telemetry and events always go through the router "
         "(default {default})", choices=LINKS_CHOICES),
    Flag("direct_table", "--direct-table", "with --links direct and without --secure: a JSON file "
         "{{\"<agent id>\": \"<endpoint>\"}} naming every agent's direct listener (a bundle holds them otherwise)",
         metavar="FILE"),
    Flag("insecure_rejoin", "--allow-insecure-rejoin", "open membership without --secure: accept a new process "
         "on the key of an agent that left as that agent rejoining; nothing proves it is (any process that reaches "
         "the router can claim it), so by default such a rejoin is refused", kind="true"),
)}

def rejoin_note(opts: RunOptions) -> str | None:
    """What open membership cannot protect on plain TCP, in one line (None in secure mode: a certificate proves it).

    A new process on a departed agent's key is that agent's rejoin only if something proves who it is.
    """
    if opts.secure:
        return None
    if opts.insecure_rejoin:
        return ("--allow-insecure-rejoin on plain TCP: any process that reaches the router can rejoin as an agent "
                "that left and set the survivors' numbers")
    return ("open membership on plain TCP: an agent that left cannot rejoin (nothing proves that a new process on "
            "its key is that agent; --secure does); --allow-insecure-rejoin accepts one at that risk")


SCENARIO_OPTIONS = ("controller", "t_final", "timing", "allow_large")
FAULT_OPTIONS = ("loss", "delay_ms", "clock_drift", "fault_seed")
AGENT_OPTIONS = SCENARIO_OPTIONS + ("stage_timeout", "barrier_timeout", "realtime", "telemetry", "monitor",
                                    "express", "secure", "design_cache", "links", "direct_table",
                                    "insecure_rejoin", "silence_grace") + FAULT_OPTIONS
MONITOR_OPTIONS = SCENARIO_OPTIONS + ("stage_timeout", "barrier_timeout", "secure", "insecure_rejoin")
_DEFAULTS = {f.name: f.default for f in fields(RunOptions) if f.name in OPTIONS}


def add_run_arguments(parser: argparse.ArgumentParser, names: Iterable[str],
                      group: str | None = "run options") -> None:
    """Add the flags of ``names`` (see ``OPTIONS``) to ``parser``."""
    target = parser.add_argument_group(group) if group else parser
    names = list(names)
    for name in names:
        OPTIONS[name].add(target, _DEFAULTS[name])
    if "realtime" in names:  # the common case without a number: no value, so no ambiguity with a path
        target.add_argument("--realtime", dest="realtime", action="store_const", const=1.0,
                            help="pace the steps to the wall clock (same as --realtime-factor 1)")


def from_args(args: argparse.Namespace, *, scenario: str, run_id: str, zenoh: ZenohOptions) -> RunOptions:
    """The ``RunOptions`` of a parsed command line (options it does not have keep their defaults)."""
    given = {name: getattr(args, name) for name in OPTIONS if hasattr(args, name)}
    return RunOptions(scenario=scenario, run_id=run_id, zenoh=zenoh, **given)


def option_argv(opts: RunOptions, names: Iterable[str]) -> list[str]:
    """The flags that reproduce ``names`` of ``opts`` (only those that differ from the default)."""
    out: list[str] = []
    for name in names:
        out += OPTIONS[name].argv(getattr(opts, name), _DEFAULTS[name])
    return out


def module_argv(module: str, *args: str) -> list[str]:
    """``python -P -m MODULE ARGS``: how this runtime starts a process of its own.

    ``-P``: the child's working directory is not put first on its ``sys.path``, so a run started in a
    folder that holds another checkout of this project still runs this one's code in every process
    (``system.processes.pin_own_code`` passes it on where this process found it there)."""
    return [sys.executable, "-P", "-m", module, *args]


#: how every child that runs a ``consensus`` command starts (the fork server forks what would follow it)
CLI_MODULE = "agent_runtime.cli"


def consensus_argv(command: str, *args: str) -> list[str]:
    """``python -P -m agent_runtime.cli COMMAND ARGS``: how the launcher starts its children."""
    return module_argv(CLI_MODULE, command, *args)


def agent_argv(opts: RunOptions, agent_id: int, *, result: str | None = None, steps_log: str | None = None,
               zenoh: ZenohOptions | None = None) -> list[str]:
    """The command line of agent ``agent_id`` of this run (``steps_log``: timing async, its step log)."""
    extra = (["--result", result] if result else []) + (["--steps-log", steps_log] if steps_log else [])
    return consensus_argv("agent", opts.scenario, "--id", str(agent_id), "--run-id", opts.run_id, *extra,
                          *option_argv(opts, AGENT_OPTIONS), *(zenoh or opts.zenoh).to_args())


def monitor_argv(opts: RunOptions, *, summary: str | None = None, viewer_args: Sequence[str] = (),
                 zenoh: ZenohOptions | None = None) -> list[str]:
    """The command line of the monitor of this run."""
    extra = ["--summary", summary] if summary else []
    return consensus_argv("monitor", opts.scenario, "--run-id", opts.run_id, *extra,
                          *option_argv(opts, MONITOR_OPTIONS), *viewer_args, *(zenoh or opts.zenoh).to_args())


def design_argv(opts: RunOptions, agent_id: int) -> list[str]:
    """The command line of the short-lived design process of one agent."""
    return module_argv("agent_runtime.agent.design_process", opts.scenario, "--id", str(agent_id),
                       *option_argv(opts, SCENARIO_OPTIONS))


def designs_ahead_argv(opts: RunOptions, directory: str) -> list[str]:
    """The command line of the launcher's designs-ahead process: every distinct design of the run into the cache."""
    return module_argv("agent_runtime.agent.design_process", opts.scenario, "--all-into", directory,
                       *option_argv(opts, SCENARIO_OPTIONS))


def faults_of(opts: Any, ids: Iterable[int] | None = None) -> FaultSpec:
    """The ``FaultSpec`` the fault options ask for (a ``RunOptions`` or parsed arguments), every problem at once
    (the silence grace, the other option only timing async reads, is checked here too)."""
    problems = []
    try:
        delay = parse_delay_ms(getattr(opts, "delay_ms", "0:0"))
    except ConsensusError as err:
        problems.extend(err.problems)
        delay = (0.0, 0.0)
    faults = FaultSpec(loss=getattr(opts, "loss", 0.0), delay_ms=delay, clock_drift=getattr(opts, "clock_drift", 0.0),
                       fault_seed=getattr(opts, "fault_seed", 0))
    problems += [f"--{p}" for p in fault_problems(faults, ids)]
    problems += [f"--{p}" for p in grace_problems(getattr(opts, "silence_grace", DEFAULT_GRACE))]
    raise_if(problems, ConsensusError, header=f"{len(problems)} problem(s) with the injected faults")
    return faults


def faults_asked(opts: Any) -> list[str]:
    """The fault flags given with a value other than their default (each meaningless in a lockstep run)."""
    return [OPTIONS[name].flag for name in FAULT_OPTIONS
            if getattr(opts, name, _DEFAULTS[name]) not in (_DEFAULTS[name], *(("0",) if name == "delay_ms" else ()))]


def lockstep_refusals(opts: Any, source: str) -> list[str]:
    """Why the fault options cannot apply to a lockstep scenario (empty: none was given)."""
    return [f'{flag}: for timing = "async" only; {source} has timing = "lockstep", whose every stage is a barrier '
            "with nothing lost or late (pass --timing async to run it asynchronously)" for flag in faults_asked(opts)]
