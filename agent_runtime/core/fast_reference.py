"""A fast reference: the whole network as one linear system, one matrix per RK4 step.

Between two switches the closed network is linear and time invariant::

    ds/dt = A_mode s,   A_mode = M + N V_mode,   V_mode = -(W^{-1} L_mode (x) I_m) Z

with ``s`` the stacked local states ``col(s_1, ..., s_N)`` (in increasing
agent id), ``M``, ``N`` block diagonal of every agent's closed loop
(``control_law.LocalDynamics``), ``Z`` the rows of ``s`` that hold the
abstractions z_i and ``L_mode`` the Laplacian of the step's graph, so that
``V_mode s`` is ``v_i = (1/w_i) sum_j a_ij (z_j - z_i)`` (ctr:abs,
rem:weighted).  For a linear system one classical RK4 step is exactly the
degree-4 Taylor polynomial of ``h A``::

    s_{k+1} = Phi_mode s_k,   Phi = I + hA + (hA)^2/2 + (hA)^3/6 + (hA)^4/24

so each mode costs one matrix, built once, and each step one matrix-vector
product instead of the many small numpy calls per agent and stage of the
lockstep kernel.

This is a *second mode*, not the reference the runtime is checked against:
it computes the same RK4 map in exact arithmetic, but in another summation
order, so it agrees with ``network.simulate`` only to round-off (measured
below 1e-13 of the state scale on every bundled scenario, see
tests/test_fast_reference.py), not to the last bit.  The launcher's
bit-for-bit check of a distributed run uses ``network.simulate``.
"""
from __future__ import annotations

from collections.abc import Mapping

import numpy as np
import scipy.linalg as sla

from agent_runtime.core.control_law import LocalDynamics
from agent_runtime.core.errors import ConsensusError
from agent_runtime.core.network import NetworkResult, initial_state
from agent_runtime.core.scenario import ScenarioSpec

__all__ = ["consensus_matrix", "network_matrix", "rk4_matrix", "simulate_fast"]


def _checked(spec: ScenarioSpec, dynamics: Mapping[int, LocalDynamics]) -> list[LocalDynamics]:
    """The agents' closed loops in id order; every missing agent and every odd m in one error."""
    problems = [f"agent {i}: expected its LocalDynamics, found none" for i in spec.ids if i not in dynamics]
    if problems:
        raise ConsensusError(problems)
    dyn = [dynamics[i] for i in spec.ids]
    m = dyn[0].m
    problems = [f"agent {d.agent_id}: expected m = {m} channels like agent {dyn[0].agent_id}, found {d.m}"
                for d in dyn if d.m != m]
    if problems:
        raise ConsensusError(problems)
    return dyn


def _z_rows(dyn: list[LocalDynamics]) -> np.ndarray:
    """Indices in the stacked state of col(z_1, ..., z_N), agent by agent, channel by channel."""
    offsets = np.cumsum([0] + [d.size for d in dyn])
    return np.concatenate([np.arange(o + d.size - d.m, o + d.size) for o, d in zip(offsets, dyn)])


def consensus_matrix(spec: ScenarioSpec, dynamics: Mapping[int, LocalDynamics], mode: int) -> np.ndarray:
    """V (N m x size) with col(v_1, ..., v_N) = V s in graph ``mode``: -(W^{-1} L (x) I_m) Z."""
    dyn = _checked(spec, dynamics)
    ids, m = spec.ids, dyn[0].m
    pos = {i: k for k, i in enumerate(ids)}
    graph = spec.schedule.modes[mode]
    lap = np.zeros((len(ids), len(ids)))
    for i in ids:
        for j, a_ij in graph.in_neighbours(i):
            lap[pos[i], pos[j]] -= a_ij
            lap[pos[i], pos[i]] += a_ij
    w = np.array([spec.weight(i) for i in ids])
    V = np.zeros((len(ids) * m, sum(d.size for d in dyn)))
    V[:, _z_rows(dyn)] = -np.kron(lap / w[:, None], np.eye(m))
    return V


def network_matrix(spec: ScenarioSpec, dynamics: Mapping[int, LocalDynamics], mode: int) -> np.ndarray:
    """A_mode = M + N V_mode: ds/dt = A_mode s for the stacked state in graph ``mode``."""
    dyn = _checked(spec, dynamics)
    M = sla.block_diag(*(d.M for d in dyn))
    N = sla.block_diag(*(d.N for d in dyn))
    return M + N @ consensus_matrix(spec, dynamics, mode)


def rk4_matrix(A: np.ndarray, h: float) -> np.ndarray:
    """Phi = I + hA + (hA)^2/2 + (hA)^3/6 + (hA)^4/24: one classical RK4 step of ds/dt = A s."""
    hA = h * np.asarray(A, dtype=float)
    eye = np.eye(hA.shape[0])
    return eye + hA @ (eye + hA @ (eye + hA @ (eye + hA / 4.0) / 3.0) / 2.0)  # Horner


def simulate_fast(spec: ScenarioSpec, dynamics: Mapping[int, LocalDynamics],
                  n_steps: int | None = None) -> NetworkResult:
    """``network.simulate``'s trajectories, one matrix-vector product per step (equal up to round-off).

    Same result type, fields and conventions: rows k = 0..n_steps, ``u`` and
    ``v`` at step k in the graph of step k, the last point recorded, not stepped.
    """
    n_steps = spec.n_steps if n_steps is None else n_steps
    changes = [i for i in spec.ids if spec.window(i) != (0, spec.n_steps)]
    if changes:  # its matrices are those of a fixed membership
        raise ConsensusError(f"the fast mode simulates a fixed membership; agents {changes} of scenario "
                             f"{spec.name!r} join or leave (join_at / leave_at): use the exact mode "
                             "(network.simulate, `consensus simulate` without --fast)")
    dyn = _checked(spec, dynamics)
    ids, m, n_agents = spec.ids, dyn[0].m, len(spec.ids)
    modes = np.empty(n_steps + 1, dtype=int)
    switches = spec.schedule.switch_steps(spec.h, n_steps + 1)
    for (start, mode), (stop, _) in zip(switches, switches[1:] + [(n_steps + 1, -1)]):
        modes[start:stop] = mode

    used = [int(mm) for mm in np.unique(modes)]
    V = {mm: consensus_matrix(spec, dynamics, mm) for mm in used}
    Phi = {mm: rk4_matrix(network_matrix(spec, dynamics, mm), spec.h) for mm in used}

    S = np.empty((n_steps + 1, sum(d.size for d in dyn)))
    S[0] = np.concatenate([initial_state(spec, i, dynamics[i]) for i in ids])
    for k in range(n_steps):
        np.dot(Phi[modes[k]], S[k], out=S[k + 1])

    # Every read-out is linear in s (and v): whole trajectories at once.
    Cy = sla.block_diag(*(np.hstack([d.C, np.zeros((m, d.size - d.n))]) for d in dyn))
    Cu, Du = sla.block_diag(*(d.Cu for d in dyn)), sla.block_diag(*(d.Du for d in dyn))
    v = np.empty((n_steps + 1, n_agents * m))
    for mm in used:
        at = modes == mm
        v[at] = S[at] @ V[mm].T
    u = S @ Cu.T + v @ Du.T
    offsets = np.cumsum([0] + [d.size for d in dyn])
    shape = (n_steps + 1, n_agents, m)
    return NetworkResult(
        t=np.arange(n_steps + 1) * spec.h, ids=ids,
        states={i: np.ascontiguousarray(S[:, offsets[n]:offsets[n + 1]]) for n, i in enumerate(ids)},
        y=(S @ Cy.T).reshape(shape), z=S[:, _z_rows(dyn)].reshape(shape), u=u.reshape(shape),
        v=v.reshape(shape), modes=modes, target=spec.target())
