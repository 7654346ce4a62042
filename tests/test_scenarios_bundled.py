"""Every bundled scenario designs, simulates and converges; paper-as-printed is refused.

Each scenarios/*.toml (except paper-as-printed.toml) goes through what
``consensus design FILE`` and ``consensus simulate FILE`` do -- the command
functions themselves are called -- and through the in-process reference
(agent_runtime.core.network.simulate): at t_final every output y_i is within
TOL of spec.target() (Ave(y(0)), or the weighted average of rem:weighted),
and sum_i q_i z_i is kept (q = w on balanced graphs, W p on unbalanced.toml).

The tolerance: the measured largest |y_i(T) - target| is 1.0e-6 (paper,
ctr:state), 1.8e-7 (output-feedback), 3.5e-9 (weighted), 1.4e-9 (mimo),
1.8e-6 (random16), 1.2e-9 (static); the discretization error of RK4 with
h = 0.01 is below 1e-7 (tests/test_network.py).  TOL = 1e-4 times the spread
of y(0) (at least 1e-4) is well above both and still a small fraction of the
distance the outputs travel, so "converged" means converged, with room for the
slowest mode of a future edit of a file.
"""
from __future__ import annotations

import argparse
from pathlib import Path

import numpy as np
import pytest

from agent_runtime import cli
from agent_runtime.core.agent_designs import design_network
from agent_runtime.core.errors import ScenarioError
from agent_runtime.core.network import simulate
from agent_runtime.core.scenario import load_scenario

SCENARIOS = Path(__file__).resolve().parents[1] / "scenarios"
AS_PRINTED = SCENARIOS / "paper-as-printed.toml"
BUNDLED = sorted(p for p in SCENARIOS.glob("*.toml") if p != AS_PRINTED)
REL_TOL = 1e-4


def test_the_expected_scenarios_are_bundled() -> None:
    names = {p.stem for p in BUNDLED}
    assert {"paper", "mimo", "weighted", "random16", "static", "output-feedback"} <= names


def _args(path: Path) -> argparse.Namespace:
    return argparse.Namespace(scenario=str(path), controller=None, t_final=None, csv=None)


# membership.toml has a scheduled join and leave: each component's own average is checked in
# tests/test_membership.py (test_survivors_reach_the_average_of_their_own_entry_values_per_component);
# async.toml and async-membership.toml (timing = "async") have no lockstep reference: the two async tests below
FIXED_MEMBERS = [p for p in BUNDLED if p.name not in ("membership.toml", "async.toml", "async-membership.toml")]


@pytest.mark.parametrize("path", FIXED_MEMBERS, ids=[p.stem for p in FIXED_MEMBERS])
def test_bundled_scenario_converges(path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    spec = load_scenario(path)
    assert cli.design.cmd_design(_args(path)) == 0
    report = capsys.readouterr().out
    assert f"scenario {spec.name}" in report and report.count(": ") > len(spec.agents)

    dyn = {i: d for i, (d, _) in design_network(spec).items()}
    res = simulate(spec, dyn)
    target = spec.target()
    y0 = spec.initial_outputs()
    tol = REL_TOL * max(1.0, float(np.ptp(y0)))
    err = np.abs(res.y[-1] - target).max()
    assert err < tol, f"{path.name}: largest |y_i(T) - target| = {err:.3g} (tolerance {tol:.3g})"
    assert np.abs(res.z[-1] - target).max() < tol
    assert np.abs(res.y[0] - y0).max() == 0.0          # y_i(0) = C_i x0_i, z_i(0) = y_i(0)
    assert np.ptp(y0) > 10 * tol                        # there was something to agree on
    # the invariant: sum w_i z_i on balanced graphs; sum w_i p_i z_i on the allowed unbalanced one
    w = spec.consensus_weights()
    wz = (w[None, :, None] * res.z).sum(axis=1)
    assert np.abs(wz - wz[0]).max() < 1e-12 * max(1.0, float(np.abs(w[:, None] * y0).sum()))


def test_simulate_command_on_a_bundled_scenario(capsys: pytest.CaptureFixture[str]) -> None:
    assert cli.simulate.cmd_simulate(_args(SCENARIOS / "mimo.toml")) == 0
    out = capsys.readouterr().out
    assert "in-process reference: mimo, 4 agents" in out
    largest = float(out.split("largest |e_i(T)| = ")[1].split(";")[0])
    assert largest < 1e-4


def test_mimo_scenario_is_square_mimo() -> None:
    spec = load_scenario(SCENARIOS / "mimo.toml")
    assert {a.plant.m for a in spec.agents} == {2}
    assert len({a.plant.n for a in spec.agents}) > 1


def test_weighted_scenario_target_is_the_weighted_average() -> None:
    spec = load_scenario(SCENARIOS / "weighted.toml")
    w = np.array(spec.weights)
    y0 = spec.initial_outputs()[:, 0]
    assert spec.target()[0] == pytest.approx(float(w @ y0 / w.sum())) == pytest.approx(0.98)


def test_random16_scenario_mixes_orders() -> None:
    spec = load_scenario(SCENARIOS / "random16.toml")
    assert len(spec.agents) == 16
    assert sorted({a.plant.n for a in spec.agents}) == [1, 2, 3]
    assert {a.plant.m for a in spec.agents} == {1}
    assert len(spec.schedule.modes) == 1


def test_static_and_output_feedback_scenarios_use_their_controllers() -> None:
    assert {a.controller for a in load_scenario(SCENARIOS / "static.toml").agents} == {"static"}
    spec = load_scenario(SCENARIOS / "output-feedback.toml")
    assert {a.controller for a in spec.agents} == {"output"}
    assert [a.options.l.method for a in spec.agents] == ["lqr", "place", "place", "lqr"]


def test_paper_as_printed_is_refused(capsys: pytest.CaptureFixture[str]) -> None:
    with pytest.raises(ScenarioError, match=r"agent 3: the plant has a transmission zero at s = 0"):
        load_scenario(AS_PRINTED)
    with pytest.raises(ScenarioError):
        cli.design.cmd_design(_args(AS_PRINTED))


def test_unbalanced_scenario_reaches_the_predicted_limit_not_the_average() -> None:
    """cor:state: the allowed unbalanced digraph agrees on sum p_i y_i(0) / sum p_i, p from L^T p = 0."""
    import scipy.linalg

    spec = load_scenario(SCENARIOS / "unbalanced.toml")
    g = spec.schedule.modes[0]
    n = len(spec.ids)
    L = np.zeros((n, n))
    for e in g.edges:  # built here from the edge list, not from topology's laplacian()
        i, j = spec.ids.index(e.dst), spec.ids.index(e.src)
        L[i, j] -= e.weight
        L[i, i] += e.weight
    p = scipy.linalg.null_space(L.T)[:, 0]
    p = p / p.sum()
    y0 = spec.initial_outputs()[:, 0]
    limit = float(p @ y0)
    assert spec.target()[0] == pytest.approx(limit, abs=1e-12)
    assert abs(limit - y0.mean()) > 0.1
    dyn = {i: d for i, (d, _) in design_network(spec).items()}
    res = simulate(spec, dyn)
    assert np.abs(res.y[-1, :, 0] - limit).max() < 1e-4


def test_a_bare_name_means_the_bundled_scenario_unless_a_file_has_that_name(tmp_path, monkeypatch) -> None:
    from agent_runtime.core.bundled import bundled_dir, bundled_scenarios, resolve_scenario

    assert bundled_dir().resolve() == SCENARIOS.resolve()  # the checkout's scenarios/ are the package's
    assert sorted(bundled_scenarios()) == sorted(p.stem for p in SCENARIOS.glob("*.toml"))
    monkeypatch.chdir(tmp_path)
    assert Path(resolve_scenario("paper")).resolve() == (SCENARIOS / "paper.toml").resolve()
    assert Path(resolve_scenario("paper.toml")).resolve() == (SCENARIOS / "paper.toml").resolve()
    (tmp_path / "paper").write_text("not a bundled one")
    assert resolve_scenario("paper") == "paper"  # a real path always wins
    assert resolve_scenario("sub/paper") == "sub/paper" and resolve_scenario("nope") == "nope"
    with pytest.raises(ScenarioError, match="no bundled scenario has that name either"):
        load_scenario("nope")


def test_the_async_scenario_converges_with_faults_and_keeps_the_sum_exactly(capsys: pytest.CaptureFixture[str]) -> None:
    """scenarios/async.toml in the asynchronous simulation (core/async_network.py), under loss and delay."""
    from agent_runtime.core.async_faults import FaultSpec
    from agent_runtime.core.async_network import simulate_async

    path = SCENARIOS / "async.toml"
    spec = load_scenario(path)
    assert spec.is_async and len(spec.ids) == 16 and len(set(spec.weights)) > 1
    assert {spec.h_of(i) for i in spec.ids} == {0.005, 0.01, 0.02}
    assert cli.design.cmd_design(_args(path)) == 0
    capsys.readouterr()
    dyn = {i: d for i, (d, _) in design_network(spec).items()}
    res = simulate_async(spec, dyn, FaultSpec(loss=0.2, delay_ms=(0.0, 20.0), clock_drift=0.01, fault_seed=3))
    w = np.array(spec.weights)
    y0 = spec.initial_outputs()
    target = (w[:, None] * y0).sum(axis=0) / w.sum()
    assert np.abs(res.y_final - target).max() < 1e-6
    assert res.flush_complete and res.drift <= 1e-12
    assert np.ptp(y0) > 1.0


def test_the_async_membership_scenario_ends_at_the_finishers_own_average_under_faults() -> None:
    """scenarios/async-membership.toml: agent 6 joins at its t = 2, agent 3 leaves at its t = 8 (own clocks)."""
    from agent_runtime.core.async_faults import FaultSpec
    from agent_runtime.core.async_network import simulate_async

    spec = load_scenario(SCENARIOS / "async-membership.toml")
    dyn = {i: d for i, (d, _) in design_network(spec).items()}
    res = simulate_async(spec, dyn, FaultSpec(loss=0.2, delay_ms=(0.0, 20.0), clock_drift=0.01, fault_seed=3))
    finishers = [1, 2, 4, 5, 6]  # the ring without agent 3: a path, still connected
    y0 = {a.id: float((np.asarray(a.plant.C) @ np.asarray(a.x0))[0]) for a in spec.agents}
    value = sum(y0[i] for i in finishers) / len(finishers)  # every weight 1; agent 6 enters with C_6 x_6(0)
    assert abs(value - sum(y0.values()) / len(y0)) > 1e-2  # the leave changed the average
    for n, i in enumerate(spec.ids):
        if i != 3:
            assert abs(res.y_final[n, 0] - value) < 1e-6, (i, res.y_final[n])
    assert res.runs[3].departed is not None and res.runs[6].first == 200
    assert res.flush_complete and res.drift <= 1e-12
