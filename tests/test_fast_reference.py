"""The fast reference (agent_runtime.core.fast_reference.simulate_fast) against the exact one and an oracle.

* **Against the exact mode** (``network.simulate``, the lockstep kernel the
  runtime reproduces bit for bit) on every bundled scenario, switching (G1/G2),
  weights, the unbalanced digraph, MIMO, output and static feedback: the two
  compute the same RK4 map in different summation orders, so they agree to
  round-off.  Tolerance: ``REL_TOL = 1e-12`` of each field's scale (max |.|
  over the exact trajectory).  Measured max deviations (full horizons, 3000 or
  4000 steps) are 3e-15 .. 2.2e-14 of the scale; the shortened horizons used
  here print theirs (``pytest -s``).
* **Against the matrix exponential** on each dwell interval: the closed
  network matrix is built here from the paper's equations (the interface of
  ctr:state / ctr:output / thm:static-output with the design's X, U, K, L, R,
  via ``tests.test_network.agent_blocks``; v = -W^{-1} L z with the Laplacian
  built here from the edge list), *not* from the module under test.  From the
  fast state at the start of an interval, the exact solution is
  ``x_j = expm(A j h) s_start = E^j s_start`` (E = expm(hA)); RK4 applies
  ``Phi^j`` with Phi the degree-4 Taylor polynomial of hA, and the error
  recursion ``e_(j+1) = Phi e_j + (Phi - E) x_j`` bounds it by
  ``sum_(i<j) |Phi^(j-1-i)| |(Phi - E) x_i|`` (the one-step truncation along
  the exact solution, carried forward), plus round-off; and
  ``|Phi - E| <= |hA|^5/120 e^|hA|``, the Taylor remainder.
* **The invariant** sum_i q_i z_i (agent_runtime/core/invariant.py) is kept to
  round-off over the whole horizon, and the outputs reach the target.
"""
from __future__ import annotations

import argparse
import functools
import itertools
from pathlib import Path

import numpy as np
import pytest
import scipy.linalg as sla

from agent_runtime import api, cli
from agent_runtime.core import invariant, network
from agent_runtime.core.control_law import LocalDynamics
from agent_runtime.core.design import design_agent
from agent_runtime.core.errors import ConsensusError
from agent_runtime.core.fast_reference import simulate_fast
from agent_runtime.core.scenario import ScenarioSpec, load_scenario
from tests.test_network import agent_blocks, graph_edges, oracle_laplacian, oracle_modes

SCENARIOS = Path(__file__).resolve().parents[1] / "scenarios"
BUNDLED = sorted(p for p in SCENARIOS.glob("*.toml")
                 if p.name not in ("paper-as-printed.toml", "membership.toml", "async.toml", "async-membership.toml"))
# membership.toml schedules a join and a leave: the fast mode refuses it (test below); async.toml has
# timing = "async", each agent with its own h, and async-membership.toml: no lockstep reference
# (tests/test_async_network.py, tests/test_scenarios_bundled.py)
FIELDS = ("y", "z", "u", "v")
REL_TOL = 1e-12
# t = 12 covers the switches at 5 and 10 (G1 -> G2 -> G1) of the periodic scenarios.
SHORT_T = 12.0


@functools.cache
def _setup(name: str, t_final: float | None):
    spec = load_scenario(SCENARIOS / f"{name}.toml", t_final=t_final)
    designs = {a.id: design_agent(a.plant, a.options) for a in spec.agents}
    dyn = {a.id: LocalDynamics.from_design(a.id, a.plant, designs[a.id]) for a in spec.agents}
    return spec, designs, dyn


def stacked(res: network.NetworkResult) -> np.ndarray:
    return np.hstack([res.states[i] for i in res.ids])


def test_every_bundled_kind_is_covered() -> None:
    specs = [load_scenario(p) for p in BUNDLED]
    controllers = {a.controller for s in specs for a in s.agents}
    assert controllers == {"state", "output", "static"}
    assert any(len(s.schedule.used_modes) > 1 for s in specs)          # switching
    assert any(s.weighted for s in specs) and any(s.unbalanced for s in specs)
    assert any(s.agents[0].plant.B.shape[1] > 1 for s in specs)        # MIMO
    assert any(len(s.agents) >= 16 for s in specs)


# --------------------------------------------------------------------------- against the exact mode


@pytest.mark.parametrize("path", BUNDLED, ids=[p.stem for p in BUNDLED])
def test_fast_agrees_with_exact_mode(path: Path) -> None:
    spec, _, dyn = _setup(path.stem, SHORT_T)
    exact = network.simulate(spec, dyn)
    fast = simulate_fast(spec, dyn)
    assert fast.ids == exact.ids
    np.testing.assert_array_equal(fast.t, exact.t)
    np.testing.assert_array_equal(fast.modes, exact.modes)
    np.testing.assert_array_equal(fast.target, exact.target)
    if len(spec.schedule.used_modes) > 1:
        assert len(set(fast.modes.tolist())) > 1                        # the switches are inside the horizon
    worst = {}
    for name, a, b in [("states", stacked(exact), stacked(fast))] + [(f, getattr(exact, f), getattr(fast, f))
                                                                      for f in FIELDS]:
        assert a.shape == b.shape, name
        worst[name] = float(np.abs(a - b).max() / np.abs(a).max())
    for i in spec.ids:
        assert fast.states[i].shape == exact.states[i].shape
    print(f"\n{path.stem}: {spec.n_steps} steps, max |fast - exact| / scale: "
          + ", ".join(f"{k} {v:.1e}" for k, v in worst.items()))
    assert max(worst.values()) < REL_TOL, worst


def test_fast_takes_n_steps_like_exact_mode() -> None:
    spec, _, dyn = _setup("paper", SHORT_T)
    exact, fast = network.simulate(spec, dyn, n_steps=700), simulate_fast(spec, dyn, n_steps=700)
    assert fast.y.shape == exact.y.shape == (701, 4, 1)
    np.testing.assert_array_equal(fast.modes, exact.modes)
    assert np.abs(fast.y - exact.y).max() < REL_TOL * np.abs(exact.y).max()


def test_missing_dynamics_are_named() -> None:
    spec, _, dyn = _setup("paper", SHORT_T)
    with pytest.raises(ConsensusError) as err:
        simulate_fast(spec, {i: d for i, d in dyn.items() if i not in (2, 4)})
    assert "agent 2" in str(err.value) and "agent 4" in str(err.value)


# --------------------------------------------------------------------------- against the matrix exponential


def oracle_network_matrices(spec: ScenarioSpec, designs: dict) -> dict[str, np.ndarray]:
    """Graph name -> A_net with d/dt col(s_i) = A_net col(s_i), from the paper's equations."""
    Fs, Gs, zrows, offset = [], [], [], 0
    for a in spec.agents:
        F, G = agent_blocks(a.plant.A, a.plant.B, a.plant.C, designs[a.id], a.controller)
        m = a.plant.B.shape[1]
        Fs.append(F)
        Gs.append(G)
        zrows += list(range(offset + F.shape[0] - m, offset + F.shape[0]))
        offset += F.shape[0]
    m = spec.agents[0].plant.B.shape[1]
    Z = np.eye(offset)[zrows]                                # picks col(z_1, ..., z_N)
    w = np.ones(len(spec.agents)) if spec.weights is None else np.array(spec.weights)
    ids = [a.id for a in spec.agents]
    out = {}
    for gname, table in spec.raw["topology"]["graphs"].items():
        if "edges" in table or "undirected" in table:
            edges = graph_edges(table)
        else:                                                # a preset: the edge list the preset drew
            g = next(g for g in spec.schedule.modes if g.name == gname)
            edges = [(e.src, e.dst, e.weight) for e in g.edges]
        L = oracle_laplacian(ids, edges)
        out[gname] = sla.block_diag(*Fs) - sla.block_diag(*Gs) @ np.kron(np.diag(1 / w) @ L, np.eye(m)) @ Z
    return out


def rk4_bound_and_exact(A: np.ndarray, h: float, s0: np.ndarray, n: int):
    """The exact solution x_j = e^(A j h) s0 and b_j >= |Phi^j s0 - x_j|_2, j = 0..n-1.

    The error e_j = Phi^j s0 - x_j obeys e_(j+1) = Phi e_j + (Phi - E) x_j
    (E = e^(Ah), Phi the degree-4 Taylor polynomial of hA), so
    |e_j| <= sum_(i<j) |Phi^(j-1-i)| |(Phi - E) x_i|.  Also returns the defect
    |Phi - E|_2 and the Taylor remainder bound |hA|^5/120 e^|hA| it must obey.
    """
    hA = h * A
    eye = np.eye(len(A))
    Phi = eye + hA + hA @ hA / 2 + hA @ hA @ hA / 6 + hA @ hA @ hA @ hA / 24
    E = sla.expm(hA)
    r = float(np.linalg.norm(hA, 2))
    x, defects, p_norms = np.empty((n, len(A))), np.empty(n), np.empty(n)
    x[0], P = s0, eye
    for j in range(n):
        if j:
            x[j] = E @ x[j - 1]                               # e^(A j h) = E^j
        defects[j] = np.linalg.norm(Phi @ x[j] - E @ x[j])
        p_norms[j] = np.linalg.norm(P, 2)
        P = Phi @ P
    bound = np.concatenate([[0.0], np.convolve(p_norms, defects)[:n - 1]])
    return x, bound, float(np.linalg.norm(Phi - E, 2)), r ** 5 / 120 * np.exp(r)


@pytest.mark.parametrize("path", BUNDLED, ids=[p.stem for p in BUNDLED])
def test_fast_matches_matrix_exponential_per_dwell_interval(path: Path) -> None:
    spec, designs, dyn = _setup(path.stem, None)
    res = simulate_fast(spec, dyn)
    S = stacked(res)
    h, n_steps = spec.h, spec.n_steps
    A_net = oracle_network_matrices(spec, designs)
    names = oracle_modes(spec.raw, h, n_steps)
    starts = [k for k in range(n_steps + 1) if k == 0 or names[k] != names[k - 1]] + [n_steps + 1]
    scale = float(np.abs(S).max())
    worst, worst_bound, intervals = 0.0, 0.0, 0
    for start, stop in itertools.pairwise(starts):
        stop = min(stop + 1, n_steps + 1)                   # the interval's end point is stepped in this mode
        x, bound, defect, taylor = rk4_bound_and_exact(A_net[names[start]], h, S[start], stop - start)
        assert defect <= taylor
        err = np.linalg.norm(S[start:stop] - x, axis=1)
        allowed = bound + REL_TOL * scale                   # truncation + round-off
        assert np.all(err <= allowed), (path.stem, start + int(np.argmax(err - allowed)))
        worst, worst_bound = max(worst, float(err.max())), max(worst_bound, float(allowed.max()))
        intervals += 1
    assert intervals == len(starts) - 1 >= 1
    print(f"\n{path.stem}: {intervals} dwell intervals, max |fast - expm|_2 = {worst:.2e} "
          f"(largest RK4 bound {worst_bound:.2e})")
    # the bound is a real check: a wrong term of an equation makes an error of order 1e-2 .. 1
    assert worst_bound < 1e-5 * max(1.0, scale)


# --------------------------------------------------------------------------- the invariant


@pytest.mark.parametrize("path", BUNDLED, ids=[p.stem for p in BUNDLED])
def test_fast_keeps_the_invariant_and_converges(path: Path) -> None:
    spec, _, dyn = _setup(path.stem, None)
    res = simulate_fast(spec, dyn)
    q = spec.consensus_weights()
    drift = float(invariant.drift(q, res.z, res.z[0]).max())
    tol = invariant.drift_tolerance(q, res.z[0])
    print(f"\n{path.stem}: drift of sum q_i z_i over {spec.n_steps} steps = {drift:.1e} (tolerance {tol:.1e})")
    assert drift < tol
    y0 = spec.initial_outputs()
    np.testing.assert_allclose(res.y[-1], np.broadcast_to(res.target, res.y[-1].shape), rtol=0,
                               atol=1e-4 * max(1.0, float(np.ptp(y0))))


# --------------------------------------------------------------------------- where users find it


def test_api_and_cli_fast_mode(capsys: pytest.CaptureFixture[str]) -> None:
    spec = api.scenario(SCENARIOS / "paper.toml", t_final=SHORT_T)
    fast, exact = api.simulate(spec, fast=True), api.simulate(spec)
    _, _, dyn = _setup("paper", SHORT_T)
    np.testing.assert_array_equal(fast.y, simulate_fast(spec, dyn).y)
    np.testing.assert_array_equal(exact.y, network.simulate(spec, dyn).y)
    assert np.abs(fast.y - exact.y).max() < REL_TOL * np.abs(exact.y).max()
    args = argparse.Namespace(scenario=str(SCENARIOS / "paper.toml"), controller=None, t_final=SHORT_T,
                              csv=None, fast=True, allow_large=False)
    assert cli.simulate.cmd_simulate(args) == 0
    out = capsys.readouterr().out
    assert "fast mode" in out and f"{spec.n_steps} RK4 steps" in out
    args.fast = False
    assert cli.simulate.cmd_simulate(args) == 0
    assert "fast mode" not in capsys.readouterr().out


def test_the_fast_mode_refuses_scheduled_joins_and_leaves() -> None:
    spec = load_scenario(SCENARIOS / "membership.toml")
    with pytest.raises(ConsensusError) as info:
        simulate_fast(spec, {})
    assert "agents [3, 6]" in str(info.value) and "exact mode" in str(info.value)
