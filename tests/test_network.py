"""The in-process reference (agent_runtime.core.network.simulate) against independent oracles.

Nothing here compares the code under test with itself:

* the **matrix-exponential oracle** rebuilds, in this file and from the
  paper's equations only, the closed-loop network as one linear system
  ``d/dt col(x_i, xi_i, z_i) = A_net(mode) col(...)`` -- plant ``sys:agent``
  (A_i, B_i, C_i read from the TOML), the interface of ctr:state / ctr:output /
  thm:static-output with the design's X, U, K, L, R (from
  ``agent_runtime.core.design.design_agent``, *not* from ``LocalDynamics.M/N``),
  and ``v = -W^{-1} L_mode z`` (ctr:abs, rem:weighted) with the Laplacian
  built here from the edge list (not ``Digraph.laplacian()``) -- and
  integrates it exactly with ``scipy.linalg.expm`` on each dwell interval of
  the G1/G2 schedule (rem:switch);
* averages and limits are computed here from ``C_i x0_i`` and the edge list.
"""
from __future__ import annotations

import copy
import functools
import tomllib
from pathlib import Path

import numpy as np
import pytest
import scipy.linalg as sla
from hypothesis import HealthCheck, assume, given, settings
from hypothesis import strategies as st

from agent_runtime.core import network
from agent_runtime.core.control_law import LocalDynamics
from agent_runtime.core.design import design_agent
from agent_runtime.core.errors import ScenarioError
from agent_runtime.core.plant import check_assumptions, make_plant
from agent_runtime.core.scenario import ScenarioSpec, scenario_from_dict
from topology.graph import predicted_limit

ROOT = Path(__file__).resolve().parents[1]
PAPER = ROOT / "scenarios" / "paper.toml"


# --------------------------------------------------------------------------- scenario dicts


def paper_raw(**changes) -> dict:
    """scenarios/paper.toml parsed, with top-level keys replaced."""
    raw = tomllib.loads(PAPER.read_text())
    raw.update(copy.deepcopy(changes))
    return raw


def static_raw(**changes) -> dict:
    """Every agent qualifies for thm:static-output: relative degree one, minimum phase.

    The paper's agent 1 (1 / (s - 1)), 3 / (s - 2), (s + 2) / (s^2 - s + 2)
    and 1 / (s + 1); a fixed weighted undirected ring.
    """
    raw = {
        "name": "static-oracle", "h": 0.01, "t_final": 20.0, "controller": "static",
        "agents": [
            {"id": 1, "A": [[1.0]], "B": [[1.0]], "C": [[1.0]], "x0": [1.0]},
            {"id": 2, "A": [[2.0]], "B": [[1.0]], "C": [[3.0]], "x0": [-0.4]},
            {"id": 3, "A": [[0.0, 1.0], [-2.0, 1.0]], "B": [[0.0], [1.0]], "C": [[2.0, 1.0]],
             "x0": [0.5, -0.5]},
            {"id": 4, "A": [[-1.0]], "B": [[1.0]], "C": [[1.0]], "x0": [2.0]},
        ],
        "topology": {"graphs": {"ring": {"undirected": [[1, 2, 1.0], [2, 3, 0.5], [3, 4, 2.0],
                                                          [4, 1, 1.0]]}}},
    }
    raw.update(copy.deepcopy(changes))
    return raw


def unbalanced_raw(allow: bool = True) -> dict:
    """The paper's agents 1, 2, 4 on the directed cycle 1 -> 2 -> 3 -> 1, weights 1, 2, 3.

    Strongly connected, not balanced: node 1 hears 3 with weight 3 but is
    heard by 2 with weight 1, and so on.
    """
    return {
        "name": "unbalanced", "h": 0.01, "t_final": 30.0, "controller": "state",
        "allow_unbalanced": allow,
        "agents": [
            {"id": 1, "A": [[1.0]], "B": [[1.0]], "C": [[1.0]], "x0": [1.0]},
            {"id": 2, "A": [[0.0, 1.0], [-1.0, 0.0]], "B": [[0.0], [1.0]], "C": [[1.0, 0.0]],
             "x0": [-0.5, 0.3]},
            {"id": 3, "A": [[0.0, 1.0], [0.0, 0.0]], "B": [[0.0], [1.0]], "C": [[1.0, 0.0]],
             "x0": [2.0, -0.5]},
        ],
        "topology": {"graphs": {"cycle": {"edges": [[1, 2, 1.0], [2, 3, 2.0], [3, 1, 3.0]]}}},
    }


# --------------------------------------------------------------------------- the oracle


def oracle_laplacian(ids: list[int], edges: list[tuple[int, int, float]]) -> np.ndarray:
    """L = D_in - A from (j, i, a_ij) triples: agent i hears agent j with weight a_ij."""
    pos = {a: k for k, a in enumerate(ids)}
    L = np.zeros((len(ids), len(ids)))
    for j, i, w in edges:
        L[pos[i], pos[j]] -= w
        L[pos[i], pos[i]] += w
    return L


def graph_edges(table: dict) -> list[tuple[int, int, float]]:
    """The (j, i, a_ij) triples of one [topology.graphs.NAME] table (edges or undirected)."""
    out = []
    if "edges" in table:
        for e in table["edges"]:
            out.append((e[0], e[1], float(e[2]) if len(e) == 3 else 1.0))
    else:
        for e in table["undirected"]:
            w = float(e[2]) if len(e) == 3 else 1.0
            out += [(e[0], e[1], w), (e[1], e[0], w)]
    return out


def agent_blocks(A, B, C, d, controller: str) -> tuple[np.ndarray, np.ndarray]:
    """(F, G) with d/dt s_i = F s_i + G v_i, s_i = col(x_i, [xi_i], z_i), from the paper.

    ctr:state:  u = k (x - X z) + U z + R v
    ctr:output: u = k (xi - X z) + U z + R v,  xi' = A xi + b u - l (y - c xi)
    thm:static-output: u = k (y - z) + U z + R v
    and x' = A x + b u, y = c x, z' = v in every case.
    """
    n, m = B.shape
    if controller == "output":
        size = 2 * n + m
        I = np.eye(size)
        Sx, Sxi, Sz = I[:n], I[n:2 * n], I[2 * n:]
        u_s = d.K @ (Sxi - d.X @ Sz) + d.U @ Sz          # u = u_s s + R v
        y_s = C @ Sx
        F = np.vstack([A @ Sx + B @ u_s,
                       A @ Sxi + B @ u_s - d.L @ (y_s - C @ Sxi),
                       np.zeros((m, size))])
        G = np.vstack([B @ d.R, B @ d.R, np.eye(m)])
        return F, G
    size = n + m
    I = np.eye(size)
    Sx, Sz = I[:n], I[n:]
    if controller == "state":
        u_s = d.K @ (Sx - d.X @ Sz) + d.U @ Sz
    else:
        u_s = d.K @ (C @ Sx - Sz) + d.U @ Sz
    F = np.vstack([A @ Sx + B @ u_s, np.zeros((m, size))])
    G = np.vstack([B @ d.R, np.eye(m)])
    return F, G


def oracle_modes(raw: dict, h: float, n_steps: int) -> list[str]:
    """Graph name active during each step k = 0..n_steps (periodic or fixed schedule)."""
    topo = raw["topology"]
    names = list(topo["graphs"])
    if len(names) == 1 and topo.get("schedule", "fixed") == "fixed":
        return [names[0]] * (n_steps + 1)
    assert topo["schedule"] == "periodic"
    seq, dwell = topo["sequence"], float(topo["dwell"])
    return [seq[int(np.floor(k * h / dwell + 1e-9)) % len(seq)] for k in range(n_steps + 1)]


def oracle_trajectory(raw: dict, designs: dict, controller: str, h: float, n_steps: int,
                      weights=None) -> np.ndarray:
    """Exact solution at t_k = k h, rows = col(s_1, ..., s_N) in increasing agent id."""
    agents = sorted(raw["agents"], key=lambda a: a["id"])
    ids = [a["id"] for a in agents]
    Fs, Gs, s0, zrow = [], [], [], []
    offset = 0
    for a in agents:
        A, B, C = (np.atleast_2d(np.array(a[k], dtype=float)) for k in ("A", "B", "C"))
        F, G = agent_blocks(A, B, C, designs[a["id"]], controller)
        Fs.append(F)
        Gs.append(G)
        x0 = np.array(a["x0"], dtype=float)
        parts = [x0]
        if controller == "output":
            parts.append(np.array(a.get("xi0", np.zeros_like(x0)), dtype=float))
        parts.append(C @ x0)                                # z_i(0) = y_i(0)
        s0.append(np.concatenate(parts))
        m = B.shape[1]
        zrow.append(list(range(offset + F.shape[0] - m, offset + F.shape[0])))
        offset += F.shape[0]
    m = len(zrow[0])
    Z = np.zeros((len(ids) * m, offset))                    # picks col(z_1, ..., z_N)
    for k, rows in enumerate(zrow):
        for c, r in enumerate(rows):
            Z[k * m + c, r] = 1.0
    Winv = np.diag(1.0 / np.asarray(weights if weights is not None else np.ones(len(ids)), dtype=float))
    Fb, Gb = sla.block_diag(*Fs), sla.block_diag(*Gs)
    A_net = {}
    for gname, table in raw["topology"]["graphs"].items():
        L = oracle_laplacian(ids, graph_edges(table))
        A_net[gname] = Fb - Gb @ np.kron(Winv @ L, np.eye(m)) @ Z   # v = -W^{-1} L z
    modes = oracle_modes(raw, h, n_steps)
    S = np.empty((n_steps + 1, offset))
    start, s_start = 0, np.concatenate(s0)
    for k in range(n_steps + 1):
        if modes[k] != modes[start]:                       # a switch: restart from the exact state
            s_start = sla.expm(A_net[modes[start]] * ((k - start) * h)) @ s_start
            start = k
        S[k] = sla.expm(A_net[modes[start]] * ((k - start) * h)) @ s_start
    return S


# --------------------------------------------------------------------------- runs (cached)


@functools.lru_cache(maxsize=None)
def _run(kind: str, controller: str, h: float, t_final: float):
    raw = {"paper": paper_raw, "static": static_raw}[kind](h=h, t_final=t_final, controller=controller)
    spec = scenario_from_dict(copy.deepcopy(raw), source=f"<{kind}>")
    designs = {a.id: design_agent(a.plant, a.options) for a in spec.agents}
    dyn = {a.id: LocalDynamics.from_design(a.id, a.plant, designs[a.id]) for a in spec.agents}
    res = network.simulate(spec, dyn)
    return raw, spec, designs, res


def stacked(res: network.NetworkResult) -> np.ndarray:
    return np.hstack([res.states[i] for i in res.ids])


def initial_outputs(raw: dict) -> np.ndarray:
    """y_i(0) = C_i x0_i, computed from the TOML entries, rows in increasing id."""
    return np.array([np.atleast_2d(np.array(a["C"], dtype=float)) @ np.array(a["x0"], dtype=float)
                     for a in sorted(raw["agents"], key=lambda a: a["id"])])


# --------------------------------------------------------------------------- oracle agreement

# Measured max over every step point and every state component (x, xi, z) of
# |network.simulate - expm oracle|, h = 0.01:
#   paper, ctr:state   1.9e-9   (t in [0, 30], 3000 steps)
#   paper, ctr:output  2.3e-8   (the observers add the fast modes -3.3, -2.8, -3.0)
#   static, thm:static  3.2e-8   (t in [0, 20]; agent 2's loop A + b k c = -7)
# RK4's global error is C h^4 with h^4 = 1e-8: C ~ 0.2 for state feedback,
# ~ 2 for output feedback and ~ 3 for the static example, whose fastest
# modes (-7, -3.3, ...) dominate: the per-step relative error of a mode
# e^{lambda t} is |lambda h|^5 / 120.  The h^4 law itself is confirmed by the
# h -> h/2 ratio of ~16 below.  The tolerances leave a factor ~2.5-3 over the
# measured values and are still 1e5 below what a wrong sign or a missing term
# of an equation (an O(1e-2 .. 1) error) produces.
ORACLE_TOL = {("paper", "state"): 5e-9, ("paper", "output"): 6e-8, ("static", "static"): 1e-7}


@pytest.mark.parametrize("kind, controller", list(ORACLE_TOL))
def test_reference_matches_matrix_exponential(kind: str, controller: str) -> None:
    raw, spec, designs, res = _run(kind, controller, 0.01, 30.0 if kind == "paper" else 20.0)
    assert spec.n_steps == len(res.t) - 1
    S = oracle_trajectory(raw, designs, controller, spec.h, spec.n_steps)
    dev = np.abs(stacked(res) - S).max()
    assert dev < ORACLE_TOL[(kind, controller)], f"max deviation from the expm oracle {dev:.3g}"
    # the outputs and abstractions recorded by simulate are the read-outs of those states
    y0 = initial_outputs(raw)
    np.testing.assert_array_equal(res.z[0], y0)            # z_i(0) = y_i(0) exactly
    # the graph used at each step is the one of the schedule (switches at t = 5, 10, ...)
    names = [spec.schedule.modes[k].name for k in res.modes]
    assert names == oracle_modes(raw, spec.h, spec.n_steps)


@pytest.mark.parametrize("controller", ["state", "output"])
def test_rk4_is_fourth_order(controller: str) -> None:
    """Halving h divides the error against the expm oracle at t = 10 by about 2^4 = 16."""
    errors = []
    for h in (0.02, 0.01):
        raw, spec, designs, res = _run("paper", controller, h, 10.0)
        S = oracle_trajectory(raw, designs, controller, h, spec.n_steps)
        errors.append(np.abs(stacked(res)[-1] - S[-1]).max())
    ratio = errors[0] / errors[1]
    # measured at t = 10: state 6.0e-10 -> 3.7e-11 (ratio 16.0), output 1.3e-9 -> 8.0e-11
    # (16.2); both far above the round-off floor (~1e-15)
    assert 12 < ratio < 20, f"errors {errors}, ratio {ratio:.3g}"


# --------------------------------------------------------------------------- invariants and limits


def sum_drift(res: network.NetworkResult, w: np.ndarray) -> float:
    """max_k |sum_i w_i z_i(t_k) - sum_i w_i z_i(0)| relative to the size of the sum's terms."""
    wz = w[None, :, None] * res.z
    drift = np.abs(wz.sum(axis=1) - wz[0].sum(axis=0)).max()
    return float(drift / max(1.0, np.abs(wz).sum(axis=1).max()))


# The convergence tolerance: the slowest closed-loop mode left at t = 30 is
# measured at |e_i(30)| <= 1.1e-6 (agent 3, paper), the RK4 error is < 1e-7;
# 1e-4 is two orders above both and four below the spread of y(0) (2.5).
CONVERGED = 1e-4


@pytest.mark.parametrize("controller", ["state", "output"])
def test_paper_keeps_sum_and_reaches_average(controller: str) -> None:
    raw, spec, _, res = _run("paper", controller, 0.01, 30.0)
    assert sum_drift(res, np.ones(4)) < 1e-12
    ave = initial_outputs(raw).mean(axis=0)
    assert ave == pytest.approx([(1.0 - 0.5 + 0.6 + 2.0) / 4], abs=1e-15)
    np.testing.assert_allclose(res.y[-1], np.broadcast_to(ave, res.y[-1].shape), atol=CONVERGED, rtol=0)
    np.testing.assert_allclose(res.z[-1], np.broadcast_to(ave, res.z[-1].shape), atol=CONVERGED, rtol=0)


def test_static_output_feedback_keeps_sum_and_reaches_average() -> None:
    raw, spec, designs, res = _run("static", "static", 0.01, 20.0)
    assert all(d.controller == "static" and d.K.shape == (1, 1) for d in designs.values())
    assert sum_drift(res, np.ones(4)) < 1e-12
    ave = initial_outputs(raw).mean(axis=0)
    np.testing.assert_allclose(res.y[-1], np.broadcast_to(ave, res.y[-1].shape), atol=CONVERGED, rtol=0)


@pytest.mark.parametrize("controller", ["state", "output"])
def test_weighted_keeps_weighted_sum_and_reaches_weighted_average(controller: str) -> None:
    """rem:weighted: v_i = (1/w_i) sum_j a_ij (z_j - z_i) keeps sum w_i z_i."""
    w = np.array([1.0, 2.0, 3.0, 4.0])
    raw = paper_raw(controller=controller, t_final=40.0, weights=w.tolist())
    spec = scenario_from_dict(copy.deepcopy(raw))
    designs = {a.id: design_agent(a.plant, a.options) for a in spec.agents}
    dyn = {a.id: LocalDynamics.from_design(a.id, a.plant, designs[a.id]) for a in spec.agents}
    res = network.simulate(spec, dyn)
    assert sum_drift(res, w) < 1e-12
    y0 = initial_outputs(raw)
    target = (w[:, None] * y0).sum(axis=0) / w.sum()
    assert target == pytest.approx([0.98], abs=1e-15)
    assert abs(target[0] - y0.mean()) > 0.2                # the weights matter
    np.testing.assert_allclose(res.y[-1], np.broadcast_to(target, res.y[-1].shape), atol=CONVERGED, rtol=0)
    # and the weighted network is still the exact solution of -W^{-1} L z
    S = oracle_trajectory(raw, designs, controller, spec.h, spec.n_steps, weights=w)
    assert np.abs(stacked(res) - S).max() < 6e-8        # measured 4.0e-10 (state), 2.2e-8 (output)


def test_unbalanced_digraph_reaches_predicted_limit_not_average() -> None:
    with pytest.raises(ScenarioError, match="not balanced"):
        scenario_from_dict(unbalanced_raw(allow=False))
    raw = unbalanced_raw(allow=True)
    spec = scenario_from_dict(copy.deepcopy(raw))
    dyn = {a.id: LocalDynamics.from_design(a.id, a.plant, design_agent(a.plant, a.options))
           for a in spec.agents}
    res = network.simulate(spec, dyn)
    y0 = initial_outputs(raw)
    limit = np.atleast_1d(predicted_limit(spec.schedule.modes[0], y0))
    # independently: p^T L = 0 with L from the edge list gives the limit p^T z0 / sum p
    L = oracle_laplacian([1, 2, 3], graph_edges(raw["topology"]["graphs"]["cycle"]))
    p = sla.null_space(L.T)[:, 0]
    p = p / p.sum()
    assert np.all(p > 0)
    np.testing.assert_allclose(limit, p @ y0, rtol=0, atol=1e-12)
    np.testing.assert_allclose(res.z[-1], np.broadcast_to(limit, res.z[-1].shape), atol=CONVERGED, rtol=0)
    np.testing.assert_allclose(res.y[-1], np.broadcast_to(limit, res.y[-1].shape), atol=CONVERGED, rtol=0)
    ave = y0.mean(axis=0)
    assert abs(limit[0] - ave[0]) > 0.1, (limit, ave)    # limit 0.27..., average 0.83...
    assert np.abs(res.z[-1] - ave).min() > 0.1
    # the sum of z is NOT kept on an unbalanced graph
    assert abs(res.z[-1].sum() - res.z[0].sum()) > 0.1


# --------------------------------------------------------------------------- property test

entries = st.integers(-4, 4).map(lambda k: k / 2.0)
nonzero = entries.filter(lambda x: x != 0.0)


@st.composite
def plants(draw):
    """A random first- or second-order SISO plant, minimal, no zero at the origin."""
    n = draw(st.integers(1, 2))
    if n == 1:
        A, B, C = [[draw(entries)]], [[draw(nonzero)]], [[draw(nonzero)]]
    else:
        A = [[draw(entries) for _ in range(2)] for _ in range(2)]
        B = [[draw(entries)] for _ in range(2)]
        C = [[draw(entries) for _ in range(2)]]
    assume(not check_assumptions(make_plant("p", A, B, C)))
    x0 = [draw(entries) for _ in range(n)]
    return {"A": A, "B": B, "C": C, "x0": x0}


@settings(max_examples=25, deadline=None, suppress_health_check=[HealthCheck.too_slow,
                                                                   HealthCheck.filter_too_much])
@given(n=st.integers(2, 4), seed=st.integers(0, 2**20), data=st.data(),
       weighted=st.booleans(), controller=st.sampled_from(["state", "output"]))
def test_random_balanced_networks_keep_the_sum(n, seed, data, weighted, controller) -> None:
    agents = [dict(id=i, **data.draw(plants(), label=f"agent {i}")) for i in range(1, n + 1)]
    w = [data.draw(st.integers(1, 4), label=f"w{i}") * 0.5 for i in range(n)] if weighted else None
    raw = {"h": 0.01, "t_final": 1.0, "controller": controller, "agents": agents,
           "topology": {"graphs": {"g": {"preset": "random_balanced", "seed": seed}}}}
    if w:
        raw["weights"] = w
    spec: ScenarioSpec = scenario_from_dict(raw)
    g = spec.schedule.modes[0]
    # balanced, checked here from the edge list: in-weight = out-weight everywhere
    L = oracle_laplacian(list(g.nodes), [(e.src, e.dst, e.weight) for e in g.edges])
    np.testing.assert_allclose(L.sum(axis=0), 0.0, atol=1e-12)
    dyn = {a.id: LocalDynamics.from_design(a.id, a.plant, design_agent(a.plant, a.options))
           for a in spec.agents}
    res = network.simulate(spec, dyn)
    assert np.all(np.isfinite(res.z))
    assert sum_drift(res, np.ones(n) if w is None else np.array(w)) < 1e-12
