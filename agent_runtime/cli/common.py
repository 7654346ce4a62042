"""What the subcommands share: the scenario argument, the run id, loading, option checks."""
from __future__ import annotations

import argparse
import logging
from pathlib import Path

from agent_runtime.contract import keys
from agent_runtime.contract.run_options import (FAULT_OPTIONS, SCENARIO_OPTIONS, RunOptions, add_run_arguments,
                                                faults_of, from_args, lockstep_refusals)
from agent_runtime.contract.zenoh_options import options_from_args
from agent_runtime.core.errors import ConsensusError, raise_if

SCENARIO_HELP = ("a scenario TOML file, e.g. scenarios/paper.toml, or the name of a bundled scenario, e.g. paper "
                 "(`consensus scenarios` lists them); a file of that name, when there is one, always wins")


def scenario_arg(p: argparse.ArgumentParser) -> None:
    """The SCENARIO argument: a path, or a bundled scenario's name (resolved once, here, to its path)."""
    from agent_runtime.core.bundled import resolve_scenario

    p.add_argument("scenario", type=resolve_scenario, help=SCENARIO_HELP)


def scenario_args(p: argparse.ArgumentParser) -> None:
    scenario_arg(p)
    add_run_arguments(p, SCENARIO_OPTIONS, group="scenario overrides")


def fault_args(p: argparse.ArgumentParser) -> None:
    """The injected faults of the asynchronous mode (docs/async.md): off unless asked for, seeded."""
    add_run_arguments(p, FAULT_OPTIONS, group="injected faults (timing async)")


def run_id_of(args, default: str) -> str:
    try:
        return keys.check_run_id(args.run_id or default)
    except ValueError as exc:
        raise ConsensusError(f"--run-id: {exc}") from None


def run_id_arg(p: argparse.ArgumentParser, default_help: str) -> None:
    p.add_argument("--run-id", help=f"keeps runs on the same Zenoh network apart ({default_help}); "
                                    f"letters, digits, '_', '.', '-', at most {keys.MAX_RUN_ID} characters")


def load(args):
    from agent_runtime.core.budget import check_run_budget
    from agent_runtime.core.scenario import load_scenario

    spec = load_scenario(args.scenario, controller=args.controller, t_final=args.t_final,
                         timing=getattr(args, "timing", None))
    check_run_budget(spec, allow_large=getattr(args, "allow_large", False))
    if spec.is_async:
        faults_of(args, spec.ids)  # refused now, with every problem, before any process starts
    else:
        raise_if(lockstep_refusals(args, spec.source), ConsensusError)
    return spec


def default_run_id(args) -> str:
    return keys.run_id_from(Path(args.scenario).stem)


def run_options(args, run_id: str) -> RunOptions:
    return from_args(args, scenario=args.scenario, run_id=run_id, zenoh=options_from_args(args))


def warn_insecure(args, who: str) -> None:
    if not getattr(args, "secure", None):
        logging.getLogger("consensus").warning(
            "%s: plain TCP without authentication: any process on the network can read and forge this run's "
            "messages (use --secure DIR from `consensus secure init`)", who)


def check_writable(outputs, scenario: str | None = None) -> None:
    """Every path the command will write, really tried before anything starts (``system.outputs``).

    ``outputs`` are ``system.outputs.Output``; the scenario is never one of them.  Every problem at
    once, one line each, exit code 2.
    """
    from agent_runtime.system.outputs import output_problems

    inputs = {scenario: "the scenario file itself"} if scenario else None
    raise_if(output_problems(outputs, inputs=inputs), ConsensusError)


def linger_text(seconds: float) -> str:
    import math

    return "until Ctrl-C" if math.isinf(seconds) else f"for {seconds:g} s (Ctrl-C stops it sooner; --serve-linger)"


def serving_text(linger: float) -> str:
    import math

    if math.isinf(linger):
        return "  serving from now until Ctrl-C"
    if linger <= 0:
        return "  serving from now until the run ends (--serve-linger 0)"
    return f"  serving from now until {linger:g} s after the run (Ctrl-C stops it sooner)"
