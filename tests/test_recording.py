"""Recording -> .rrd -> readback round trips, the figure, and the real Rerun viewer.

Synthetic but realistic data: four agents whose outputs converge as
y_i(t) = avg + (y_i(0) - avg) e^{-t} cos t, abstraction states z_i that run the
consensus protocol ctr:abs for real (Euler steps of z' = -L z), and a switch
from the path G1 to the directed cycle G2 at t = 5 (the paper's fig:graph).
"""
from __future__ import annotations

import argparse
import csv
import math
import os
import shutil
import signal
import struct
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from agent_runtime.core.errors import ConsensusError, GraphError, ShapeError
from tests.procs import free_port, wait_for
from tests.shots import agent_pixels, drawn
from viewer import readback
from viewer.recording import (GRAPH, GRAPH_CAPTION_NODE, LOG10_ERROR, LOG10_FLOOR, SWITCH_ON_ERROR,
                              SWITCH_ON_LOG10_ERROR, SWITCH_ON_OUTPUTS, AgentInfo, Recording, ViewerSinks,
                              add_viewer_arguments, agent_color, sinks_from_args)
from viewer.screenshot import NO_ADAPTER, HeadlessViewer, graphics_failure_in_log

G1 = [(1, 2, 1.0), (2, 1, 1.0), (2, 3, 1.0), (3, 2, 1.0), (3, 4, 1.0), (4, 3, 1.0)]
G2 = [(1, 4, 1.0), (4, 3, 1.0), (3, 2, 1.0), (2, 1, 1.0)]
T_SWITCH = 5.0
DT = 0.01
T_END = 10.0
BATCH = 50  # the monitor's batch size
Y0 = np.array([2.0, -1.0, 0.5, 3.0])
AVG = float(Y0.mean())


def _laplacian(edges: list[tuple[int, int, float]], n: int) -> np.ndarray:
    L = np.zeros((n, n))
    for j, i, w in edges:  # agent i hears agent j
        L[i - 1, j - 1] -= w
        L[i - 1, i - 1] += w
    return L


def synthetic(controller: str = "state") -> dict[str, np.ndarray]:
    t = np.round(np.arange(0.0, T_END + DT / 2, DT), 10)
    y = AVG + (Y0[None, :] - AVG) * (np.exp(-t) * np.cos(t))[:, None]
    z = np.zeros_like(y)
    z[0] = Y0  # z_i(0) = y_i(0)
    for k in range(1, len(t)):
        L = _laplacian(G1 if t[k - 1] < T_SWITCH else G2, 4)
        z[k] = z[k - 1] - DT * (L @ z[k - 1])
    u = -(y - AVG) * 1.5 + (y - z)
    V = 3.0 * (y - z) ** 2 if controller == "state" else None
    g = 0.2 * np.exp(-t)[:, None] * np.ones((1, 4)) if controller == "state" else None
    return {"t": t, "y": y, "z": z, "u": u, "V": V, "g": g}


def write_run(path: Path, controller: str = "state", *, strict: bool = True) -> dict[str, np.ndarray]:
    """Drive a Recording like the monitor does and return the data that went in."""
    d = synthetic(controller)
    agents = [
        AgentInfo(i, f"agent {i}", 1, controller, f"agent {i}: A = ..., k = [-1, -2]\nX = ..., U = ...")
        for i in range(1, 5)
    ]
    rec = Recording(
        run_id=f"test-{controller}",
        scenario_name="synthetic four agents",
        agents=agents,
        average=np.array([AVG]),
        average_label="Ave(y(0))",
        sinks=ViewerSinks(save=str(path), spawn=False, connect=None, serve=False),
        strict=strict,
    )
    rec.log_event(0.0, "info", f"start: 4 agents, ctr:{controller}")
    rec.log_graph(0.0, [1, 2, 3, 4], G1, "G1")
    t = d["t"]
    switched = False
    for s in range(0, len(t), BATCH):
        sl = slice(s, s + BATCH)
        if not switched and t[sl][-1] >= T_SWITCH:
            rec.log_graph(T_SWITCH, [1, 2, 3, 4], G2, "G2")
            rec.log_switch(T_SWITCH, "G2")
            rec.log_event(T_SWITCH, "info", "switch: G1 -> G2")
            switched = True
        for i in range(4):
            rec.log_steps(
                i + 1,
                t[sl],
                d["y"][sl, i : i + 1],
                d["z"][sl, i : i + 1],
                d["u"][sl, i : i + 1],
                None if d["V"] is None else d["V"][sl, i],
                None if d["g"] is None else d["g"][sl, i],
            )
        rec.log_network(t[sl], np.abs(d["y"][sl] - AVG).max(axis=1), d["z"][sl].sum(axis=1) - Y0.sum())
    rec.log_event(float(t[-1]), "warning", "fault: agent 3 answered 2 ms late")
    rec.log_event(float(t[-1]), "info", "end")
    rec.close()
    return d


@pytest.fixture(scope="module")
def run_state(tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, dict[str, np.ndarray]]:
    path = tmp_path_factory.mktemp("rrd") / "state.rrd"
    return path, write_run(path, "state")


@pytest.fixture(scope="module")
def run_output(tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, dict[str, np.ndarray]]:
    path = tmp_path_factory.mktemp("rrd") / "output.rrd"
    return path, write_run(path, "output")


# --------------------------------------------------------------------------- contents


def test_every_entity_and_every_step_is_present(run_state: tuple[Path, dict]) -> None:
    path, d = run_state
    k = len(d["t"])
    counts = readback.entity_row_counts(path)
    per_agent = ["outputs", "abstraction", "error", "log10_abs_error", "tracking_error", "input"]
    for i in range(1, 5):
        for q in per_agent:
            assert counts[f"/{q}/agent_{i}"] == k, (q, i)
        assert counts[f"/simulation_function/agent_{i}/V"] == k
        assert counts[f"/simulation_function/agent_{i}/gamma"] == k
        assert counts[f"/log10_simulation_function/agent_{i}/V"] == k
        assert counts[f"/log10_simulation_function/agent_{i}/gamma"] == k
    for q in ("max_abs_error", "log10_max_abs_error", "sum_drift", "log10_abs_sum_drift"):
        assert counts[f"/network/{q}"] == k
    assert counts["/graph"] == 2 and counts["/events"] == 4
    assert not any(p.startswith("/graph/") for p in counts), "one graph entity: the view frames each one"
    static = readback.entity_row_counts(path, include_static=True)
    for i in range(1, 5):
        assert f"/reports/agent_{i}" in static
    assert "/run" in static

    tr = readback.read_trajectories(path)
    assert list(tr) == list(readback.TRAJECTORY_COLUMNS)
    assert len(tr["t"]) == 4 * k
    for i in range(1, 5):
        sel = tr["agent"] == i
        assert sel.sum() == k
        np.testing.assert_allclose(tr["t"][sel], d["t"], atol=1e-9)  # times survive to the ns
        assert np.all(np.diff(tr["t"][sel]) > 0)


def test_values_and_error_computed_right(run_state: tuple[Path, dict]) -> None:
    path, d = run_state
    tr = readback.read_trajectories(path)
    for i in range(1, 5):
        sel = tr["agent"] == i
        y, z = d["y"][:, i - 1], d["z"][:, i - 1]
        np.testing.assert_array_equal(tr["y"][sel], y)
        np.testing.assert_array_equal(tr["z"][sel], z)
        np.testing.assert_array_equal(tr["u"][sel], d["u"][:, i - 1])
        np.testing.assert_allclose(tr["e"][sel], y - AVG, rtol=0, atol=1e-15)
        np.testing.assert_allclose(tr["track_error"][sel], np.abs(y - z), rtol=0, atol=1e-15)
        np.testing.assert_array_equal(tr["V"][sel], d["V"][:, i - 1])
        np.testing.assert_array_equal(tr["gamma_v"][sel], d["g"][:, i - 1])
    net = readback.read_network(path)
    np.testing.assert_allclose(net["t"], d["t"], atol=1e-9)
    np.testing.assert_allclose(net["max_abs_error"], np.abs(d["y"] - AVG).max(axis=1), rtol=0, atol=1e-15)
    # the consensus protocol keeps sum z_i: the drift is round-off only
    assert np.nanmax(np.abs(net["sum_drift"])) < 1e-12
    # the run converges: the final error is tiny compared to the start
    assert net["max_abs_error"][-1] < 1e-3 * net["max_abs_error"][0]


def test_output_feedback_run_has_no_simulation_function(run_output: tuple[Path, dict]) -> None:
    path, d = run_output
    tr = readback.read_trajectories(path)
    assert np.all(np.isnan(tr["V"])) and np.all(np.isnan(tr["gamma_v"]))
    assert not any(p.startswith("/simulation_function") for p in readback.entity_row_counts(path))
    assert [a["controller"] for a in readback.read_agents(path)] == ["output"] * 4


def test_graph_log_switches_at_the_right_time(run_state: tuple[Path, dict]) -> None:
    path, _ = run_state
    log = readback.read_graph_log(path)
    assert [(t, label) for t, label, _ in log] == [(0.0, "G1"), (T_SWITCH, "G2")]
    assert sorted(log[0][2]) == sorted(G1)
    assert sorted(log[1][2]) == sorted(G2)


def test_graph_is_one_entity_with_the_active_graph_as_caption(run_state: tuple[Path, dict]) -> None:
    path, _ = run_state
    rows = [b for _, b in readback._load(path)[GRAPH].temporal]
    ids = [r for b in rows for r in b.column("GraphNodes:node_ids").to_pylist()]
    labels = [r for b in rows for r in b.column("GraphNodes:labels").to_pylist()]
    assert [x[-1] for x in ids] == [GRAPH_CAPTION_NODE] * 2
    assert [x[:-1] for x in ids] == [["1", "2", "3", "4"]] * 2
    assert [x[-1] for x in labels] == ["G1 · active from t = 0 s", f"G2 · active from t = {T_SWITCH:g} s"]


def _marks(path: Path, entity: str) -> dict[float, list[np.ndarray]]:
    """The segments of a switch-mark entity: time -> [values of each (low, high) pair, in order]."""
    t, v = readback._scalars(readback._load(path)[entity])
    out: dict[float, list[np.ndarray]] = {}
    seg: list[float] = []
    for tn, x in zip(t, v[:, 0]):
        if np.isnan(x):  # NaN closes a segment
            out.setdefault(tn / 1e9, []).append(np.array(seg))
            seg = []
        else:
            seg.append(x)
    assert not seg, "every mark ends with NaN"
    return out


def test_switch_marks_span_the_outputs_and_error_plots(run_state: tuple[Path, dict]) -> None:
    path, d = run_state
    assert readback.read_switches(path) == [(T_SWITCH, "G2")]
    e = d["y"] - AVG
    log_e = np.maximum(np.log10(np.abs(e)), LOG10_FLOOR)
    log_net = np.maximum(np.log10(np.abs(e).max(axis=1)), LOG10_FLOOR)
    shown = {  # every value each plot draws, from the data that went in
        SWITCH_ON_OUTPUTS: np.concatenate([d["y"].ravel(), [AVG]]),
        SWITCH_ON_ERROR: np.concatenate([e.ravel(), np.abs(e).max(axis=1)]),
        SWITCH_ON_LOG10_ERROR: np.concatenate([log_e.ravel(), log_net]),
    }
    for entity, values in shown.items():
        marks = _marks(path, entity)
        assert list(marks) == [T_SWITCH], (entity, marks)
        live, final = marks[T_SWITCH]  # drawn when the switch happened, redrawn at close
        assert len(live) == len(final) == 2
        np.testing.assert_allclose(final, [values.min(), values.max()], rtol=0, atol=1e-12, err_msg=entity)
        assert final[0] <= live[0] <= live[1] <= final[1], (entity, live, final)
    # the error keeps falling after the switch: the live mark could not know how far
    assert _marks(path, SWITCH_ON_LOG10_ERROR)[T_SWITCH][0][0] > log_e.min() + 0.5


def test_log_switch_misuse(tmp_path: Path) -> None:
    rec = _small_recording(tmp_path / "sw.rrd")
    with pytest.raises(ShapeError, match="not finite"):
        rec.log_switch(math.nan, "G2")
    rec.log_switch(1.0, "G2")  # before any data: only the name and, at close, nothing to span
    rec.close()
    with pytest.raises(ConsensusError):
        rec.log_switch(2.0, "G1")
    assert readback.read_switches(tmp_path / "sw.rrd") == [(1.0, "G2")]
    assert not any(p.startswith("/switches/") for p in readback.entity_row_counts(tmp_path / "sw.rrd"))


def test_simulation_function_on_a_log_scale_and_the_drift_in_the_run_report(run_state: tuple[Path, dict]) -> None:
    path, d = run_state
    data = readback._load(path)
    for i in range(1, 5):
        for name, series in (("V", d["V"][:, i - 1]), ("gamma", d["g"][:, i - 1])):
            _, v = readback._scalars(data[f"/log10_simulation_function/agent_{i}/{name}"])
            with np.errstate(divide="ignore"):
                expected = np.maximum(np.log10(np.abs(series)), LOG10_FLOOR)
            np.testing.assert_allclose(v[:, 0], expected, rtol=0, atol=1e-12)
    drift = np.abs(d["z"].sum(axis=1) - Y0.sum()).max()
    report = readback._static_value(data["/run"], "TextDocument:text")
    assert f"drift of the invariant Σ w_i z_i: at most {drift:.2e}" in report


@pytest.mark.parametrize("m", [1, 2])
def test_the_target_lines_share_one_legend_entry(tmp_path: Path, m: int) -> None:
    """Open membership: one target line per agent, all of one name (the viewer merges equal names into one
    legend entry), so six agents give one "target" entry, not six covering the curves; channels stay apart."""
    from viewer.recording import TARGET, TARGET_NAME, channel_names

    path = tmp_path / "targets.rrd"
    agents = [AgentInfo(i, f"agent {i}", m, "state", "r") for i in range(1, 7)]
    rec = Recording(run_id="targets", scenario_name="six", agents=agents, average=np.zeros(m),
                    average_label="Ave(y(0))", sinks=ViewerSinks(save=str(path), spawn=False, connect=None,
                                                                 serve=False), strict=True)
    t = np.arange(3) * 0.01
    for a in agents:
        y = np.full((3, m), float(a.id))
        rec.log_steps(a.id, t, y, y, y, None, None, target=np.full((3, m), 0.5 * (a.id > 3)))
    rec.close()
    data = readback._load(path)
    names = [readback._static_value(data[f"{TARGET}/agent_{i}"], "SeriesLines:names") for i in range(1, 7)]
    expected = channel_names(TARGET_NAME, "y", m)
    assert all((n if isinstance(n, list) else [n]) == expected for n in names), names
    assert len({tuple(n if isinstance(n, list) else [n]) for n in names}) == 1
    for i in range(1, 7):  # the values stay each agent's own
        _, v = readback._scalars(data[f"{TARGET}/agent_{i}"])
        np.testing.assert_array_equal(v, np.full((3, m), 0.5 * (i > 3)))


def test_events_present(run_state: tuple[Path, dict]) -> None:
    path, _ = run_state
    events = readback.read_events(path)
    assert [lvl for _, lvl, _ in events] == ["INFO", "INFO", "WARN", "INFO"]
    assert events[0][2].startswith("start") and events[-1][2] == "end"
    assert events[1][0] == T_SWITCH and "G2" in events[1][2]


def test_blueprint_and_static_facts(run_state: tuple[Path, dict]) -> None:
    path, _ = run_state
    assert readback.has_blueprint(path)
    info = readback.read_run_info(path)
    assert info["run_id"] == "test-state" and info["n_agents"] == 4
    np.testing.assert_array_equal(info["average"], [AVG])
    agents = readback.read_agents(path)
    assert [a["id"] for a in agents] == [1, 2, 3, 4]
    assert [a["name"] for a in agents] == [f"agent {i}" for i in range(1, 5)]
    assert all(a["m"] == 1 and a["controller"] == "state" for a in agents)
    assert agents[2]["report"].startswith("agent 3: A = ...")
    # one fixed colour per agent, the same one the graph nodes use
    assert [a["colors"][0] for a in agents] == [agent_color(i) for i in range(1, 5)]
    assert len({a["colors"][0] for a in agents}) == 4


# --------------------------------------------------------------------------- exports


def test_export_csv_round_trip(run_state: tuple[Path, dict], tmp_path: Path) -> None:
    path, _ = run_state
    out = readback.export_csv(path, tmp_path / "run.csv")
    tr = readback.read_trajectories(path)
    with out.open(newline="") as f:
        rows = list(csv.reader(f))
    assert tuple(rows[0]) == readback.TRAJECTORY_COLUMNS
    body = rows[1:]
    assert len(body) == len(tr["t"])
    for j, col in enumerate(readback.TRAJECTORY_COLUMNS):
        if col in ("agent", "channel"):
            np.testing.assert_array_equal([int(r[j]) for r in body], tr[col])
        else:
            np.testing.assert_array_equal([float(r[j]) for r in body], tr[col])  # repr floats: exact


def test_export_parquet_round_trip(run_output: tuple[Path, dict], tmp_path: Path) -> None:
    import pyarrow.parquet as pq

    path, _ = run_output
    out = readback.export_parquet(path, tmp_path / "run.parquet")
    table = pq.read_table(out)
    tr = readback.read_trajectories(path)
    assert tuple(table.column_names) == readback.TRAJECTORY_COLUMNS
    for col in readback.TRAJECTORY_COLUMNS:
        np.testing.assert_array_equal(table.column(col).to_numpy(), tr[col])


def _png_size(path: Path) -> tuple[int, int]:
    head = path.read_bytes()[:24]
    assert head[:8] == b"\x89PNG\r\n\x1a\n", "not a PNG"
    return struct.unpack(">II", head[16:24])


def test_plot_outputs_writes_png(run_state: tuple[Path, dict], run_output: tuple[Path, dict], tmp_path: Path) -> None:
    pytest.importorskip("matplotlib")
    from viewer.plot import controller_title, plot_outputs

    out = plot_outputs([run_state[0], run_output[0]], tmp_path / "fig_simu.png")
    w, h = _png_size(out)
    assert w > h > 300 and out.stat().st_size > 20_000
    assert controller_title(["state"] * 4) == "state feedback (ctr:state)"
    assert controller_title(["output", None]) == "dynamic output feedback (ctr:output)"
    assert controller_title(["state", "static"]).startswith("mixed")
    with pytest.raises(ConsensusError):
        plot_outputs([run_state[0]], tmp_path / "x.png", titles=["a", "b"])


# --------------------------------------------------------------------------- write-side behaviour


def _small_recording(path: Path, m: int = 1, **kw: object) -> Recording:
    agents = [AgentInfo(i, f"agent {i}", m, "static", "r") for i in (1, 2)]
    return Recording(
        run_id="small",
        scenario_name="small",
        agents=agents,
        average=np.zeros(m),
        average_label="weighted average",
        sinks=ViewerSinks(save=str(path), spawn=False, connect=None, serve=False),
        strict=True,
        **kw,  # type: ignore[arg-type]
    )


def test_mimo_channels_are_separate_series(tmp_path: Path) -> None:
    path = tmp_path / "mimo.rrd"
    rec = _small_recording(path, m=2)
    t = np.linspace(0, 1, 7)
    y = np.stack([np.cos(t), np.sin(t)], axis=1)
    for i in (1, 2):
        rec.log_steps(i, t, i * y, y, -y, None, None)
    rec.close()
    tr = readback.read_trajectories(path)
    assert len(tr["t"]) == 2 * 2 * 7
    sel = (tr["agent"] == 2) & (tr["channel"] == 2)
    np.testing.assert_array_equal(tr["y"][sel], 2 * np.sin(t))
    np.testing.assert_array_equal(tr["e"][sel], 2 * np.sin(t))  # average is 0
    agents = readback.read_agents(path)
    assert len(agents[0]["colors"]) == 2 and agents[0]["colors"][0] != agents[0]["colors"][1]


def test_log10_error_is_clamped_not_infinite(tmp_path: Path) -> None:
    path = tmp_path / "zero.rrd"
    rec = _small_recording(path)
    t = np.array([0.0, 0.1, 0.2])
    rec.log_steps(1, t, np.array([0.0, 1e-3, 2.0]), np.zeros(3), np.zeros(3), None, None)
    rec.close()
    data = readback._load(path)  # the raw log10 series
    _, v = readback._scalars(data[f"{LOG10_ERROR}/agent_1"])
    np.testing.assert_allclose(v[:, 0], [LOG10_FLOOR, -3.0, math.log10(2.0)])


def test_misuse_raises_project_errors(tmp_path: Path) -> None:
    rec = _small_recording(tmp_path / "bad.rrd")
    t = np.arange(3.0)
    with pytest.raises(ShapeError):
        rec.log_steps(1, t, np.zeros((3, 2)), np.zeros(3), np.zeros(3), None, None)
    with pytest.raises(ShapeError):
        rec.log_steps(7, t, np.zeros(3), np.zeros(3), np.zeros(3), None, None)
    with pytest.raises(ShapeError):
        rec.log_network(t, np.zeros(2), np.zeros(3))
    with pytest.raises(GraphError):
        rec.log_graph(0.0, [1, 2], [(1, 3, 1.0)], "bad")
    rec.close()
    rec.close()  # idempotent
    with pytest.raises(ConsensusError):
        rec.log_event(0.0, "info", "after close")
    with pytest.raises(ShapeError):
        Recording(  # average of the wrong length
            run_id="x",
            scenario_name="x",
            agents=[AgentInfo(1, "agent 1", 2, "state", "")],
            average=np.zeros(3),
            average_label="a",
            sinks=ViewerSinks(save=str(tmp_path / "y.rrd"), spawn=False, connect=None, serve=False),
        )
    with pytest.raises(ConsensusError):
        Recording(
            run_id="x",
            scenario_name="x",
            agents=[AgentInfo(1, "agent 1", 1, "state", "")],
            average=np.zeros(1),
            average_label="a",
            sinks=ViewerSinks(save=None, spawn=False, connect=None, serve=False),
        )


def test_viewer_arguments() -> None:
    parser = argparse.ArgumentParser()
    add_viewer_arguments(parser)
    s = sinks_from_args(parser.parse_args([]), "r1")
    assert s == ViewerSinks(save=str(Path("runs") / "r1.rrd"), spawn=False, connect=None, serve=False)
    s = sinks_from_args(parser.parse_args(["--viewer", "save", "--viewer", "connect", "--out", "x.rrd"]), "r1")
    assert s.save == "x.rrd" and s.connect == "rerun+http://127.0.0.1:9876/proxy" and not s.spawn
    s = sinks_from_args(parser.parse_args(["--viewer", "serve", "--viewer", "spawn"]), "r1")
    assert s.save == str(Path("runs") / "r1.rrd") and s.serve and s.spawn  # a served run keeps its file
    s = sinks_from_args(parser.parse_args(["--viewer", "serve", "--no-save"]), "r1")
    assert s.save is None and s.serve
    with pytest.raises(ConsensusError):
        sinks_from_args(parser.parse_args(["--viewer", "spawn", "--out", "x.rrd"]), "r1")
    with pytest.raises(SystemExit):
        parser.parse_args(["--viewer", "bogus"])


def test_spawn_without_display_is_refused(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.delenv("DISPLAY", raising=False)
    monkeypatch.delenv("WAYLAND_DISPLAY", raising=False)
    if not sys.platform.startswith("linux"):
        pytest.skip("the display check is Linux-only")
    with pytest.raises(ConsensusError, match="needs a display"):
        Recording(
            run_id="x",
            scenario_name="x",
            agents=[AgentInfo(1, "agent 1", 1, "state", "")],
            average=np.zeros(1),
            average_label="a",
            sinks=ViewerSinks(save=str(tmp_path / "x.rrd"), spawn=True, connect=None, serve=False),
        )


def test_readback_rejects_non_recordings(tmp_path: Path) -> None:
    bogus = tmp_path / "bogus.rrd"
    bogus.write_bytes(b"not an rrd at all")
    with pytest.raises(ConsensusError):
        readback.read_trajectories(bogus)
    with pytest.raises(FileNotFoundError):
        readback.read_events(tmp_path / "missing.rrd")


# --------------------------------------------------------------------------- the real viewer

# Tests marked `viewer` skip with the reason when the session-wide probe (tests/conftest.py,
# viewer.screenshot.probe_viewer) finds that the viewer cannot render here.


@pytest.mark.viewer
def test_real_viewer_screenshot(run_state: tuple[Path, dict], tmp_path: Path) -> None:
    """`rerun --headless FILE --screenshot-to` opens the file, applies the blueprint and exits 0.

    Needs a Vulkan adapter; on Debian a software one comes with mesa-vulkan-drivers.
    """
    exe = shutil.which("rerun")
    assert exe is not None  # the probe found it
    shot = tmp_path / "shot.png"
    cmd = [exe, "--headless", str(run_state[0]), "--screenshot-to", str(shot), "--window-size", "1400x900"]
    # An explicit free port: the default 9876 may be taken (and `--port auto` failed to load files here).
    cmd += ["--port", str(free_port())]
    env = dict(os.environ, RERUN_ANALYTICS="0")
    # The `rerun` entry point starts the viewer binary as a child: on a timeout kill the whole group.
    with subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, env=env,
                          start_new_session=True) as p:
        try:
            out_, err_ = p.communicate(timeout=180)
        except subprocess.TimeoutExpired:
            os.killpg(p.pid, signal.SIGKILL)
            p.communicate()
            raise
    proc = subprocess.CompletedProcess(cmd, p.returncode, out_, err_)
    assert proc.returncode == 0, proc.stderr[-2000:]
    w, h = _png_size(shot)
    assert w >= 1400 and h >= 900
    assert shot.stat().st_size > 50_000


@pytest.mark.viewer
def test_real_viewer_shows_every_view_healthy(run_state: tuple[Path, dict], tmp_path: Path) -> None:
    """Open the file in a headless viewer, wait for the data, check every view and screenshot it.

    `--screenshot-to` fires as soon as the UI settles, before lazily fetched chunks
    arrive; the viewer-control API lets us wait for the data first: the file loaded
    (its state), then the chunks the views ask for drawn (its frames' pixels).
    """
    with HeadlessViewer(window_size=(1400, 900)) as headless:
        viewer = headless.client
        viewer.open(str(run_state[0]))
        wait_for(lambda: not viewer.get_state().loading, "the viewer loading the file", 60, period=0.25)
        shot = tmp_path / "viewer.png"
        wait_for(lambda: viewer.save_screenshot(str(shot)) or drawn(shot),
                 lambda: f"every agent drawn; pixels {agent_pixels(shot) if shot.exists() else None}", 120, period=1.0)
        state = viewer.get_state()
        names = {v.name for v in state.views}
        for expected in (
            "outputs y_i and the average (grey)",
            "abstraction states z_i",
            "tracking error |y_i − z_i|",
            "inputs u_i",
            "run events",
            "run",
        ):
            assert expected in names, sorted(names)
        assert any(v.view_class == "Graph" for v in state.views)
        assert any(n.startswith("log10 |e_i|") for n in names)
        assert "log10 V_i, γ(|v_i|)" in names
        assert not any("Σz" in n for n in names), "the round-off drift has no panel"
        assert {f"agent {i}" for i in range(1, 5)} <= names
        broken = {v.name: v.reports for v in state.views if v.reports}
        assert not broken, broken
        assert shot.stat().st_size > 50_000
        if os.environ.get("VIEWER_SHOT_OUT"):
            shutil.copyfile(shot, os.environ["VIEWER_SHOT_OUT"])


# Without a Vulkan driver the viewer falls back to OpenGL and panics; this variable makes the
# Vulkan loader find no driver, so the failure path is exercised on every Linux machine.
_NO_VULKAN = {"VK_ICD_FILENAMES": "/nonexistent.json"}
_needs_linux_and_rerun = pytest.mark.skipif(
    not sys.platform.startswith("linux") or shutil.which("rerun") is None,
    reason="VK_ICD_FILENAMES steers the Linux Vulkan loader; needs the `rerun` executable",
)


def _no_vulkan_env() -> dict[str, str]:
    root = str(Path(__file__).resolve().parent.parent)
    return dict(os.environ, **_NO_VULKAN, PYTHONPATH=os.pathsep.join([root, os.environ.get("PYTHONPATH", "")]))


@_needs_linux_and_rerun
def test_viewer_tests_skip_with_the_reason_without_a_graphics_adapter(tmp_path: Path) -> None:
    """The session probe (tests/conftest.py) turns the viewer's panic into a skip that says what to install."""
    test_id = f"{Path(__file__).resolve()}::test_real_viewer_screenshot"
    proc = subprocess.run([sys.executable, "-m", "pytest", test_id, "-rs", "-p", "no:cacheprovider", "-q"],
                          capture_output=True, text=True, timeout=240, env=_no_vulkan_env(), cwd=tmp_path)
    out = proc.stdout + proc.stderr
    assert proc.returncode == 0, out  # skipped counts as success
    assert "1 skipped" in out and "SKIPPED" in out, out
    skip_lines = [ln for ln in out.splitlines() if ln.startswith("SKIPPED")]
    assert len(skip_lines) == 1 and NO_ADAPTER in skip_lines[0], out
    assert "panicked" not in out and "stack backtrace" not in out, out  # nothing of the viewer's leaked


@_needs_linux_and_rerun
def test_screenshot_cli_says_what_to_install_in_one_line(run_state: tuple[Path, dict], tmp_path: Path) -> None:
    shot = tmp_path / "shot.png"
    proc = subprocess.run([sys.executable, "-m", "agent_runtime.cli", "screenshot", str(run_state[0]), "-o", str(shot)],
                          capture_output=True, text=True, timeout=240, env=_no_vulkan_env(), cwd=tmp_path)
    assert proc.returncode != 0
    lines = proc.stderr.strip().splitlines()
    assert len(lines) == 1, proc.stderr
    assert lines[0].startswith(f"error: {NO_ADAPTER} (")
    assert "stack backtrace" not in proc.stderr and "transport error" not in proc.stderr
    assert "panicked" not in proc.stderr
    assert not shot.exists()


def test_graphics_failure_is_told_apart_from_other_viewer_crashes() -> None:
    adapter = 'WARN egui_wgpu: Software rasterizer detected. backend: Gl, device_type: Cpu, name: "llvmpipe (X)", x: y'
    gl_panic = f"{adapter}\n\nthread 'main' panicked at 'Failed to get render context'\nre_viewer/src/app/mod.rs:1425\n"
    seen = graphics_failure_in_log(gl_panic)
    assert seen is not None and "llvmpipe (X)" in seen and "backend Gl" in seen
    assert seen.endswith("stopped: Failed to get render context")
    # colour codes around the words do not hide them
    assert graphics_failure_in_log("\x1b[31mNo graphics adapter was found\x1b[0m") is not None
    # a crash for another reason is not blamed on the graphics
    assert graphics_failure_in_log(f"{adapter}\nthread 'main' panicked at 'index out of bounds'\n") is None
    assert graphics_failure_in_log("") is None
