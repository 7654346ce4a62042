"""The in-process reference: the whole network stepped with the same RK4.

This is what the distributed runtime must reproduce to the last bit.  It
uses the very functions an agent process uses (``rk4.stage_point``,
``rk4.combine``, ``LocalDynamics.rhs``, ``consensus_input``), with every
agent's stage-s abstraction value taken from the same stage-s state, which is
exactly what the four exchange rounds of a step deliver over the network.

The graph active during step k (on [k h, (k+1) h)) is the schedule's mode at
step k (rem:switch); h divides every switching time, so switches fall on
step boundaries.
"""
from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass

import numpy as np

from agent_runtime.control_law import LocalDynamics, consensus_input
from agent_runtime.rk4 import N_STAGES, combine, stage_point
from agent_runtime.scenario import ScenarioSpec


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

    def error(self) -> np.ndarray:
        """e_i(t) = y_i(t) - Ave(y(0)) (or the weighted target)."""
        return self.y - self.target


def in_neighbour_table(spec: ScenarioSpec) -> list[dict[int, tuple[tuple[int, float], ...]]]:
    """For each mode of the schedule: agent -> ((j, a_ij), ...) in increasing j."""
    return [{i: mode.in_neighbours(i) for i in spec.ids} for mode in spec.schedule.modes]


def simulate(spec: ScenarioSpec, dynamics: Mapping[int, LocalDynamics],
             n_steps: int | None = None) -> NetworkResult:
    """Step the whole network ``n_steps`` (default: the scenario's) RK4 steps."""
    n_steps = spec.n_steps if n_steps is None else n_steps
    h = spec.h
    ids = spec.ids
    table = in_neighbour_table(spec)
    weights = {i: spec.weight(i) for i in ids}
    s = {i: dynamics[i].initial_state(spec.agent(i).x0, spec.agent(i).xi0) for i in ids}
    m = dynamics[ids[0]].m
    states = {i: np.empty((n_steps + 1, dynamics[i].size)) for i in ids}
    y = np.empty((n_steps + 1, len(ids), m))
    z = np.empty_like(y)
    u = np.empty_like(y)
    v = np.empty_like(y)
    modes = np.empty(n_steps + 1, dtype=int)
    switches = dict(spec.schedule.switch_steps(h, n_steps + 1))
    mode = switches[0]
    for k in range(n_steps + 1):
        mode = switches.get(k, mode)
        modes[k] = mode
        neigh = table[mode]
        ks: dict[int, list[np.ndarray]] = {i: [] for i in ids}
        for stage in range(N_STAGES):
            points = {i: stage_point(s[i], ks[i][-1] if ks[i] else None, stage, h) for i in ids}
            zs = {i: dynamics[i].abstraction(points[i]) for i in ids}
            for idx, i in enumerate(ids):
                vi = consensus_input(zs[i], [(a, zs[j]) for j, a in neigh[i]], weights[i])
                if stage == 0:
                    d = dynamics[i]
                    states[i][k] = s[i]
                    y[k, idx] = d.output(s[i])
                    z[k, idx] = zs[i]
                    u[k, idx] = d.control(s[i], vi)
                    v[k, idx] = vi
                ks[i].append(dynamics[i].rhs(points[i], vi))
            if k == n_steps:
                break  # the last point is recorded, not stepped
        if k < n_steps:
            s = {i: combine(s[i], ks[i], h) for i in ids}
    return NetworkResult(t=np.arange(n_steps + 1) * h, ids=ids, states=states, y=y, z=z, u=u, v=v,
                         modes=modes, target=spec.target())
