"""Sites, direct endpoints and whom each agent dials (pure: no Zenoh)."""
from __future__ import annotations

import json

import pytest

from agent_runtime.transport.layout import (DEFAULT_DIRECT_PORT, Layout, Site, dial, local_sites, make_layout,
                                            parse_ids, parse_site, plain_direct_entries, read_direct_table)
from agent_runtime.transport.policy import SecurityError, neighbours

RING5 = {i: [(i - 2) % 5 + 1, i % 5 + 1] for i in range(1, 6)}  # agent i hears i-1 and i+1


def test_a_site_reads_name_hosts_port_and_ids():
    assert parse_site("west=10.0.1.1:1-3,7") == Site("west", ("10.0.1.1",), (1, 2, 3, 7))
    assert parse_site("east=10.0.2.1,east.lan:7500:4") == Site("east", ("10.0.2.1", "east.lan"), (4,), 7500)
    assert parse_site("v6=[::1]:1-2") == Site("v6", ("::1",), (1, 2))
    assert parse_site("v6=[::1]:7448:5") == Site("v6", ("::1",), (5,), 7448)
    assert parse_ids("3-5,1") == (3, 4, 5, 1)
    for bad, why in (("west", "expected NAME=HOST"), ("west=h", "expected NAME=HOST"), ("west=h:1-x", "'1-x'"),
                     ("west=h:5-2", "empty"), ("=h:", "expected")):
        with pytest.raises(ValueError, match=why):
            parse_site(bad)


@pytest.mark.parametrize("n, k", [(9, 3), (10, 3), (11, 3), (256, 3), (5, 5), (4, 1)])
def test_local_sites_split_the_agents_in_id_order_into_blocks_that_differ_by_at_most_one(n, k):
    ids = list(range(n, 0, -1))  # any order in, id order out
    sites = local_sites(ids, [7000 + m for m in range(k)])
    assert [s.name for s in sites] == [f"site{m}" for m in range(1, k + 1)]
    assert [i for s in sites for i in s.agents] == list(range(1, n + 1))  # every agent once, in order
    sizes = [len(s.agents) for s in sites]
    assert max(sizes) - min(sizes) <= 1 and min(sizes) >= 1, sizes
    assert [s.port for s in sites] == [7000 + m for m in range(k)]
    assert {s.hosts for s in sites} == {("127.0.0.1", "localhost")}
    make_layout(ids, sites=sites)  # a layout the bundle accepts


def test_more_sites_than_agents_is_refused_with_the_figures():
    with pytest.raises(SecurityError, match=r"cannot split 3 agents into 4 sites: expected 1 to 3 sites"):
        local_sites([1, 2, 3], [1, 2, 3, 4])


def test_a_layout_lists_every_problem_at_once():
    with pytest.raises(SecurityError) as e:
        make_layout([1, 2, 3, 4], sites=[Site("a b", ("h",), (1, 2)), Site("x", (), (2, 9)), Site("x", ("h",), ())],
                    monitor_site="nowhere", direct_port=70000)
    text = str(e.value)
    for part in ("site name 'a b'", "site 'x' has no host", "site 'x' has no agents", "['x'] are named twice",
                 "2 on a b, x", "[9] that the scenario does not have", "[3, 4] are on no site",
                 "the monitor's site 'nowhere'", "direct port 70000"):
        assert part in text, part
    assert len(e.value.problems) == 9


def test_direct_endpoints_follow_each_agents_site_and_round_trip():
    lay = make_layout([1, 2, 3, 4], sites=[parse_site("w=10.0.0.1:1,3"), parse_site("e=10.0.0.2:2,4")])
    assert lay.direct == {i: f"tls/10.0.0.{1 if i in (1, 3) else 2}:{DEFAULT_DIRECT_PORT + k}"
                          for k, i in enumerate([1, 2, 3, 4])}
    assert lay.routers() == ("router-w", "router-e") and lay.monitor_site == "w"
    assert lay.roles_of(lay.sites[1]) == ("agent-2", "agent-4")
    assert lay.site_of("launcher").name == "w" and lay.site_of("agent-4").name == "e"
    assert Layout.from_json(json.loads(json.dumps(lay.to_json()))) == lay
    one = make_layout([1, 2], hosts=("127.0.0.1",), router_endpoints=["tls/127.0.0.1:9000"], direct_port=None)
    assert one.single and one.routers() == ("router",) and one.direct == {}
    assert one.endpoints(one.sites[0]) == ("tls/127.0.0.1:9000",)


def test_each_pair_of_neighbours_has_one_dialer():
    dials = {i: dial(RING5, i) for i in RING5}
    assert dials == {1: [], 2: [1], 3: [2], 4: [3], 5: [1, 4]}
    pairs = [(i, j) for i, js in dials.items() for j in js]
    assert sorted(tuple(sorted(p)) for p in pairs) == sorted({tuple(sorted((i, j))) for i in RING5
                                                             for j in neighbours(RING5, i)})
    assert dial({1: [], 2: [1]}, 2) == [1] and dial({1: [2], 2: []}, 2) == [1]  # a one-way edge is a link too


def test_a_direct_table_is_checked_whole(tmp_path):
    good = tmp_path / "t.json"
    good.write_text(json.dumps({"1": "tcp/127.0.0.1:9001", "2": "tcp/127.0.0.1:9002"}))
    assert read_direct_table(str(good), [1, 2]) == {1: "tcp/127.0.0.1:9001", 2: "tcp/127.0.0.1:9002"}
    bad = tmp_path / "b.json"
    bad.write_text(json.dumps({"1": "nonsense", "x": "tcp/127.0.0.1:1"}))
    with pytest.raises(SecurityError) as e:
        read_direct_table(str(bad), [1, 2, 3])
    assert "'1'" in str(e.value) and "'x'" in str(e.value) and "[1, 2, 3] have no endpoint" in str(e.value)
    with pytest.raises(SecurityError, match="cannot read"):
        read_direct_table(str(tmp_path / "missing.json"), [1])
    entries = dict(plain_direct_entries(2, {1: "tcp/h:1", 2: "tcp/h:2"}, [1]))
    assert json.loads(entries["listen/endpoints"]) == ["tcp/h:2"]
    assert json.loads(entries["connect/endpoints"]) == ["tcp/h:1"]
    assert json.loads(entries["scouting/gossip/enabled"]) is False and json.loads(entries["mode"]) == "peer"
