"""``consensus design SCENARIO``: check the scenario, design every agent, print the reports."""
from __future__ import annotations

from agent_runtime.cli.common import load, scenario_args
from agent_runtime.contract.exit_codes import ExitCode


def cmd_design(args) -> int:
    import numpy as np

    from agent_runtime.core.agent_designs import design_network

    spec = load(args)
    designs = design_network(spec)
    print(f"scenario {spec.name} ({spec.source}), digest {spec.digest}")
    print(f"  {len(spec.agents)} agents, h = {spec.h:g}, t_final = {spec.t_final:g} ({spec.n_steps} steps)")
    for line in spec.schedule_report:
        print("  " + line)
    print(f"  y(0) = {np.array2string(spec.initial_outputs().ravel(), precision=4)}; {spec.target_label} = "
          f"{np.array2string(spec.target(), precision=6)}")
    if spec.unbalanced:
        from agent_runtime.core import invariant

        q = np.ones(len(spec.agents)) if spec.weights is None else np.asarray(spec.weights)
        print(f"  the graph is unbalanced (allowed): the outputs reach the predicted limit above, "
              f"not the average {np.array2string(invariant.target(q, spec.initial_outputs()), precision=6)} "
              "(cor:state)")
    for a in spec.agents:
        print()
        print(designs[a.id][1])
    return ExitCode.OK


def register(command, common) -> None:
    """Add the subcommand: ``command(name, **kw)`` makes its subparser, ``common`` holds the shared flags."""
    p = command("design", aliases=["validate"], help="check a scenario and print every agent's design",
                description="Check shapes, the plant assumptions (minimal, no zero at s = 0), the graphs and the "
                            "schedule; design X, U, k, l, R for every agent; print the reports.")
    scenario_args(p)
    p.set_defaults(func=cmd_design)
