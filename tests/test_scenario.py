"""Scenario-file errors (agent_runtime.core.scenario): every bad file gets one ScenarioError.

The error names the file, the key and what was expected, and lists every
problem found (``err.problems``), so that a user fixes a file in one pass.
"""
from __future__ import annotations

import re
import textwrap
from pathlib import Path

import numpy as np
import pytest

from agent_runtime.core.errors import ScenarioError
from agent_runtime.core.scenario import load_scenario

ROOT = Path(__file__).resolve().parents[1]
PAPER = ROOT / "scenarios" / "paper.toml"
AS_PRINTED = ROOT / "scenarios" / "paper-as-printed.toml"

# A small valid scenario; the tests below break it one key at a time.
GOOD = textwrap.dedent("""\
    name = "small"
    h = 0.01
    t_final = 1.0
    seed = 2
    controller = "state"

    [[agents]]
    id = 1
    A = [[1.0]]
    B = [[1.0]]
    C = [[1.0]]
    x0 = [1.0]

    [[agents]]
    id = 2
    A = [[0.0, 1.0], [-1.0, 0.0]]
    B = [[0.0], [1.0]]
    C = [[1.0, 0.0]]
    x0 = [-0.5, 0.3]

    [[agents]]
    id = 3
    A = [[-1.0]]
    B = [[1.0]]
    C = [[2.0]]
    x0 = [0.25]

    [topology]
    schedule = "fixed"

    [topology.graphs.G]
    undirected = [[1, 2], [2, 3]]
    """)


def write(tmp_path: Path, text: str, name: str = "s.toml") -> Path:
    p = tmp_path / name
    p.write_text(text)
    return p


def load_error(path: Path, **kw) -> ScenarioError:
    with pytest.raises(ScenarioError) as info:
        load_scenario(path, **kw)
    err = info.value
    assert str(path) in str(err), f"the error does not name the file:\n{err}"
    return err


def test_good_file_loads(tmp_path: Path) -> None:
    spec = load_scenario(write(tmp_path, GOOD))
    assert spec.ids == (1, 2, 3) and spec.n_steps == 100 and spec.h == 0.01


# --------------------------------------------------------------------------- many problems at once


def _count(problems, pattern: str) -> int:
    return sum(1 for p in problems if re.search(pattern, p))


def test_several_problems_reported_in_one_error(tmp_path: Path) -> None:
    """Unknown key, t_final, B's shape, a NaN entry, an edge to agent 9: all five in one error.

    Agents 4 and 5 have unusable plants but stay in the graphs' node set, so
    the edges naming them are not reported again as "not a known agent": only
    agent 9, which no [[agents]] table declares, is.
    """
    text = GOOD.replace("t_final = 1.0", "t_final = 1.005\nbogus = 3")
    text = text.replace("[topology]", textwrap.dedent("""\
        [[agents]]
        id = 4
        A = [[0.0, 1.0], [-2.0, -3.0]]
        B = [[0.0], [1.0], [5.0]]
        C = [[1.0, 0.0]]
        x0 = [0.0, 0.0]

        [[agents]]
        id = 5
        A = [[nan]]
        B = [[1.0]]
        C = [[1.0]]
        x0 = [1.0]

        [topology]"""))
    text = text.replace("undirected = [[1, 2], [2, 3]]", "undirected = [[1, 2], [2, 3], [3, 4], [4, 5], [5, 1], [3, 9]]")
    err = load_error(write(tmp_path, text))
    probs = err.problems
    primary = {  # what: (pattern, how many lines)
        "unknown key": (r"^\(top level\): unknown key 'bogus'", 1),
        "t_final": (r"^t_final: must be a whole number of steps h = 0.01", 1),
        "B shape": (r"^agents\[3\] \(agent 4\): agent 4: B must have shape \(2, m\).*found \(3, 1\)", 1),
        "non-finite": (r"^agents\[4\] \(agent 5\): agent 5: A must be finite, found NaN/inf at \(0, 0\)", 1),
        # the undirected pair [3, 9] is the two edges 3->9 and 9->3
        "edge to 9": (r"^topology\.graphs\.G: edge (3->9: receiver|9->3: sender) 9 is not a known agent", 2),
    }
    for what, (pattern, count) in primary.items():
        assert _count(probs, pattern) == count, f"{what} missing:\n" + "\n".join(probs)
    follow_on = [p for p in probs if re.search(r"(sender|receiver) [45] is not a known agent", p)]
    assert not follow_on, "\n".join(follow_on)
    others = [p for p in probs if not any(re.search(q, p) for q, _ in primary.values())]
    assert not others, "\n".join(others)
    assert len(probs) == sum(c for _, c in primary.values())
    assert f"{len(probs)} problem(s)" in str(err)


def test_unbalanced_graph_reported_with_other_problems(tmp_path: Path) -> None:
    text = GOOD.replace("t_final = 1.0", "t_final = 1.005\nbogus = 3")
    text = text.replace('controller = "state"', 'controller = "pid"')
    text = text.replace("id = 3\n", "id = 3\nname = \"three\"\nstatic_lambda = inf\n")
    # the directed cycle 1 -> 2 -> 3 -> 1 with weights 1, 2, 1: nodes 2 and 3 are unbalanced
    text = text.replace("undirected = [[1, 2], [2, 3]]", "edges = [[1, 2, 1.0], [2, 3, 2.0], [3, 1, 1.0]]")
    err = load_error(write(tmp_path, text))
    probs = err.problems
    assert _count(probs, r"^\(top level\): unknown key 'bogus'") == 1
    assert _count(probs, r"^t_final: must be a whole number") == 1
    assert _count(probs, r"^controller: expected one of \['state', 'output', 'static'\], found 'pid'") == 1
    assert _count(probs, r"^agents\[2\] \(three\)\.static_lambda: expected a finite number, found inf") == 1
    assert _count(probs, r"^topology: mode G is not balanced") == 1
    assert _count(probs, r"^topology: mode G, node 2: in-weight 1 differs from out-weight 2") == 1
    assert _count(probs, r"^topology: mode G, node 3: in-weight 2 differs from out-weight 1") == 1
    assert len(probs) == 7, "\n".join(probs)


def _all_six_problems(tmp_path: Path) -> Path:
    """Every agent in the graphs; agent 2 has a bad B, agent 3 a NaN; G1 names agent 9, G2 is unbalanced."""
    text = textwrap.dedent("""\
        h = 0.01
        t_final = 1.005
        bogus = 3

        [[agents]]
        id = 1
        A = [[1.0]]
        B = [[1.0]]
        C = [[1.0]]
        x0 = [1.0]

        [[agents]]
        id = 2
        A = [[0.0, 1.0], [-1.0, 0.0]]
        B = [[0.0], [1.0], [2.0]]
        C = [[1.0, 0.0]]
        x0 = [-0.5, 0.3]

        [[agents]]
        id = 3
        A = [[nan]]
        B = [[1.0]]
        C = [[2.0]]
        x0 = [0.25]

        [topology]
        schedule = "periodic"
        dwell = 0.5
        sequence = ["G1", "G2"]

        [topology.graphs.G1]
        undirected = [[1, 2], [2, 3], [3, 9]]

        [topology.graphs.G2]
        edges = [[1, 2, 1.0], [2, 3, 2.0], [3, 1, 1.0]]
        """)
    return write(tmp_path, text)


def test_all_problems_reported_when_broken_agents_are_in_the_graph(tmp_path: Path) -> None:
    err = load_error(_all_six_problems(tmp_path))
    probs = err.problems
    assert _count(probs, r"unknown key 'bogus'") == 1
    assert _count(probs, r"^t_final: must be a whole number") == 1
    assert _count(probs, r"^agents\[1\] \(agent 2\): agent 2: B must have shape") == 1
    assert _count(probs, r"^agents\[2\] \(agent 3\): agent 3: A must be finite") == 1
    # only agent 9 is unknown: agents 2 and 3 exist, even though their plants are broken
    assert _count(probs, r"is not a known agent") == 2          # edges 3->9 and 9->3
    assert _count(probs, r"not a known agent") == _count(probs, r"9 is not a known agent")
    assert _count(probs, r"mode G2 is not balanced") == 1
    assert _count(probs, r"mode G2, node \d: in-weight") == 2   # nodes 2 and 3
    assert len(probs) == 4 + 2 + 3, "\n".join(probs)


# --------------------------------------------------------------------------- single problems


def test_paper_as_printed_is_refused_naming_agent_3() -> None:
    err = load_error(AS_PRINTED)
    assert len(err.problems) == 1
    (p,) = err.problems
    assert p.startswith("agents[2] (agent 3): agent 3: the plant has a transmission zero at s = 0")
    assert "regulator equations A X + B U = 0, C X = I have no solution" in p
    assert "not reachable for agent 3" in p
    for other in ("agent 1", "agent 2", "agent 4"):
        assert other not in str(err)


def test_not_toml(tmp_path: Path) -> None:
    err = load_error(write(tmp_path, "h = 0.01\n[[agents]\nA = [[1.0]]\n"))
    assert "not valid TOML" in str(err)
    assert len(err.problems) == 1


def test_missing_file(tmp_path: Path) -> None:
    err = load_error(tmp_path / "nowhere.toml")
    assert "cannot read the scenario file" in str(err)


def test_h_must_divide_the_dwell(tmp_path: Path) -> None:
    text = PAPER.read_text().replace("h = 0.01", "h = 0.03")    # 30 / 0.03 = 1000 steps, 5 / 0.03 is not whole
    err = load_error(write(tmp_path, text))
    assert len(err.problems) == 1, str(err)
    (p,) = err.problems
    assert p.startswith("topology:")
    assert "dwell 5: step h = 0.03 does not divide it" in p and "expected an integer" in p


UNBALANCED = GOOD.replace("undirected = [[1, 2], [2, 3]]", "edges = [[1, 2, 1.0], [2, 3, 2.0], [3, 1, 3.0]]")


def test_unbalanced_graph_lists_each_node_with_both_weights(tmp_path: Path) -> None:
    err = load_error(write(tmp_path, UNBALANCED))
    text = str(err)
    assert "mode G is not balanced" in text and "allow_unbalanced" in text
    # node i: in-weight (sum_j a_ij) vs out-weight (sum_k a_ki); 1 hears 3 (3), is heard by 2 (1), ...
    for node, din, dout in ((1, 3, 1), (2, 1, 2), (3, 2, 3)):
        assert f"node {node}: in-weight {din} differs from out-weight {dout}" in text
    assert len(err.problems) == 4


def test_allow_unbalanced_is_accepted(tmp_path: Path) -> None:
    spec = load_scenario(write(tmp_path, UNBALANCED.replace("seed = 2", "seed = 2\nallow_unbalanced = true")))
    assert spec.allow_unbalanced
    assert any("not balanced (allowed)" in line for line in spec.schedule_report)
    err = load_error(write(tmp_path, UNBALANCED.replace("seed = 2", 'seed = 2\nallow_unbalanced = "yes"'), "b.toml"))
    assert "allow_unbalanced: expected true or false" in str(err)


@pytest.mark.parametrize("weights", ["[1.0, 2.0]", "[1.0, 2.0, 3.0, 4.0]", "[1.0, -2.0, 3.0]", "[1.0, 0.0, 3.0]",
                                     "[1.0, nan, 3.0]", "2.0"])
def test_weights_must_be_one_positive_number_per_agent(tmp_path: Path, weights: str) -> None:
    err = load_error(write(tmp_path, GOOD.replace("seed = 2", f"seed = 2\nweights = {weights}")))
    assert len(err.problems) == 1
    assert err.problems[0].startswith("weights: expected one positive number per agent (3), found")


def test_weights_accepted_in_increasing_agent_id(tmp_path: Path) -> None:
    spec = load_scenario(write(tmp_path, GOOD.replace("seed = 2", "seed = 2\nweights = [1.0, 2.0, 5.0]")))
    assert spec.weighted and [spec.weight(i) for i in (1, 2, 3)] == [1.0, 2.0, 5.0]
    y0 = [1.0, -0.5, 0.5]
    assert spec.target()[0] == pytest.approx((1.0 * y0[0] + 2.0 * y0[1] + 5.0 * y0[2]) / 8.0)


def test_unknown_controller(tmp_path: Path) -> None:
    err = load_error(write(tmp_path, GOOD.replace('controller = "state"', 'controller = "pid"')))
    assert err.problems == ("controller: expected one of ['state', 'output', 'static'], found 'pid'",)
    text = GOOD.replace("id = 2\n", 'id = 2\ncontroller = "lqg"\n')
    err = load_error(write(tmp_path, text, "b.toml"))
    assert err.problems == ("agents[1] (agent 2).controller: expected one of ['state', 'output', 'static'], "
                            "found 'lqg'",)


# Each row: a replacement in GOOD, the key the message must name, and what it must say was expected.
BAD_KEYS = [
    ("h = 0.01", "h = -0.01", "h", "expected a number > 0"),
    ("h = 0.01", 'h = "small"', "h", "expected a number"),
    ("t_final = 1.0\n", "\n", "t_final", "is required"),
    ("t_final = 1.0", "t_final = inf", "t_final", "expected a finite number"),
    ("seed = 2", "seed = 2.5", "seed", "expected an integer"),
    ("seed = 2", "seed = 2\ntelemetry_every = 0", "telemetry_every", "expected an integer > 0"),
    ("[[agents]]\n", "[defaults.k]\nmethod = \"magic\"\n\n[[agents]]\n", "defaults.k.method",
     "expected one of ['lqr', 'place', 'given']"),
    ("[[agents]]\n", "[defaults.l]\nmethod = \"lqr\"\nqq = 1\n\n[[agents]]\n", "defaults.l",
     "unknown key 'qq'; did you mean 'q'?"),
    ("C = [[2.0]]\n", "\n", "agents[2] (agent 3)", "missing C (every agent needs A, B and C)"),
    ("x0 = [0.25]", "x0 = [0.25, 1.0]", "agents[2] (agent 3).x0", "expected 1 numbers (the plant has n = 1"),
    ("x0 = [0.25]", "x0 = [0.25]\nxi0 = [nan]", "agents[2] (agent 3).xi0", "expected finite numbers"),
    ("x0 = [0.25]", "x0 = [0.25]\ncolour = 1", "agents[2] (agent 3)", "unknown key 'colour'"),
    ("x0 = [0.25]", "x0 = [0.25]\nk = { method = \"place\" }", "agents[2] (agent 3).k.poles",
     "method \"place\" needs a list of poles"),
    ("x0 = [0.25]", "x0 = [0.25]\nk = { method = \"given\" }", "agents[2] (agent 3).k.value",
     "method \"given\" needs value"),
    ("x0 = [0.25]", "x0 = [0.25]\nstatic_lambda = 0.5", "agents[2] (agent 3).static_lambda",
     "needs lambda > 1"),
    ("id = 3\n", "id = 2\n", "agents[2].id", "agent id 2 appears twice"),
    ("id = 3\n", "id = 0\n", "agents[2].id", "expected a positive integer"),
    ('schedule = "fixed"', 'schedule = "sometimes"', "topology.schedule",
     "expected one of ['fixed', 'periodic', 'times']"),
    ('schedule = "fixed"', 'schedule = "periodic"', "topology.dwell", "is required"),
    ('schedule = "fixed"', 'schedule = "fixed"\nsequence = ["H"]', "topology.sequence", "names ['H'] are not graphs"),
    ('schedule = "fixed"', 'schedule = "times"\nsequence = ["G", "G"]\ntimes = [0.0]', "topology.times",
     "expected one switching time per entry of sequence (2)"),
    ("undirected = [[1, 2], [2, 3]]", 'preset = "hypercube"', "topology.graphs.G.preset",
     "expected one of ['path', 'ring', 'directed_ring', 'complete', 'star', 'random_balanced']"),
    ("undirected = [[1, 2], [2, 3]]", "undirected = [[1, 2], [2, 3]]\npreset = \"ring\"", "topology.graphs.G",
     "expected exactly one of edges, undirected, preset"),
    ("undirected = [[1, 2], [2, 3]]", "edges = [1, 2]", "topology.graphs.G.edges",
     "expected a list of [from, to] or [from, to, weight]"),
    ("undirected = [[1, 2], [2, 3]]", "undirected = [[1, 2], [2, 3, -1.0]]", "topology.graphs.G",
     "weight must be > 0"),
    ("undirected = [[1, 2], [2, 3]]", "undirected = [[1, 2]]", "topology",
     "not strongly connected"),
]


@pytest.mark.parametrize("old, new, key, expected", BAD_KEYS, ids=[r[2] + ":" + r[3][:24] for r in BAD_KEYS])
def test_bad_key_named_with_what_was_expected(tmp_path: Path, old: str, new: str, key: str, expected: str) -> None:
    assert old in GOOD
    err = load_error(write(tmp_path, GOOD.replace(old, new, 1)))
    hits = [p for p in err.problems if p.startswith(key) and expected in p]
    assert hits, f"no problem starting with {key!r} saying {expected!r}:\n{err}"


# --------------------------------------------------------------------------- bugs found and fixed
# Each of these ended in a bare Python error before it was fixed; now each is one ScenarioError.


def test_negative_seed_is_a_scenario_error(tmp_path: Path) -> None:
    load_error(write(tmp_path, GOOD.replace("seed = 2", "seed = -1").replace("x0 = [0.25]\n", "")))


def test_not_utf8_is_a_scenario_error(tmp_path: Path) -> None:
    p = tmp_path / "latin1.toml"
    p.write_bytes(b'name = "caf\xe9"\n')
    load_error(p)


def test_non_numeric_switching_time_is_a_scenario_error(tmp_path: Path) -> None:
    text = GOOD.replace('schedule = "fixed"', 'schedule = "times"\nsequence = ["G", "G"]\ntimes = [0.0, "soon"]')
    load_error(write(tmp_path, text))


# --------------------------------------------------------------------------- digest


def test_digest_ignores_comments_and_layout(tmp_path: Path) -> None:
    text = PAPER.read_text()
    relaid = "# another comment\n\n" + re.sub(r"(?m)^(\w+) = ", r"\1=", text).replace("\n\n", "\n\n\n")
    relaid = relaid.replace("[[agents]]\nid = 1", "[[agents]]   # the first agent\nid = 1")
    relaid = relaid.replace("x0=[1.0]", "x0 = [ 1.0 ]   # x_1(0)")
    assert relaid != text
    a = load_scenario(PAPER)
    b = load_scenario(write(tmp_path, relaid))
    assert a.digest == b.digest


@pytest.mark.parametrize("old, new", [("x0 = [1.0]", "x0 = [1.5]"), ("dwell = 5.0", "dwell = 2.5"),
                                      ("q = 10.0", "q = 11.0"), ("[0.0, 0.0, 1.0]]", "[0.0, 0.5, 1.0]]")])
def test_digest_changes_with_a_number(tmp_path: Path, old: str, new: str) -> None:
    text = PAPER.read_text()
    assert old in text
    changed = load_scenario(write(tmp_path, text.replace(old, new, 1)))
    assert changed.digest != load_scenario(PAPER).digest


def test_controller_override_changes_the_digest() -> None:
    base = load_scenario(PAPER)
    assert base.agents[0].controller == "state"
    out = load_scenario(PAPER, controller="output")
    assert all(a.controller == "output" for a in out.agents)
    assert out.digest != base.digest
    assert load_scenario(PAPER, controller="static").digest not in (base.digest, out.digest)
    # overriding with the file's own choice is the same content
    assert load_scenario(PAPER, controller="state").digest == base.digest
    # and the t_final override is part of the content too
    assert load_scenario(PAPER, t_final=10.0).digest != base.digest


def test_controller_override_replaces_per_agent_choices(tmp_path: Path) -> None:
    path = write(tmp_path, GOOD.replace("id = 2\n", 'id = 2\ncontroller = "output"\n'))
    spec = load_scenario(path)
    assert [a.controller for a in spec.agents] == ["state", "output", "state"]
    over = load_scenario(path, controller="state")
    assert [a.controller for a in over.agents] == ["state", "state", "state"]
    assert over.digest != spec.digest


# --------------------------------------------------------------------------- unknown keys, in every table

TOPOLOGY_KEYS = "schedule, sequence, dwell, times, graphs"
GRAPH_KEYS = "edges, undirected, preset, weight, center, seed"

# Each row: a replacement in GOOD and the exact problem it must give (and be the only one).
UNKNOWN_KEYS = [
    ('schedule = "fixed"', 'schedule = "fixed"\nseqence = ["G"]',
     f"topology: unknown key 'seqence'; did you mean 'sequence'? (the keys of [topology] are {TOPOLOGY_KEYS})"),
    ('schedule = "fixed"', 'schedule = "fixed"\nfoo = 1',
     f"topology: unknown key 'foo' (the keys of [topology] are {TOPOLOGY_KEYS})"),
    ("undirected = [[1, 2], [2, 3]]", "undirected = [[1, 2], [2, 3]]\nweights = 2",
     "topology.graphs.G: unknown key 'weights'; did you mean 'weight'? "
     f"(the keys of a [topology.graphs.NAME] table are {GRAPH_KEYS})"),
    ("[[agents]]\n", '[defaults]\ncontroler = "output"\n\n[[agents]]\n',
     "defaults: unknown key 'controler'; 'controller' is a key of the top level (the keys of [defaults] are k, l)"),
    ("seed = 2", "seed = 2\nweigths = [1.0, 2.0, 3.0]",
     "(top level): unknown key 'weigths'; did you mean 'weights'? (the keys of the top level are name, "
     "description, h, t_final, seed, controller, telemetry_every, allow_unbalanced, on_departure, timing, weights, "
     "defaults, agents, topology)"),
    ("x0 = [0.25]", "x0 = [0.25]\nX0 = [0.5]",
     "agents[2] (agent 3): unknown key 'X0'; did you mean 'x0'? (the keys of an [[agents]] table are id, name, "
     "A, B, C, x0, xi0, controller, k, l, R, static_lambda, leave_at, join_at, h)"),
    ("x0 = [0.25]", "x0 = [0.25]\nk = { method = \"lqr\", qq = 2.0 }",
     "agents[2] (agent 3).k: unknown key 'qq'; did you mean 'q'? (the keys of a gain table are method, q, r, "
     "poles, value)"),
]


@pytest.mark.parametrize("old, new, expected", UNKNOWN_KEYS, ids=[r[2].split(":")[0] for r in UNKNOWN_KEYS])
def test_unknown_key_in_any_table_is_named_with_a_suggestion(tmp_path: Path, old: str, new: str,
                                                            expected: str) -> None:
    assert old in GOOD
    err = load_error(write(tmp_path, GOOD.replace(old, new, 1)))
    assert err.problems == (expected,)


def test_a_typo_in_every_table_is_reported_at_once(tmp_path: Path) -> None:
    text = GOOD.replace("seed = 2", "seed = 2\nhh = 0.02")
    text = text.replace("[[agents]]\n", "[defaults]\nkk = { method = \"lqr\" }\n\n[defaults.l]\nrr = 1.0\n\n"
                        "[[agents]]\n", 1)
    text = text.replace("x0 = [0.25]", "x0 = [0.25]\nnmae = \"three\"")
    text = text.replace('schedule = "fixed"', 'schedule = "fixed"\nsequnce = ["G"]')
    text = text.replace("undirected = [[1, 2], [2, 3]]", "undirected = [[1, 2], [2, 3]]\nedge = [[1, 3]]")
    err = load_error(write(tmp_path, text))
    found = {p.split(": unknown key ")[0]: p.split("'")[1:4:2] for p in err.problems}
    assert found == {"(top level)": ["hh", "h"], "defaults": ["kk", "k"], "defaults.l": ["rr", "r"],
                     "agents[2] (agent 3)": ["nmae", "name"], "topology": ["sequnce", "sequence"],
                     "topology.graphs.G": ["edge", "edges"]}, "\n".join(err.problems)
    assert len(err.problems) == 6


# Keys of the right table that the table's own choice does not use are errors too: they would be ignored.
UNUSED_KEYS = [
    ("undirected = [[1, 2], [2, 3]]", "undirected = [[1, 2], [2, 3]]\nweight = 2.0",
     "topology.graphs.G.weight: is used by preset 'path' only, not by a graph given by undirected; "
     "an edge's weight is its third entry, [from, to, weight]"),
    ("undirected = [[1, 2], [2, 3]]", 'preset = "ring"\nweight = 2.0',
     "topology.graphs.G.weight: is used by preset 'path' only, not by preset 'ring'"),
    ("undirected = [[1, 2], [2, 3]]", 'preset = "path"\ncenter = 2',
     "topology.graphs.G.center: is used by preset 'star' only, not by preset 'path'"),
    ('schedule = "fixed"', 'schedule = "fixed"\ndwell = 0.5',
     "topology.dwell: is used by schedule 'periodic' only; this schedule is 'fixed'"),
    ('schedule = "fixed"\n', "times = [0.0]\n",
     "topology.times: is used by schedule 'times' only; this schedule is 'fixed' (the default with 1 graph(s))"),
    ("x0 = [0.25]", "x0 = [0.25]\nk = { method = \"lqr\", poles = [-1.0] }",
     "agents[2] (agent 3).k.poles: is used by method 'place' only; this table's method is 'lqr'"),
    ("x0 = [0.25]", "x0 = [0.25]\nk = { value = [[-2.0]], poles = [-1.0] }",
     "agents[2] (agent 3).k.poles: is used by method 'place' only; this table's method is 'given'"),
    ("x0 = [0.25]", "x0 = [0.25]\nk = { poles = [-1.0], q = 3.0 }",
     "agents[2] (agent 3).k.q: is used by method 'lqr' only; this table's method is 'place'"),
]


@pytest.mark.parametrize("old, new, expected", UNUSED_KEYS, ids=[r[2].split(":")[0] for r in UNUSED_KEYS])
def test_a_key_the_table_does_not_use_is_an_error(tmp_path: Path, old: str, new: str, expected: str) -> None:
    assert old in GOOD
    err = load_error(write(tmp_path, GOOD.replace(old, new, 1)))
    assert err.problems == (expected,)


def test_the_keys_a_table_uses_are_accepted(tmp_path: Path) -> None:
    text = GOOD.replace("undirected = [[1, 2], [2, 3]]", 'preset = "path"\nweight = 2.0')
    text = text.replace("x0 = [0.25]", "x0 = [0.25]\nk = { method = \"place\", poles = [-3.0] }")
    spec = load_scenario(write(tmp_path, text))
    assert {e.weight for e in spec.schedule.modes[0].edges} == {2.0}
    assert spec.agent(3).options.k.poles == (-3.0 + 0j,)


# --------------------------------------------------------------------------- bounds

WHY_MAX = ("every number of a scenario is at most 1e+100 in magnitude, so that a product of three of them stays "
           "below 1e300 and a run cannot overflow")
WHY_MIN = "a positive quantity is at least 1e-100, so that its reciprocal obeys the 1e+100 bound too"
WHY_ID = ("agent ids must fit a signed 32-bit integer, the widest that every consumer of an id (the wire format, "
          "the recording's integer columns) holds")
BIG_ID = 2**64

BOUNDS = [
    ("undirected = [[1, 2], [2, 3]]", "undirected = [[1, 2], [2, 3, 1e300]]",
     f"topology.graphs.G.undirected[1]: [2, 3, 1e+300]: expected a weight in [1e-100, 1e+100], found 1e+300 "
     f"({WHY_MAX})"),
    ("undirected = [[1, 2], [2, 3]]", "edges = [[1, 2, 1e-300], [2, 1], [2, 3], [3, 2]]",
     f"topology.graphs.G.edges[0]: [1, 2, 1e-300]: expected a weight in [1e-100, 1e+100], found 1e-300 "
     f"({WHY_MIN})"),
    ("x0 = [0.25]", "x0 = [1e300]",
     f"agents[2] (agent 3).x0: expected numbers with |x| <= 1e+100, found 1e+300 at [0] ({WHY_MAX})"),
    ("x0 = [0.25]", "x0 = [0.25]\nxi0 = [-1e101]",
     f"agents[2] (agent 3).xi0: expected numbers with |x| <= 1e+100, found -1e+101 at [0] ({WHY_MAX})"),
    ("A = [[-1.0]]", "A = [[-1e300]]",
     f"agents[2] (agent 3).A: expected numbers with |x| <= 1e+100, found -1e+300 at (0, 0) ({WHY_MAX})"),
    ("x0 = [0.25]", "x0 = [0.25]\nR = [[2e100]]",
     f"agents[2] (agent 3).R: expected numbers with |x| <= 1e+100, found 2e+100 at (0, 0) ({WHY_MAX})"),
    ("x0 = [0.25]", "x0 = [0.25]\nk = { q = 1e200 }",
     f"agents[2] (agent 3).k.q: expected numbers with |x| <= 1e+100, found 1e+200 at (0, 0) ({WHY_MAX})"),
    ("x0 = [0.25]", "x0 = [0.25]\nstatic_lambda = 1e300",
     f"agents[2] (agent 3).static_lambda: expected a number in (1, 1e+100], found 1e+300 ({WHY_MAX})"),
    ("id = 3\n", f"id = {BIG_ID}\n",
     f"agents[2].id: expected an integer in [1, 2147483647], found {BIG_ID} ({WHY_ID})"),
    ("id = 3\n", f"id = {2**31}\n",
     f"agents[2].id: expected an integer in [1, 2147483647], found {2**31} ({WHY_ID})"),
    ("seed = 2", "seed = 2\nweights = [1.0, 1e300, 1.0]",
     f"weights[1]: expected a number in [1e-100, 1e+100], found 1e+300 ({WHY_MAX})"),
    ("seed = 2", "seed = 2\nweights = [1.0, 1e-300, 1.0]",
     f"weights[1]: expected a number in [1e-100, 1e+100], found 1e-300 ({WHY_MIN})"),
    ("h = 0.01", "h = 1e-200", f"h: expected a number in [1e-100, 1e+100], found 1e-200 ({WHY_MIN})"),
    ('schedule = "fixed"', 'schedule = "times"\nsequence = ["G", "G"]\ntimes = [0.0, 1e300]',
     f"topology.times[1]: expected a number in [0, 1e+100], found 1e+300 ({WHY_MAX})"),
    ("seed = 2", f"seed = {10**20}",
     "seed: expected an integer in [-2**63, 2**63 - 1], found 100000000000000000000 "
     "(the range of a TOML integer, 64-bit)"),
    ("x0 = [0.25]", f"x0 = [{10**400}]",
     "agents[2].x0[0]: expected an integer in [-2**63, 2**63 - 1], found an integer of 401 digits "
     "(the range of a TOML integer, 64-bit)"),
    ("A = [[-1.0]]", "A = [[true]]", "agents[2].A[0][0]: expected a number, found true"),
]


@pytest.mark.parametrize("old, new, expected", BOUNDS, ids=[r[2].split(":")[0] for r in BOUNDS])
def test_absurd_values_are_refused_naming_the_key(tmp_path: Path, old: str, new: str, expected: str) -> None:
    assert old in GOOD
    text = GOOD.replace(old, new, 1)
    if new.startswith("id = "):  # the graph names the agent by its (refused) id
        text = text.replace("[2, 3]", f"[2, {new.split()[2]}]")
    err = load_error(write(tmp_path, text))
    assert err.problems == (expected,), str(err)


def test_a_huge_id_named_by_the_graph_gives_no_follow_on_problem(tmp_path: Path) -> None:
    text = GOOD.replace("id = 3\n", f"id = {BIG_ID}\n").replace("[2, 3]", f"[2, {BIG_ID}]")
    err = load_error(write(tmp_path, text))
    assert err.problems == (f"agents[2].id: expected an integer in [1, 2147483647], found {BIG_ID} ({WHY_ID})",)


def test_the_largest_values_within_the_bounds_are_accepted(tmp_path: Path) -> None:
    text = GOOD.replace("id = 3\n", f"id = {2**31 - 1}\n").replace("[2, 3]", f"[2, {2**31 - 1}]")
    text = text.replace("x0 = [0.25]", "x0 = [1e100]").replace("seed = 2", "seed = 2\nweights = [1.0, 1.0, 1e100]")
    spec = load_scenario(write(tmp_path, text))
    assert spec.ids == (1, 2, 2**31 - 1)
    assert spec.agent(2**31 - 1).x0[0] == 1e100 and spec.weight(2**31 - 1) == 1e100


# --------------------------------------------------------------------------- RK4 on the consensus dynamics


def _rk4_amplification(x: np.ndarray) -> np.ndarray:
    """|R(x)| of the classical RK4 on y' = lambda y, x = h lambda."""
    return np.abs(1 + x + x**2 / 2 + x**3 / 6 + x**4 / 24)


def _path_of_two(a: float) -> str:
    """Agents 1 and 2 of GOOD on one undirected edge of weight a (agent 3 left out)."""
    text = GOOD.split("[[agents]]\nid = 3")[0] + "[topology]\nschedule = \"fixed\"\n\n[topology.graphs.G]\n"
    return text + f"undirected = [[1, 2, {a}]]\n"


@pytest.mark.parametrize("h_a, stable", [(1.38, True), (1.41, False)])
def test_the_rk4_bound_is_where_rk4_on_z_stops_being_stable(tmp_path: Path, h_a: float, stable: bool) -> None:
    """Two agents, one edge of weight a: W^-1 L has eigenvalues 0 and 2 a, and h * max in-weight = h a."""
    a = h_a / 0.01
    L = np.array([[a, -a], [-a, a]])
    growth = _rk4_amplification(-0.01 * np.linalg.eigvalsh(L)).max()
    assert (growth <= 1.0) == stable        # independent: RK4 on z' = -L z really (in)stable there
    path = write(tmp_path, _path_of_two(a))
    if stable:
        assert load_scenario(path).n_steps == 100
        return
    err = load_error(path)
    assert err.problems == (
        "topology.graphs.G: h = 0.01 is too large for this graph's consensus dynamics z' = -W^-1 L z: "
        f"h * max_i (in-weight_i / w_i) = 1.41 (agent 1: in-weight {a:g}, w = 1) is above 1.39, the bound "
        "under which RK4 is stable on every graph (the Gershgorin disc of -h W^-1 L then lies in the RK4 "
        f"stability region); use h <= {1.39 / a:.4g}, smaller edge weights or larger weights",)


def test_small_weights_speed_the_consensus_dynamics_up(tmp_path: Path) -> None:
    """rem:weighted: v_i = (1 / w_i) sum_j a_ij (z_j - z_i); w_2 = 1e-3 makes agent 2 a thousand times faster."""
    err = load_error(write(tmp_path, GOOD.replace("seed = 2", "seed = 2\nweights = [1.0, 1e-3, 1.0]")))
    assert err.problems == (
        "topology.graphs.G: h = 0.01 is too large for this graph's consensus dynamics z' = -W^-1 L z: "
        "h * max_i (in-weight_i / w_i) = 20 (agent 2: in-weight 2, w = 0.001) is above 1.39, the bound under "
        "which RK4 is stable on every graph (the Gershgorin disc of -h W^-1 L then lies in the RK4 stability "
        "region); use h <= 0.000695, smaller edge weights or larger weights",)


# --- timing = "async" (docs/async.md) -------------------------------------------------------------

ASYNC = GOOD.replace('controller = "state"', 'controller = "state"\ntiming = "async"').replace(
    "x0 = [1.0]", "x0 = [1.0]\nh = 0.005").replace("x0 = [0.25]", "x0 = [0.25]\nh = 0.02")


def test_async_timing_with_own_steps_loads(tmp_path: Path) -> None:
    spec = load_scenario(write(tmp_path, ASYNC))
    assert spec.is_async and spec.timing == "async"
    assert [spec.h_of(i) for i in spec.ids] == [0.005, 0.01, 0.02]
    assert [spec.n_steps_of(i) for i in spec.ids] == [200, 100, 50]
    assert spec.most_steps == 200
    lockstep = load_scenario(write(tmp_path, GOOD, "g.toml"))
    assert lockstep.timing == "lockstep" and not lockstep.is_async and lockstep.most_steps == lockstep.n_steps


def test_timing_can_be_overridden_and_changes_the_digest(tmp_path: Path) -> None:
    path = write(tmp_path, GOOD)
    spec = load_scenario(path, timing="async")
    assert spec.is_async and spec.digest != load_scenario(path).digest


def test_an_own_step_needs_async_timing(tmp_path: Path) -> None:
    err = load_error(write(tmp_path, ASYNC.replace('timing = "async"\n', "")))
    assert err.problems == (
        "agents (agent 1).h: an agent's own step needs timing = \"async\" (in the lockstep every agent takes the "
        "scenario's h)",
        "agents (agent 3).h: an agent's own step needs timing = \"async\" (in the lockstep every agent takes the "
        "scenario's h)")


def test_an_unknown_timing_is_named(tmp_path: Path) -> None:
    err = load_error(write(tmp_path, GOOD.replace("seed = 2", 'seed = 2\ntiming = "asynchronous"')))
    assert err.problems == ("timing: expected one of ['lockstep', 'async'], found 'asynchronous'",)


def test_async_refuses_a_directed_graph_and_lists_every_problem_at_once(tmp_path: Path) -> None:
    text = ASYNC.replace("undirected = [[1, 2], [2, 3]]", "edges = [[1, 2], [2, 3], [3, 1]]")  # balanced, one way
    err = load_error(write(tmp_path, text.replace("h = 0.02", "h = 0.03")))
    assert err.problems == (
        "timing: \"async\" needs an undirected graph (a_ij = a_ji): graph G has one-way or unequal edges "
        "[(1, 2), (2, 3), (3, 1)]; each flow P_ij is integrated by i alone and must be matched by the -P_ij that "
        "j's bookkeeping adds, which needs a_ij = a_ji on every edge (docs/async.md)",
        "agents (agent 3).h: must divide t_final = 1; t_final / h = 33.333333333333336")


def test_async_refuses_an_unbalanced_digraph_even_when_allowed(tmp_path: Path) -> None:
    text = ASYNC.replace("undirected = [[1, 2], [2, 3]]", "edges = [[1, 2], [2, 3], [3, 1], [1, 3]]")
    err = load_error(write(tmp_path, text.replace("seed = 2", "seed = 2\nallow_unbalanced = true")))
    assert any(p.startswith('allow_unbalanced: timing = "async" cannot keep the predicted limit') for p in err.problems)


def test_async_takes_scheduled_joins_and_leaves_on_each_agents_own_step(tmp_path: Path) -> None:
    members = ASYNC.replace('timing = "async"', 'timing = "async"\non_departure = "continue"')
    text = members.replace("h = 0.005", "h = 0.005\nleave_at = 0.6").replace("h = 0.02", "h = 0.02\njoin_at = 0.2")
    spec = load_scenario(write(tmp_path, text))
    # each agent's window on its own clock: (first step published, last step published)
    assert [spec.async_window(i) for i in spec.ids] == [(0, 120), (0, 100), (10, 50)]
    # a time between an agent's own steps, and a schedule without "continue", are named with the step it needs
    err = load_error(write(tmp_path, members.replace("h = 0.02", "h = 0.02\njoin_at = 0.25"), "b.toml"))
    assert err.problems == ("agents (agent 3).join_at: must be a whole number of steps h = 0.02; join_at / h = 12.5",)
    err = load_error(write(tmp_path, ASYNC.replace("h = 0.02", "h = 0.02\njoin_at = 0.2"), "c.toml"))
    assert err.problems == ('agents (agent 3).join_at: needs on_departure = "continue" (with "stop" a departure '
                            "stops the run)",)


def test_async_refuses_a_switching_schedule(tmp_path: Path) -> None:
    text = ASYNC.replace('schedule = "fixed"', 'schedule = "periodic"\ndwell = 0.5').replace(
        "[topology.graphs.G]\nundirected = [[1, 2], [2, 3]]",
        "[topology.graphs.G]\nundirected = [[1, 2], [2, 3]]\n\n[topology.graphs.H]\nundirected = [[1, 3], [2, 3]]")
    err = load_error(write(tmp_path, text))
    assert err.problems == ('topology: timing = "async" needs one fixed graph: each agent would switch graphs at '
                            "its own clock, and the convergence argument of docs/async.md is for a fixed graph",)


def test_an_own_step_too_large_for_rk4_is_named_with_the_bound(tmp_path: Path) -> None:
    # agent 3 hears agent 2 with weight 3 (w = 1): h * rate = 0.5 * 3 is above the bound, 0.25 * 3 is not
    text = ASYNC.replace("undirected = [[1, 2], [2, 3]]", "undirected = [[1, 2], [2, 3, 3.0]]")
    assert load_scenario(write(tmp_path, text.replace("h = 0.02", "h = 0.25"))).h_of(3) == 0.25
    err = load_error(write(tmp_path, text.replace("h = 0.02", "h = 0.5"), "big.toml"))
    assert err.problems == ("agents (agent 3).h: h = 0.5 is too large for its consensus dynamics: h * in-weight / w "
                            "= 1.5 is above 1.39 (see the scenario's h); use h <= 0.4633",)
