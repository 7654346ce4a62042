"""Property tests (hypothesis) for the topology package.

Strong connectivity is cross-checked against a plain reachability closure,
sum invariance against scipy.linalg.expm of the consensus flow ctr:abs.
"""
from __future__ import annotations

import numpy as np
from hypothesis import given, settings
from hypothesis import strategies as st
from scipy.linalg import expm

from agent_runtime.core.errors import GraphError
from topology import Edge, check_graph, digraph, periodic, predicted_limit, random_balanced, ring

FAST = settings(max_examples=50, deadline=None)


def _reach_closure(a: np.ndarray) -> np.ndarray:
    """R[i, j] = True if information flows from j to i (i hears j, maybe indirectly)."""
    n = a.shape[0]
    r = (a > 0) | np.eye(n, dtype=bool)
    for _ in range(n):
        r = r | ((r.astype(int) @ r.astype(int)) > 0)
    return r


@st.composite
def random_digraphs(draw, max_n=7):
    n = draw(st.integers(1, max_n))
    pairs = [(s, d) for s in range(1, n + 1) for d in range(1, n + 1) if s != d]
    chosen = draw(st.lists(st.sampled_from(pairs), unique=True, max_size=len(pairs))) if pairs else []
    ws = draw(st.lists(st.floats(0.1, 10.0), min_size=len(chosen), max_size=len(chosen)))
    return digraph(range(1, n + 1), [Edge(s, d, w) for (s, d), w in zip(chosen, ws)])


@FAST
@given(st.integers(1, 40), st.integers(0, 2**32 - 1), st.integers(0, 6))
def test_random_balanced_is_balanced_and_strongly_connected(n, seed, extra):
    g = random_balanced(n, seed, extra_cycles=extra)
    r = check_graph(g)
    assert r.balanced and r.strongly_connected, r.lines()
    lap = g.laplacian()
    ones = np.ones(n)
    np.testing.assert_allclose(ones @ lap, 0.0, atol=1e-12)  # 1^T L = 0
    np.testing.assert_allclose(lap @ ones, 0.0, atol=1e-12)  # L 1 = 0
    assert _reach_closure(g.adjacency()).all()


@FAST
@given(st.integers(2, 12), st.integers(0, 2**32 - 1), st.floats(0.01, 5.0))
def test_sum_of_z_invariant_on_balanced(n, seed, t):
    g = random_balanced(n, seed)
    z0 = np.random.default_rng(seed).normal(size=n)
    z = expm(-g.laplacian() * t) @ z0
    assert abs(z.sum() - z0.sum()) < 1e-9 * max(1.0, np.abs(z0).sum())
    assert abs(predicted_limit(g, z0) - z0.mean()) < 1e-10


@FAST
@given(random_digraphs())
def test_laplacian_rows_and_connectivity_match_independent(g):
    a = g.adjacency()
    lap = g.laplacian()
    np.testing.assert_allclose(lap.sum(axis=1), 0.0, atol=1e-12)
    for i in g.nodes:
        k = g.index(i)
        assert abs(g.in_weight(i) - a[k].sum()) < 1e-12
        assert abs(g.out_weight(i) - a[:, k].sum()) < 1e-12
    r = check_graph(g)
    closure = _reach_closure(a)
    assert r.strongly_connected == bool(closure.all())
    sym = _reach_closure(a + a.T)
    assert r.weakly_connected == bool(sym.all())
    # components partition the nodes, and mutual reachability is exactly "same component"
    comp_of = {v: c for c, comp in enumerate(r.components) for v in comp}
    assert sorted(comp_of) == sorted(g.nodes)
    for i in g.nodes:
        for j in g.nodes:
            mutual = closure[g.index(i), g.index(j)] and closure[g.index(j), g.index(i)]
            assert mutual == (comp_of[i] == comp_of[j])
    balanced = np.allclose(a.sum(axis=1), a.sum(axis=0), rtol=1e-12, atol=0)
    assert r.balanced == balanced
    if balanced:
        np.testing.assert_allclose(lap.sum(axis=0), 0.0, atol=1e-12)


@FAST
@given(random_digraphs(max_n=6), st.integers(0, 2**32 - 1))
def test_predicted_limit_is_invariant_of_the_flow(g, seed):
    r = check_graph(g)
    if len(r.root_components) != 1:
        try:
            predicted_limit(g, np.zeros(g.n))
        except GraphError:
            return
        raise AssertionError("expected GraphError for several root components")
    rng = np.random.default_rng(seed)
    z0 = rng.normal(size=g.n)
    w = rng.uniform(0.5, 2.0, size=g.n)
    lim = predicted_limit(g, z0, w)
    # the limit is an invariant of dz/dt = -W^{-1} L z: same value from z(t)
    z_t = expm(-np.diag(1 / w) @ g.laplacian() * 0.7) @ z0
    assert abs(predicted_limit(g, z_t, w) - lim) < 1e-8 * max(1.0, np.abs(z0).max())
    # and it is a convex combination of the initial values
    assert z0.min() - 1e-9 <= lim <= z0.max() + 1e-9
    # a consensus state is its own limit
    assert abs(predicted_limit(g, np.full(g.n, 3.25), w) - 3.25) < 1e-12


@FAST
@given(
    st.integers(1, 50),  # dwell in steps
    st.sampled_from([0.001, 0.01, 0.02, 0.05, 0.1, 0.25]),
    st.lists(st.integers(0, 2), min_size=1, max_size=5),
    st.integers(0, 5000),
)
def test_periodic_mode_at_step_formula(dwell_steps, h, sequence, k):
    modes = (ring(4), ring(4, directed=True), random_balanced(4, 7))
    s = periodic(modes, dwell_steps * h, sequence=sequence)
    assert s.steps(h).dwell_steps == dwell_steps
    assert s.mode_index_at_step(k, h) == sequence[(k // dwell_steps) % len(sequence)]
    # switch list agrees with the per-step lookup
    n_steps = min(k + 1, 600)
    sw = s.switch_steps(h, n_steps)
    assert sw[0][0] == 0
    cur = None
    expected = []
    for step in range(n_steps):
        m = s.mode_index_at_step(step, h)
        if m != cur:
            expected.append((step, m))
            cur = m
    assert sw == expected


@FAST
@given(st.integers(0, 4), st.integers(0, 3), st.integers(0, 4), st.integers(0, 3), st.booleans())
def test_every_bad_edge_is_reported(n_unknown, n_loops, n_bad_weight, n_dups, dup_node):
    # a clean ring on 1..8, then independent defects on distinct pairs, each one problem
    nodes = list(range(1, 9)) + ([3] if dup_node else [])
    edges = [(k, k % 8 + 1) for k in range(1, 9)]
    edges += [(1, 100 + k) for k in range(n_unknown)]  # unknown receiver
    edges += [(k + 1, k + 1) for k in range(n_loops)]  # self-loop
    edges += [(k + 1, k + 3, -1.0 * k) for k in range(n_bad_weight)]  # weight <= 0
    edges += [(k + 2, k + 1, 2.0) for k in range(n_dups)]  # new edges (the ring runs k -> k+1)
    edges += [(k + 2, k + 1, 3.0) for k in range(n_dups)]  # second copy: one duplicate each
    expected = n_unknown + n_loops + n_bad_weight + n_dups + int(dup_node)
    try:
        digraph(nodes, edges)
    except GraphError as err:
        assert len(err.problems) == expected, err.problems
    else:
        assert expected == 0
