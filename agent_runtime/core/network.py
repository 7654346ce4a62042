"""The in-process reference: the whole network stepped with the same RK4.

This is what the distributed runtime must reproduce to the last bit.  It
runs the lockstep kernel every agent process runs (``lockstep.run_lockstep``)
with an in-memory exchange holding every agent: each agent's stage-s
abstraction value is taken from the same stage-s state, which is exactly what
the four exchange rounds of a step deliver over the network.

The graph active during step k (on [k h, (k+1) h)) is the schedule's mode at
step k (rem:switch); h divides every switching time, so switches fall on
step boundaries.
"""
from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass, field

import numpy as np

from agent_runtime.core.control_law import LocalDynamics
from agent_runtime.core.errors import ConsensusError
from agent_runtime.core.lockstep import InMemoryExchange, Member, run_lockstep
from agent_runtime.core.membership import Plan, plan_from_scenario
from agent_runtime.core.scenario import ScenarioSpec


@dataclass(frozen=True)
class NetworkResult:
    """Trajectories at the step points t_k = k h, k = 0..n_steps.

    ``states[i]`` is (n_steps + 1, size_i); ``y``, ``z``, ``u`` are
    (n_steps + 1, N, m); ``u`` and ``v`` at step k use the graph of step k.
    """

    t: np.ndarray
    ids: tuple[int, ...]
    states: Mapping[int, np.ndarray]
    y: np.ndarray
    z: np.ndarray
    u: np.ndarray
    v: np.ndarray
    modes: np.ndarray
    target: np.ndarray
    #: each agent's state after its last step (a leaver's differs from its last recorded row)
    final_states: Mapping[int, np.ndarray] = field(default_factory=dict)

    def error(self) -> np.ndarray:
        """e_i(t) = y_i(t) - Ave(y(0)) (or the weighted target)."""
        return self.y - self.target


def member(spec: ScenarioSpec, agent_id: int, dynamics: LocalDynamics) -> Member:
    """Agent ``agent_id`` as the lockstep kernel steps it (its in-neighbours in every mode)."""
    return Member(id=agent_id, dynamics=dynamics, weight=spec.weight(agent_id),
                  hears=tuple(mode.in_neighbours(agent_id) for mode in spec.schedule.modes))


def initial_state(spec: ScenarioSpec, agent_id: int, dynamics: LocalDynamics) -> np.ndarray:
    """(x_i(0), xi_i(0), z_i(0) = y_i(0)) from the scenario."""
    a = spec.agent(agent_id)
    return dynamics.initial_state(a.x0, a.xi0)


def simulate(spec: ScenarioSpec, dynamics: Mapping[int, LocalDynamics], n_steps: int | None = None,
             plan: Plan | None = None) -> NetworkResult:
    """Step the whole network ``n_steps`` (default: the scenario's) RK4 steps, in this process.

    With open membership (``on_departure = "continue"``) the agents' windows and edge
    lives come from ``plan`` (default: the scenario's scheduled leaves and joins), the
    flows are tracked and subtracted as every agent does (docs/membership.md); a
    member's rows outside its window are NaN.
    """
    if spec.is_async:  # stepping it in lockstep would answer a question nobody asked
        raise ConsensusError(f"scenario {spec.name!r}: timing is 'async', expected 'lockstep' for the lockstep "
                             "reference; simulate it with core.async_network.simulate_async (consensus simulate does)")
    n_steps = spec.n_steps if n_steps is None else n_steps
    ids = spec.ids
    index = {i: n for n, i in enumerate(ids)}
    members = [member(spec, i, dynamics[i]) for i in ids]
    m = dynamics[ids[0]].m
    states = {i: np.full((n_steps + 1, dynamics[i].size), np.nan) for i in ids}
    y = np.full((n_steps + 1, len(ids), m), np.nan)
    z = np.full_like(y, np.nan)
    u = np.full_like(y, np.nan)
    v = np.full_like(y, np.nan)
    modes = np.empty(n_steps + 1, dtype=int)

    def record(k: int, mem: Member, s: np.ndarray, vi: np.ndarray) -> None:
        d, n = mem.dynamics, index[mem.id]
        states[mem.id][k] = s
        y[k, n] = d.output(s)
        z[k, n] = d.abstraction(s)
        u[k, n] = d.control(s, vi)
        v[k, n] = vi

    def note_mode(k: int, mode: int) -> None:
        modes[k] = mode

    if plan is None and spec.open_membership:
        plan = plan_from_scenario(spec)
    extra = {}
    if plan is not None:
        extra = {"links": plan.links(), "flows": {}, "lives": {i: plan.spans(i) for i in ids}}
    last = run_lockstep(members, {i: initial_state(spec, i, dynamics[i]) for i in ids}, h=spec.h, n_steps=n_steps,
                        switches=dict(spec.schedule.switch_steps(spec.h, n_steps + 1)), exchange=InMemoryExchange(),
                        record=record, before_step=note_mode, **extra)
    return NetworkResult(t=np.arange(n_steps + 1) * spec.h, ids=ids, states=states, y=y, z=z, u=u, v=v,
                         modes=modes, target=spec.target(), final_states=last)
