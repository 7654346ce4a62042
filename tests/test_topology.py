"""Tests for topology.graph / topology.schedule / topology.presets.

Facts are checked against independent computations (hand-written matrices,
scipy.linalg.expm of the consensus flow), not against the module itself.
"""
from __future__ import annotations

import numpy as np
import pytest
from scipy.linalg import expm

from agent_runtime.core.errors import GraphError, ShapeError
from topology import (Edge, at_times, check_graph, check_schedule, complete, digraph, fixed, left_null_vector, paper_g1,
                      paper_g2, paper_schedule, path, periodic, predicted_limit, random_balanced,
                      require_consensus_graph, require_schedule, ring, star, undirected)


# -- graph basics ------------------------------------------------------------------
def test_paper_g1_laplacian_by_hand():
    expected = np.array(
        [[1, -1, 0, 0], [-1, 2, -1, 0], [0, -1, 2, -1], [0, 0, -1, 1]], dtype=float
    )
    np.testing.assert_array_equal(paper_g1().laplacian(), expected)


def test_paper_g2_convention_agent4_hears_agent1():
    g = paper_g2()
    # arrow 1 -> 4 : agent 4 hears agent 1, so dz4 = z1 - z4
    assert g.in_neighbours(4) == ((1, 1.0),)
    assert g.out_neighbours(1) == ((4, 1.0),)
    assert g.in_neighbours(1) == ((2, 1.0),)
    lap = g.laplacian()
    z = np.array([10.0, 20.0, 30.0, 40.0])
    dz = -lap @ z
    np.testing.assert_allclose(dz, [20 - 10, 30 - 20, 40 - 30, 10 - 40])
    assert g.has_edge(1, 4) and not g.has_edge(4, 1)


@pytest.mark.parametrize("g", [paper_g1(), paper_g2()], ids=["G1", "G2"])
def test_paper_graphs_balanced_and_strongly_connected(g):
    r = check_graph(g)
    assert r.strongly_connected and r.weakly_connected and r.balanced
    assert r.imbalances == ()
    assert r.components == ((1, 2, 3, 4),)
    require_consensus_graph(g)  # does not raise


def test_g1_undirected_g2_not():
    assert check_graph(paper_g1()).undirected
    assert not check_graph(paper_g2()).undirected


@pytest.mark.parametrize(
    "g",
    [paper_g1(), paper_g2(), ring(5), ring(5, directed=True), complete(4), star(5, center=3), path(6, 0.5),
     random_balanced(7, seed=3)],
)
def test_laplacian_row_and_column_sums(g):
    lap = g.laplacian()
    np.testing.assert_allclose(lap.sum(axis=1), 0.0, atol=1e-12)
    np.testing.assert_allclose(lap.sum(axis=0), 0.0, atol=1e-12)  # all of these are balanced
    # off-diagonal entries are -a_ij <= 0
    off = lap - np.diag(np.diag(lap))
    assert np.all(off <= 0)


def test_unbalanced_row_sums_zero_column_sums_not():
    g = digraph([1, 2, 3], [(1, 2), (2, 3), (3, 1), (1, 3, 2.0)])
    lap = g.laplacian()
    np.testing.assert_allclose(lap.sum(axis=1), 0.0)
    assert not np.allclose(lap.sum(axis=0), 0.0)


def test_adjacency_follows_node_order():
    g = digraph((3, 1, 2), [(1, 3, 2.5), (3, 2, 0.5)])
    a = g.adjacency()
    assert g.index(3) == 0 and g.index(1) == 1 and g.index(2) == 2
    assert a[0, 1] == 2.5  # a_31
    assert a[2, 0] == 0.5  # a_23
    assert a.sum() == 3.0
    assert g.in_weight(3) == 2.5 and g.out_weight(1) == 2.5 and g.out_weight(3) == 0.5


def test_neighbours_sorted_and_unknown_node():
    g = digraph([1, 2, 3, 4], [(4, 1, 1.0), (2, 1, 3.0), (3, 1, 2.0)])
    assert g.in_neighbours(1) == ((2, 3.0), (3, 2.0), (4, 1.0))
    assert g.in_neighbours(2) == ()
    with pytest.raises(GraphError, match="agent 9"):
        g.in_neighbours(9)
    with pytest.raises(GraphError):
        g.index(9)


def test_edge_order_does_not_matter_for_equality():
    a = digraph([1, 2, 3], [(1, 2), (2, 3), (3, 1)])
    b = digraph([1, 2, 3], [Edge(3, 1), Edge(1, 2), Edge(2, 3)])
    assert a == b and hash(a) == hash(b)


# -- validation ------------------------------------------------------------------------
def test_all_edge_problems_in_one_error():
    with pytest.raises(GraphError) as info:
        digraph(
            [1, 2, 3, 3],  # duplicate node 3                                   (1)
            [
                (1, 7),  # unknown receiver 7                                   (2)
                (8, 2),  # unknown sender 8                                     (3)
                (2, 2),  # self-loop                                            (4)
                (1, 2, 0.0),  # non-positive weight                             (5)
                (2, 3, float("inf")),  # non-finite weight                      (6)
                (3, 1, 1.0),
                (3, 1, 2.0),  # duplicate edge 3->1                             (7)
            ],
        )
    problems = info.value.problems
    assert len(problems) == 7, problems
    text = str(info.value)
    assert "node 3" in text and "twice" in text
    assert "receiver 7" in text and "sender 8" in text
    assert "edge 2->2: self-loop" in text
    assert "edge 1->2: weight must be > 0" in text and "found 0" in text
    assert "edge 2->3: weight must be finite" in text
    assert "edge 3->1: given 2 times" in text


def test_empty_nodes_and_bad_types():
    with pytest.raises(GraphError) as info:
        digraph([], [])
    assert len(info.value.problems) == 1
    with pytest.raises(GraphError) as info:
        digraph([1, "x"], [(1, 2.5)])
    assert len(info.value.problems) == 2  # bad node id, bad receiver id


def test_undirected_duplicate_pair_reported():
    with pytest.raises(GraphError) as info:
        undirected([1, 2, 3], [(1, 2), (2, 1), (2, 2), (1, 3, -1.0)])
    text = str(info.value)
    assert "edge 1->2: given 2 times" in text and "edge 2->1: given 2 times" in text
    assert "self-loop" in text
    assert "edge 1->3: weight must be > 0" in text and "edge 3->1: weight must be > 0" in text


def test_undirected_gives_both_directions():
    g = undirected([1, 2, 3], [(1, 2, 2.0), (2, 3)])
    assert g.in_neighbours(2) == ((1, 2.0), (3, 1.0))
    assert g.in_neighbours(1) == ((2, 2.0),)
    assert check_graph(g).undirected


# -- consensus requirements -------------------------------------------------------------
def test_unbalanced_refused_with_both_numbers_per_node():
    # 1->2 (w1), 2->3 (w1), 3->1 (w1), 1->3 (w2): node 1 in 1 / out 3, node 3 in 3 / out 1, node 2 ok
    g = digraph([1, 2, 3], [(1, 2), (2, 3), (3, 1), (1, 3, 2.0)], name="U")
    with pytest.raises(GraphError) as info:
        require_consensus_graph(g)
    problems = info.value.problems
    assert "graph U, node 1: in-weight 1 differs from out-weight 3" in problems
    assert "graph U, node 3: in-weight 3 differs from out-weight 1" in problems
    assert not any("node 2" in p for p in problems)
    assert any("balanced" in p and "cor:state" in p and "allow_unbalanced" in p for p in problems)
    assert len(problems) == 3
    r = require_consensus_graph(g, allow_unbalanced=True)  # strongly connected: accepted
    assert r.strongly_connected and not r.balanced
    assert len(r.imbalances) == 2


def test_not_strongly_connected_names_components():
    # {1,2} undirected, {3,4} undirected, 2 -> 3: agents 1,2 never hear 3,4
    g = digraph([1, 2, 3, 4], [(1, 2), (2, 1), (3, 4), (4, 3), (2, 3)], name="D")
    r = check_graph(g)
    assert not r.strongly_connected and r.weakly_connected
    assert r.components == ((1, 2), (3, 4))
    assert r.root_components == ((1, 2),) and r.sink_components == ((3, 4),)
    with pytest.raises(GraphError) as info:
        require_consensus_graph(g, allow_unbalanced=True)
    text = str(info.value)
    assert "{1, 2} | {3, 4}" in text
    assert "agents {1, 2} hear no agent outside them" in text
    assert "agents {3, 4} are heard by no agent outside them" in text
    # connectivity and balance problems together
    with pytest.raises(GraphError) as info:
        require_consensus_graph(g)
    text = str(info.value)
    assert "not strongly connected" in text and "node 2: in-weight 1 differs from out-weight 2" in text


def test_disconnected_report():
    g = digraph([1, 2, 3], [(1, 2), (2, 1)])
    r = check_graph(g)
    assert not r.weakly_connected and r.weak_components == ((1, 2), (3,))
    assert any("weakly connected: no" in line for line in r.lines())


def test_what_names_the_graph():
    g = digraph([1, 2], [(1, 2)])
    with pytest.raises(GraphError, match="graph G7 is not strongly connected"):
        require_consensus_graph(g, allow_unbalanced=True, what="graph G7")


# -- predicted limit ----------------------------------------------------------------------
def _flow_limit(g, z0, weights=None, t=400.0):
    lap = g.laplacian()
    w = np.ones(g.n) if weights is None else np.asarray(weights, float)
    return expm(-np.diag(1.0 / w) @ lap * t) @ np.asarray(z0, float)


def _random_unbalanced_sc(seed):
    rng = np.random.default_rng(seed)
    n = 6
    edges = {(i, i % n + 1): float(rng.uniform(0.5, 2.0)) for i in range(1, n + 1)}  # directed ring: SC
    for _ in range(6):
        s, d = (int(x) for x in rng.choice(np.arange(1, n + 1), 2, replace=False))
        edges[(s, d)] = float(rng.uniform(0.5, 2.0))
    return digraph(range(1, n + 1), [(s, d, w) for (s, d), w in edges.items()])


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_predicted_limit_unbalanced_matches_flow(seed):
    g = _random_unbalanced_sc(seed)
    assert check_graph(g).strongly_connected and not check_graph(g).balanced
    rng = np.random.default_rng(100 + seed)
    z0 = rng.normal(size=g.n)
    w = rng.uniform(0.5, 3.0, size=g.n)
    for weights in (None, w):
        final = _flow_limit(g, z0, weights)
        assert np.ptp(final) < 1e-9  # consensus reached
        lim = predicted_limit(g, z0, weights)
        assert isinstance(lim, float)
        assert lim == pytest.approx(final.mean(), abs=1e-9)
    # for an unbalanced graph the limit is generally not the average
    assert abs(predicted_limit(g, z0) - z0.mean()) > 1e-6


def test_predicted_limit_weighted_balanced_is_weighted_average():
    g = random_balanced(5, seed=11)
    z0 = np.array([1.0, -2.0, 3.5, 0.0, 7.0])
    w = np.array([1.0, 2.0, 0.5, 4.0, 1.5])
    expected = float(w @ z0 / w.sum())
    assert predicted_limit(g, z0, w) == pytest.approx(expected, rel=1e-12)
    np.testing.assert_allclose(_flow_limit(g, z0, w), expected, atol=1e-9)
    assert predicted_limit(g, z0) == pytest.approx(z0.mean(), rel=1e-12)


def test_predicted_limit_mimo_per_channel():
    g = _random_unbalanced_sc(5)
    z0 = np.random.default_rng(0).normal(size=(g.n, 3))
    lim = predicted_limit(g, z0)
    assert lim.shape == (3,)
    final = _flow_limit(g, z0)
    np.testing.assert_allclose(final, np.broadcast_to(lim, final.shape), atol=1e-9)


def test_left_null_vector_positive():
    g = _random_unbalanced_sc(3)
    p = left_null_vector(g)
    assert np.all(p > 0) and p.sum() == pytest.approx(1.0)
    np.testing.assert_allclose(p @ g.laplacian(), 0.0, atol=1e-12)


def test_predicted_limit_leader_and_no_common_value():
    # 2 and 3 hear 1, nobody hears 2 or 3 back: everybody goes to z0 of agent 1
    g = digraph([1, 2, 3], [(1, 2), (2, 3)])
    z0 = np.array([5.0, -1.0, 2.0])
    assert predicted_limit(g, z0) == pytest.approx(5.0)
    np.testing.assert_allclose(_flow_limit(g, z0, t=200.0), 5.0, atol=1e-9)
    two_roots = digraph([1, 2, 3], [(1, 3), (2, 3)])
    with pytest.raises(GraphError, match="no common consensus value"):
        predicted_limit(two_roots, z0)


def test_predicted_limit_bad_shapes():
    g = paper_g1()
    with pytest.raises(ShapeError) as info:
        predicted_limit(g, np.zeros(3), weights=[1.0, -1.0, 1.0, 1.0])
    assert len(info.value.problems) == 2


# -- presets ---------------------------------------------------------------------------
def test_presets_shapes():
    assert len(path(5).edges) == 8
    assert len(ring(5).edges) == 10 and len(ring(5, directed=True).edges) == 5
    assert ring(5, directed=True).in_neighbours(1) == ((5, 1.0),)
    assert len(complete(4).edges) == 12
    assert star(4, center=2).in_neighbours(2) == ((1, 1.0), (3, 1.0), (4, 1.0))
    assert len(ring(2).edges) == 2 and len(ring(1).edges) == 0
    for g in (path(1), ring(1), complete(1), random_balanced(1, 0)):
        assert check_graph(g).consensus_ok


def test_random_balanced_deterministic():
    assert random_balanced(8, seed=42) == random_balanced(8, seed=42)
    assert random_balanced(8, seed=42) != random_balanced(8, seed=43)


# -- schedules -------------------------------------------------------------------------
def test_paper_schedule_mode_at_step():
    s = paper_schedule()
    h = 0.01
    assert s.dwell == 5.0 and s.period == 10.0
    for k in (0, 1, 250, 499):
        assert s.mode_index_at_step(k, h) == 0
    for k in (500, 501, 999):
        assert s.mode_index_at_step(k, h) == 1
    for k in (1000, 1499):
        assert s.mode_index_at_step(k, h) == 0
    assert s.mode_index_at_step(1500, h) == 1
    assert s.mode_at_step(700, h).name == "G2"
    assert s.switch_steps(h, 2001) == [(0, 0), (500, 1), (1000, 0), (1500, 1), (2000, 0)]
    assert s.switch_steps(h, 2000) == [(0, 0), (500, 1), (1000, 0), (1500, 1)]
    assert s.mode_index_at_time(4.999) == 0 and s.mode_index_at_time(5.0) == 1
    assert s.steps(h).dwell_steps == 500
    require_schedule(s)


def test_step_must_divide_dwell():
    s = paper_schedule()
    with pytest.raises(GraphError) as info:
        s.steps(0.03)
    text = str(info.value)
    assert "dwell 5" in text and "h = 0.03" in text and "166.66" in text
    with pytest.raises(GraphError):
        s.mode_index_at_step(0, 0.03)
    # 0.1 and 0.001 are not exact in binary; the tolerance still accepts them
    assert s.steps(0.1).dwell_steps == 50
    assert s.steps(0.001).dwell_steps == 5000


def test_explicit_times():
    g1, g2 = paper_g1(), paper_g2()
    s = at_times((g1, g2), (0.0, 0.3, 1.0), (0, 1, 0))
    s2 = at_times((g1, g2), (0.3, 1.0), (0, 1, 0))  # switching instants only
    assert s == s2
    st = s.steps(0.1)
    assert st.start_steps == (0, 3, 10)
    assert [s.mode_index_at_step(k, 0.1) for k in range(12)] == [0, 0, 0, 1, 1, 1, 1, 1, 1, 1, 0, 0]
    assert s.mode_index_at_step(10**6, 0.1) == 0  # last mode forever
    assert s.switch_steps(0.1, 100) == [(0, 0), (3, 1), (10, 0)]
    assert s.mode_index_at_time(0.3) == 1 and s.mode_index_at_time(0.2999) == 0
    with pytest.raises(GraphError) as info:
        s.steps(0.2)
    text = str(info.value)
    assert "switch time 0.3" in text and "h = 0.2" in text and "1.49999" in text
    assert len(info.value.problems) == 1  # 1.0 / 0.2 = 5 is fine


def test_fixed_schedule():
    s = fixed(paper_g2())
    assert s.mode_index_at_step(12345, 0.01) == 0
    assert s.switch_steps(0.037, 10) == [(0, 0)]
    assert s.union() == paper_g2()
    assert check_schedule(s).ok


def test_malformed_schedule_all_problems():
    g1 = paper_g1()
    g3 = path(3)
    with pytest.raises(GraphError) as info:
        from topology import Schedule

        Schedule((g1, g3), (0, 2, -1), switch_times=(1.0, 0.5))
    text = str(info.value)
    problems = info.value.problems
    assert "missing {4}" in text
    assert "sequence[1]" in text and "sequence[2]" in text
    assert "switch_times[0]: expected 0" in text
    assert "switch_times[1]" in text
    assert "expected one start time per sequence entry (3), found 2" in text
    assert len(problems) == 6


def test_modes_reordered_to_common_node_order():
    g_a = digraph((1, 2, 3), [(1, 2), (2, 3), (3, 1)], name="A")
    g_b = digraph((3, 2, 1), [(1, 3), (3, 2), (2, 1)], name="B")
    s = periodic((g_a, g_b), 1.0)
    assert s.modes[1].nodes == (1, 2, 3)
    np.testing.assert_array_equal(s.modes[1].laplacian(), g_a.laplacian().T)


def _split_modes():
    # each alone: two undirected pieces; the union is the path 1-2-3-4
    ga = undirected([1, 2, 3, 4], [(1, 2), (3, 4)], name="Ga")
    gb = undirected([1, 2, 3, 4], [(2, 3)], name="Gb")
    return ga, gb


def test_union_over_period_accepted_with_report_line():
    ga, gb = _split_modes()
    s = periodic((ga, gb), 2.0)
    r = require_schedule(s)
    assert not r.every_mode_strongly_connected and r.union_strongly_connected
    assert "mode Ga alone is not strongly connected; the union over one period is" in r.notes
    assert "mode Gb alone is not strongly connected; the union over one period is" in r.notes
    assert any("mode Ga alone" in line for line in r.lines())
    u = s.union()
    assert u.edges == path(4).edges and u.nodes == (1, 2, 3, 4)
    assert u.name == "union(Ga, Gb)"
    # the same with the paper graph mix
    assert require_schedule(periodic((paper_g1(), paper_g2()), 5.0)).every_mode_strongly_connected


def test_union_not_strongly_connected_refused():
    ga, _ = _split_modes()
    gc = undirected([1, 2, 3, 4], [(1, 2)], name="Gc")
    s = periodic((ga, gc), 1.0)
    with pytest.raises(GraphError) as info:
        require_schedule(s)
    text = str(info.value)
    assert "union over one period" in text and "{1, 2} | {3, 4}" in text


def test_explicit_last_mode_must_be_strongly_connected():
    ga, gb = _split_modes()
    # ends on Gb forever: refused even though Ga u Gb is strongly connected
    with pytest.raises(GraphError, match="mode Gb is active forever from t = 2"):
        require_schedule(at_times((ga, gb), (0.0, 1.0, 2.0), (0, 1, 1)))
    # ends on G1 forever: earlier split modes are fine
    r = require_schedule(at_times((ga, gb, paper_g1()), (0.0, 1.0, 2.0), (0, 1, 2)))
    assert any("mode Ga (active on [0, 1)) alone is not strongly connected" in n for n in r.notes)


def test_schedule_balance_and_unused_modes():
    u = digraph([1, 2, 3], [(1, 2), (2, 3), (3, 1), (1, 3, 2.0)], name="U")
    bad = digraph([1, 2, 3], [(1, 2)], name="Bad")  # never used
    s = periodic((u, ring(3), bad), 1.0, sequence=(0, 1))
    with pytest.raises(GraphError) as info:
        require_schedule(s)
    problems = info.value.problems
    assert "mode U, node 1: in-weight 1 differs from out-weight 3" in problems
    assert "mode U, node 3: in-weight 3 differs from out-weight 1" in problems
    assert not any("Bad" in p for p in problems)
    r = require_schedule(s, allow_unbalanced=True)
    assert any("mode Bad is never active" in n for n in r.notes)
    assert not r.balanced


def test_union_weights_max_and_in_neighbours_union():
    g_a = digraph([1, 2, 3], [(1, 2, 2.0), (2, 3), (3, 1)], name="A")
    g_b = digraph([1, 2, 3], [(1, 2, 0.5), (3, 2, 4.0), (2, 1)], name="B")
    s = periodic((g_a, g_b), 1.0)
    assert s.in_neighbours_union(2) == ((1, 2.0), (3, 4.0))
    assert s.in_neighbours_union(1) == ((2, 1.0), (3, 1.0))
