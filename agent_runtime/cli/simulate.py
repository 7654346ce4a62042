"""``consensus simulate SCENARIO``: the in-process reference simulation (no Zenoh).

For a scenario with ``timing = "async"``: the asynchronous in-process simulation
(``core/async_network.py``) with the injected faults asked for, checked by the replay of every
agent's recorded inputs.
"""
from __future__ import annotations

from agent_runtime.cli.common import check_writable, fault_args, faults_of, load, scenario_args
from agent_runtime.contract.exit_codes import ExitCode


def cmd_simulate(args) -> int:
    import numpy as np

    from agent_runtime.core import invariant
    from agent_runtime.core.agent_designs import dynamics_of
    from agent_runtime.core.fast_reference import simulate_fast
    from agent_runtime.core.network import simulate

    fast = getattr(args, "fast", False)  # callers that build their own Namespace may omit it
    if args.csv is not None:  # before the simulation, not after
        from agent_runtime.system.outputs import Output

        check_writable([Output(args.csv, "--csv")], args.scenario)
    spec = load(args)
    if spec.is_async:
        return _simulate_async(args, spec)
    from agent_runtime.core.errors import ConsensusError, raise_if

    if getattr(args, "naive", False):
        raise_if([f"--naive: for timing = \"async\" only; {spec.source} has timing = \"lockstep\", whose every "
                  "stage is a barrier with nothing lost or late"], ConsensusError)
    dyn = dynamics_of(spec)
    res = (simulate_fast if fast else simulate)(spec, dyn)
    err = np.abs(res.error())
    q = spec.consensus_weights()
    drift = float(invariant.drift(q, res.z, res.z[0]).max())
    mode = " (fast mode: equal to the lockstep kernel up to round-off, not bit for bit)" if fast else ""
    print(f"in-process reference{mode}: {spec.name}, {len(spec.ids)} agents, {spec.n_steps} RK4 steps of h = {spec.h:g}")
    print(f"  target {spec.target_label} = {np.array2string(res.target, precision=6)}")
    if any(spec.window(i) != (0, spec.n_steps) for i in spec.ids):
        _print_membership(spec, res)
    else:
        for n, i in enumerate(spec.ids):
            print(f"  agent {i:>3}: y(T) = {np.array2string(res.y[-1, n], precision=6):<14} "
                  f"|e(T)| = {err[-1, n].max():.2e}")
        print(f"  largest |e_i(T)| = {err[-1].max():.3e}; drift of sum q_i z_i = {drift:.3e}")
    if args.csv:
        from viewer.table import reference_table, write_csv

        write_csv(reference_table(res, dyn), args.csv)
        print(f"  wrote {args.csv}")
    return ExitCode.OK


def _print_membership(spec, res) -> None:
    """Scheduled joins and leaves: who was a member when, and each final component against its own average
    (the check ``consensus run``'s verdict makes of a run: ``launch.verdict.component_checks``)."""
    import numpy as np

    from agent_runtime.core.membership import final_components, plan_from_scenario
    from agent_runtime.launch.verdict import component_checks

    plan = plan_from_scenario(spec)
    for i in spec.ids:
        first, last = plan.windows[i]
        joined = f"joins at t = {first * spec.h:g}" if first > 0 else ""
        left = f"leaves at t = {(last + 1) * spec.h:g}" if last < spec.n_steps else ""
        n = spec.ids.index(i)
        state = (f"y(T) = {np.array2string(res.y[-1, n], precision=6)}" if last == spec.n_steps
                 else f"y at its last step = {np.array2string(res.y[last, n], precision=6)}")
        print(f"  agent {i:>3}: {state}" + "".join(f"; {w}" for w in (joined, left) if w))
    comps = final_components(spec, plan)
    members = [i for comp in comps for i in comp]  # the members at the last step: they computed every step
    final_y = {i: res.y[-1, spec.ids.index(i)] for i in members}
    final_z = {i: res.z[-1, spec.ids.index(i)] for i in members}
    for check in component_checks(spec, comps, final_y, final_z):
        for line in check.shown:
            print(f"  {line}")


def _simulate_async(args, spec) -> int:
    """timing = "async": the asynchronous in-process simulation with the faults asked for, and its replay."""
    import numpy as np

    from agent_runtime.core.agent_designs import dynamics_of
    from agent_runtime.core.async_network import async_setups, components, initial_states, simulate_async
    from agent_runtime.core.async_replay import replay_network, same_bits
    from agent_runtime.core.errors import ConsensusError, raise_if

    raise_if([f"{flag}: not available with timing = \"async\" (the asynchronous simulation has no {what})"
              for flag, what, given in (("--fast", "one-matrix mode", getattr(args, "fast", False)),
                                        ("--csv", "tidy table yet", args.csv)) if given], ConsensusError)
    faults = faults_of(args, spec.ids)
    naive = getattr(args, "naive", False)
    dyn = dynamics_of(spec)
    res = simulate_async(spec, dyn, faults, naive=naive)
    steps = sorted({spec.h_of(i) for i in spec.ids})
    kind = "the naive baseline (last received z_j used directly, no flows)" if naive else "cumulative flows"
    print(f"asynchronous in-process simulation ({kind}): {spec.name}, {len(spec.ids)} agents on their own "
          f"clocks, own steps h in {{{', '.join(f'{h:g}' for h in steps)}}}, t_final = {spec.t_final:g}")
    print(f"  faults: {faults.describe()}")
    print(f"  target {spec.target_label} = {np.array2string(res.target, precision=6)} (from the initial outputs alone)")
    finishers = [i for i in spec.ids if res.runs[i].departed is None]
    comps = components(spec, finishers)
    if comps != [list(spec.ids)]:  # members came or went: each finisher's target is its final component's average
        for comp in comps:
            print(f"  agents {comp} finished together: their target = "
                  f"{np.array2string(res.component_targets[comp[0]], precision=6)} "
                  "(the weighted average of their entry values)")
    for n, i in enumerate(spec.ids):
        r = res.runs[i]
        target = res.component_targets.get(i, res.target)
        how = (f"|e(T)| = {np.abs(res.y_final[n] - target).max():.2e}" if r.departed is None else
               f"left at t = {(r.first + r.steps) * r.h:g}")
        entered = f" from step {r.first}" if r.first else ""
        print(f"  agent {i:>3}: h = {r.h:g}, clock rate {r.rate:.5f}, {r.steps} steps{entered}, "
              f"y(T) = {np.array2string(res.y_final[n], precision=6):<14} {how}")
    c = res.counters
    print(f"  largest |y_i(T) - target| = {res.largest_error:.3e}; relative drift of sum w_i z_i after the "
          f"flush = {res.drift:.3e}")
    print(f"  messages: {c.sent} sent, {c.lost} lost, {c.cut} cut, {c.delayed} delayed, {c.superseded} superseded, "
          f"{c.retransmitted} retransmitted in the flush; oldest value used {res.max_age * 1000:.0f} ms old")
    if not naive:
        if res.flush_complete:
            print("  flush: complete (every agent holds every neighbour's final flows, acknowledged)")
        else:
            left = {i: r.unflushed for i, r in res.runs.items() if r.unflushed}
            print(f"  flush: NOT complete; mass in flight {res.in_flight:.3e}; unacknowledged: {left}")
    again = replay_network(async_setups(spec, dyn, naive=naive), initial_states(spec, dyn),
                           {i: r.record for i, r in res.runs.items()})
    differ = [i for i in spec.ids if not same_bits(again[i].states, res.runs[i].states)
              or again[i].final_z != res.runs[i].final_z]
    print(f"  replay of every agent's recorded inputs: {'bit-identical' if not differ else f'DIFFERS for {differ}'}")
    return 1 if differ else 0


def register(command, common) -> None:
    """Add the subcommand: ``command(name, **kw)`` makes its subparser, ``common`` holds the shared flags."""
    p = command("simulate", help="the in-process reference simulation (same RK4 kernel, no Zenoh)",
                description="Step the whole network in this process with the lockstep kernel every agent uses "
                            "(the exact mode, which `consensus run` reproduces bit for bit), or with --fast as one "
                            "linear system; print the final outputs and the drift of the invariant sum.")
    scenario_args(p)
    p.add_argument("--csv", metavar="FILE", help="write the trajectories as a tidy CSV table "
                                                 "(the same columns as `consensus export --csv`)")
    p.add_argument("--fast", action="store_true",
                   help="one matrix per RK4 step for the whole network (agent_runtime.core.fast_reference), "
                        "about 100x faster; equal to the default exact mode only up to round-off. "
                        "`consensus run` checks the agents against the exact mode, bit for bit")
    p.add_argument("--naive", action="store_true",
                   help="timing async only: the naive baseline (the last received z_j used directly, no flows), "
                        "whose sum drifts")
    fault_args(p)
    p.set_defaults(func=cmd_simulate)
