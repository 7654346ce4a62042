"""The verdict's checks of a run with timing async (docs/async.md, "Verification that does not trust the code").

There is no bit-identical centralized reference of an asynchronous run, so:

* ``FLOWS``: the target from the initial outputs alone (per final component of the agents that
  finished, with ``on_departure = "continue"``), the relative drift of sum w_i z_i after the flush
  (``math.fsum``; at most ``DRIFT_LIMIT``), the flush complete, the mass still in flight (from the
  replayed messages), the counters summed over the agents;
* ``REPLAY``: every agent's trajectory rebuilt in this process from the initial states and the
  step logs alone (``core/async_replay.replay_network``, causal order) equals what each agent
  logged **bit for bit**, and each finished agent's result is its log's last state.
"""
from __future__ import annotations

import math
from collections import Counter
from collections.abc import Mapping
from dataclasses import replace

import numpy as np

from agent_runtime.contract.async_log import AsyncLog, read_async_log
from agent_runtime.contract.protocol import AgentResult, AgentStatus
from agent_runtime.contract.run_folder import RunFolder
from agent_runtime.core import invariant
from agent_runtime.core.async_network import components
from agent_runtime.core.errors import ConsensusError
from agent_runtime.core.scenario import ScenarioSpec
from agent_runtime.launch.checks import Check, CheckKind

#: the relative drift of sum w_i z_i after the flush that still counts as exact (round-off is a few 1e-16)
DRIFT_LIMIT = 1e-12
COUNTERS_SHOWN = ("sent", "lost", "delayed", "superseded", "duplicate", "retransmitted", "acks_sent", "acks_lost")


def finisher_components(spec: ScenarioSpec, finishers: list[int]) -> list[list[int]]:
    """The connected components of the scenario's graph among the agents that finished."""
    return components(spec, finishers)


def async_targets(spec: ScenarioSpec, results: Mapping[int, AgentResult | str]) -> dict[int, np.ndarray]:
    """Each finished agent's target: the weighted average of the initial outputs of its final component."""
    finishers = [i for i in spec.ids
                 if isinstance(results.get(i), AgentResult) and results[i].status == AgentStatus.DONE]
    comps = finisher_components(spec, finishers) if spec.open_membership else [list(spec.ids)]
    w = np.array([spec.weight(i) for i in spec.ids])
    y0 = spec.initial_outputs()
    out = {}
    for comp in comps:
        idx = [spec.ids.index(i) for i in comp]
        value = invariant.target(w[idx], y0[idx])
        out.update({i: value for i in comp})
    return out


def read_logs(spec: ScenarioSpec, folder: RunFolder) -> tuple[dict[int, AsyncLog], list[str]]:
    logs, problems = {}, []
    for i in spec.ids:
        try:
            logs[i] = read_async_log(folder.async_log(i))
        except ConsensusError as err:
            problems.append(f"agent {i}: {err}")
    return logs, problems


def replay_check(spec: ScenarioSpec, logs: Mapping[int, AsyncLog], log_problems: list[str],
                 done: Mapping[int, AgentResult]):
    """Replay every agent from the logs alone; return (the check, the replayed runs or None)."""
    from agent_runtime.core.agent_designs import dynamics_of
    from agent_runtime.core.async_network import async_setups, initial_states
    from agent_runtime.core.async_replay import ReplayError, replay_network, same_bits

    name = "replay"
    if log_problems:
        return Check(CheckKind.REPLAY, name, {"identical": False}, shown=("replay: not possible, step logs missing",),
                     failures=tuple(f"replay: {p}" for p in log_problems)), None
    dyn = dynamics_of(spec)
    setups = {i: replace(s, incarnation=logs[i].incarnation) for i, s in async_setups(spec, dyn).items()}
    s0 = initial_states(spec, dyn)
    failures = []
    for i, lg in logs.items():
        if not same_bits(lg.states[0], s0[i]):
            failures.append(f"agent {i}: its logged initial state is not the scenario's (x0, xi0, z0 = y0)")
    try:
        replayed = replay_network(setups, s0, {i: lg.record for i, lg in logs.items()})
    except ReplayError as err:
        return Check(CheckKind.REPLAY, name, {"identical": False}, shown=("replay: IMPOSSIBLE",),
                     failures=(f"replay: {err}",)), None
    differs = []
    for i, lg in sorted(logs.items()):
        rp = replayed[i]
        if not same_bits(rp.states, lg.states) or not same_bits(np.array(rp.settle_z), np.array(lg.settle_z)):
            differs.append(i)
        r = done.get(i)
        end = lg.states[-1].copy()
        end[dyn[i].z_slice] = rp.final_z  # z after the flush's settles
        if r is not None and not same_bits(np.array(r.final_state), end):
            failures.append(f"agent {i}: its result's final state is not the replayed one (its last step, z after "
                            "the flush)")
    failures += [f"agent {i}: the replay of its recorded inputs does not reproduce its trajectory bit for bit"
                 for i in differs]
    steps = {i: int(lg.states.shape[0] - 1) for i, lg in logs.items()}
    torn = sorted(i for i, lg in logs.items() if lg.torn)
    line = (f"replay of every agent from its recorded inputs: {'bit-identical' if not differs else 'DIFFERS'} "
            f"({sum(steps.values())} steps, {sum(len(lg.settle_z) for lg in logs.values())} settles"
            + (f"; torn last entry dropped for agents {torn}" if torn else "") + ")")
    return Check(CheckKind.REPLAY, name, {"identical": not differs, "steps": steps, "differs": differs, "torn": torn},
                 shown=(line,), failures=tuple(failures)), replayed


def flows_check(spec: ScenarioSpec, results: Mapping[int, AgentResult | str], targets: Mapping[int, np.ndarray],
                logs: Mapping[int, AsyncLog], replayed) -> Check:
    done = {i: r for i, r in results.items() if isinstance(r, AgentResult) and r.status == AgentStatus.DONE}
    comps = finisher_components(spec, sorted(done)) if spec.open_membership else [list(spec.ids)]
    w = {i: spec.weight(i) for i in spec.ids}
    y0 = dict(zip(spec.ids, spec.initial_outputs()))
    failures, lines, figures = [], [], {"components": []}
    counters: Counter[str] = Counter()
    for r in done.values():
        counters.update((r.asynchronous or {}).get("counters", {}))
    for comp in comps:
        missing = [i for i in comp if i not in done]
        if missing:
            failures.append(f"agents {missing} did not finish")
            continue
        m = len(y0[comp[0]])
        drift = 0.0
        for c in range(m):
            start = math.fsum(w[i] * float(y0[i][c]) for i in comp)
            end = math.fsum(w[i] * float(done[i].final_z[c]) for i in comp)
            scale = math.fsum(abs(w[i] * float(y0[i][c])) for i in comp) or 1.0
            drift = max(drift, abs(end - start) / scale)
        worst = max(float(np.abs(np.array(done[i].final_y) - targets[i]).max()) for i in comp)
        unflushed = {i: done[i].asynchronous.get("unflushed", {}) for i in comp
                     if not (done[i].asynchronous or {}).get("flushed", False)}
        flight = _in_flight_from_logs(spec, logs, replayed, comp)
        label = "" if len(comps) == 1 and len(comp) == len(spec.ids) else f"component {comp}: "
        lines.append(f"{label}target {np.array2string(targets[comp[0]], precision=6)} from the initial outputs, "
                     f"largest |y_i(T) - target| = {worst:.3e}, relative drift of sum w_i z_i after the flush "
                     f"{drift:.3e} (at most {DRIFT_LIMIT:.0e}), in flight {flight:.3e}"
                     + ("" if not unflushed else f", NOT FLUSHED {unflushed}"))
        figures["components"].append({"members": comp, "target": targets[comp[0]].tolist(), "max_abs_error": worst,
                                      "drift": drift, "in_flight": flight, "unflushed": unflushed})
        if drift > DRIFT_LIMIT:
            failures.append(f"{label}the sum w_i z_i drifted by {drift:.3e} after the flush, beyond {DRIFT_LIMIT:.0e}")
    lines.append("messages: " + ", ".join(f"{counters.get(k, 0)} {k.replace('_', ' ')}" for k in COUNTERS_SHOWN))
    late = max(((r.asynchronous or {}).get("late_s", 0.0) for r in done.values()), default=0.0)
    lines.append(f"pace: the latest step came {late * 1000:.1f} ms (wall) after its time on its agent's clock"
                 + ("" if late < 0.05 else ": the machine did not keep the pace (a lower --realtime-factor helps)"))
    figures["late_s"] = late
    figures["counters"] = dict(counters)
    if len(comps) == 1 and figures["components"]:
        figures.update({k: figures["components"][0][k] for k in ("max_abs_error", "drift", "in_flight")})
    return Check(CheckKind.FLOWS, "cumulative flows", figures, shown=tuple(lines), failures=tuple(failures))


def _in_flight_from_logs(spec: ScenarioSpec, logs: Mapping[int, AsyncLog], replayed, members: list[int]) -> float:
    """The mass sent and not taken in at the end, from the replayed messages and what each agent last used."""
    if replayed is None:
        return math.nan
    m = spec.agents[0].plant.m
    total = []
    for i in members:
        for j, inc, p in replayed[i].published[-1].flows:
            if j not in members:
                continue
            rec = logs[j].record
            last = (rec.settles or rec.steps or [()])[-1]
            held = [u for u in last if u[0] == i and u[1] == logs[i].incarnation]
            mine = replayed[i].published
            seen = mine[held[0][2] - mine[0].seq].flow_to(j, inc, m) if held else (0.0,) * m
            total.append(max(abs(a - b) for a, b in zip(p, seen)))
    return math.fsum(total)


def async_checks(spec: ScenarioSpec, folder: RunFolder, results: Mapping[int, AgentResult | str],
                 targets: Mapping[int, np.ndarray]) -> list[Check]:
    """The FLOWS and REPLAY checks of an asynchronous run."""
    logs, problems = read_logs(spec, folder)
    done = {i: r for i, r in results.items() if isinstance(r, AgentResult) and r.status == AgentStatus.DONE}
    replay, replayed = replay_check(spec, logs, problems, done)
    return [flows_check(spec, results, targets, logs, replayed), replay]


__all__ = ["DRIFT_LIMIT", "async_checks", "async_targets", "finisher_components", "flows_check", "replay_check"]
