"""Damaged recordings, one-line errors and one CSV schema for simulate and export.

The recordings are real .rrd files written by ``viewer.recording.Recording``
(the synthetic run of ``test_recording.write_run``, no processes), then cut or
overwritten byte-wise.  The oracle for a salvaged table is the table of the
undamaged file: per (agent, channel) the salvaged rows must be its first rows,
value for value.  The frame layout used to aim the corruption (12-byte file
header, then 16-byte message headers ``kind: u64, length: u64``) is parsed
here independently of ``viewer.readback``.
"""
from __future__ import annotations

import os
import struct
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from agent_runtime.core.agent_designs import design_network
from agent_runtime.core.network import simulate
from agent_runtime.core.scenario import load_scenario
from tests.test_recording import write_run
from viewer import readback, recording, table
from viewer.recording import AgentInfo, Recording, ViewerSinks

ROOT = Path(__file__).resolve().parents[1]
PAPER = ROOT / "scenarios" / "paper.toml"


def consensus(*args: str, cwd: Path | None = None) -> subprocess.CompletedProcess:
    env = dict(os.environ, PYTHONPATH=str(ROOT))
    return subprocess.run([sys.executable, "-m", "agent_runtime.cli", *args], capture_output=True, text=True,
                          timeout=240, env=env, cwd=cwd or ROOT)


def frames(data: bytes) -> list[tuple[int, int, int]]:
    """(offset, kind, payload length) of every message up to the end marker."""
    assert data[:4] == b"RRF2"
    out, off = [], 12
    while off + 16 <= len(data):
        kind, length = struct.unpack_from("<QQ", data, off)
        out.append((off, kind, length))
        off += 16 + length
        if kind == 0:
            break
    return out


# --------------------------------------------------------------------------- fixtures


@pytest.fixture(scope="module", params=[100, None], ids=["chunks-of-100-rows", "default-flush"])
def full(request: pytest.FixtureRequest, tmp_path_factory: pytest.TempPathFactory):
    """An undamaged recording and its table; small chunks give damage inside an agent's rows."""
    path = tmp_path_factory.mktemp("salvage") / "full.rrd"
    with pytest.MonkeyPatch.context() as mp:
        if request.param is not None:
            mp.setattr(recording, "FLUSH_ROWS", request.param)
        write_run(path, "state")
    res = readback.read_table(path)
    assert not res.damaged and res.warning is None
    assert set(res.rows_per_agent.values()) == {1001}
    return path, res


def damaged_copy(full_path: Path, name: str, data: bytes) -> Path:
    out = full_path.with_name(name)
    out.write_bytes(data)
    return out


def assert_prefix(salvaged: dict[str, np.ndarray], whole: dict[str, np.ndarray]) -> None:
    """Per (agent, channel): the salvaged rows are the first rows of the whole table, bit for bit."""
    assert tuple(salvaged) == table.COLUMNS
    for a in np.unique(salvaged["agent"]):
        for c in np.unique(salvaged["channel"][salvaged["agent"] == a]):
            s = (salvaged["agent"] == a) & (salvaged["channel"] == c)
            w = (whole["agent"] == a) & (whole["channel"] == c)
            k = int(s.sum())
            assert k <= int(w.sum())
            for col in table.COLUMNS:
                got, want = salvaged[col][s], whole[col][w][:k]
                assert np.array_equal(got, want, equal_nan=True), f"agent {a} channel {c}: {col} differs"


def assert_warning_states_rows_and_t(res: readback.ReadbackResult) -> None:
    assert res.warning is not None and str(res.path) in res.warning
    for aid, n in res.rows_per_agent.items():  # the bookkeeping matches the table
        assert n == int((res.table["agent"] == aid).sum())
    rows = [n for n in res.rows_per_agent.values() if n]
    ts = [t for t in res.t_last.values() if t is not None]
    assert ts == [float(res.table["t"][res.table["agent"] == a].max()) for a, n in res.rows_per_agent.items() if n]
    counts = f"{min(rows)}" if min(rows) == max(rows) else f"{min(rows)} to {max(rows)}"
    assert f"recovered {counts} rows per agent" in res.warning
    assert f"up to t = {min(ts):g}" in res.warning and f"{max(ts):g}" in res.warning


# --------------------------------------------------------------------------- truncation and corruption


@pytest.mark.parametrize("fraction", [0.5, 0.9])
def test_truncated_recording_salvages_a_prefix(full, fraction: float) -> None:
    path, whole = full
    data = path.read_bytes()
    cut = int(len(data) * fraction)
    res = readback.read_table(damaged_copy(path, f"cut{int(fraction * 100)}.rrd", data[:cut]))
    assert res.damaged and f"truncated at byte {cut}" in res.warning
    assert 0 < res.n_rows <= whole.n_rows
    if fraction == 0.5:
        assert res.n_rows < whole.n_rows  # half a file cannot hold every row
    assert_prefix(res.table, whole.table)
    assert_warning_states_rows_and_t(res)
    # The strict readers refuse it unless asked.
    with pytest.raises(readback.DamagedRecordingError, match="is damaged"):
        readback.read_trajectories(res.path)
    salvaged = readback.read_trajectories(res.path, salvage=True)
    for col in table.COLUMNS:
        assert np.array_equal(salvaged[col], res.table[col], equal_nan=True)


def test_more_of_the_file_salvages_at_least_as_much(full) -> None:
    path, _ = full
    data = path.read_bytes()
    counts = [readback.read_table(damaged_copy(path, f"c{k}.rrd", data[: len(data) * k // 10])).n_rows
              for k in (3, 5, 7)]
    assert counts == sorted(counts)


def _frame_at(data: bytes, byte: int) -> tuple[int, int, int]:
    return next(f for f in frames(data) if f[0] <= byte < f[0] + 16 + f[2])


@pytest.mark.parametrize("where", ["header", "payload"])
def test_garbage_in_the_middle_salvages_what_precedes_it(full, where: str) -> None:
    """64 bytes of 0xff over the header, or the start of the payload, of the message at mid-file."""
    path, whole = full
    data = path.read_bytes()
    off, kind, length = _frame_at(data, len(data) // 2)
    assert kind == 2 and length > 64  # a chunk
    start = off if where == "header" else off + 16
    bad = bytearray(data)
    bad[start:start + 64] = b"\xff" * 64
    res = readback.read_table(damaged_copy(path, f"garbage-{where}.rrd", bytes(bad)))
    assert res.damaged and f"at byte {off}" in res.warning
    assert res.damage.offset == off
    assert 0 < res.n_rows < whole.n_rows
    assert_prefix(res.table, whole.table)
    assert_warning_states_rows_and_t(res)


def test_a_cut_before_any_data_is_an_error_not_an_empty_table(full, tmp_path: Path) -> None:
    path, _ = full
    data = path.read_bytes()
    first_chunk = next(off for off, kind, _ in frames(data) if kind == 2)
    short = damaged_copy(path, "header-only.rrd", data[: first_chunk + 20])
    res = readback.read_table(short)
    assert res.damaged and res.n_rows == 0 and "no agent rows" in res.warning
    proc = consensus("export", str(short), "--csv", str(tmp_path / "x.csv"))
    assert proc.returncode == 2 and "nothing written" in proc.stderr and "Traceback" not in proc.stderr
    assert not (tmp_path / "x.csv").exists()


# --------------------------------------------------------------------------- the CLI on damaged files


def test_export_of_a_damaged_file_writes_the_prefix_and_exits_1(full, tmp_path: Path) -> None:
    path, whole = full
    data = path.read_bytes()
    cut = damaged_copy(path, "cli-cut50.rrd", data[: len(data) // 2])
    out_csv, out_pq = tmp_path / "part.csv", tmp_path / "part.parquet"
    proc = consensus("export", str(cut), "--csv", str(out_csv), "--parquet", str(out_pq))
    assert proc.returncode == readback.EXIT_DAMAGED == 1, proc.stderr
    assert "Traceback" not in proc.stderr
    lines = proc.stderr.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("warning: ") and "rows per agent" in lines[0]
    assert readback.read_table(cut).warning in lines[0]
    back = table.read_csv(out_csv)  # exact float round trip through the CSV text
    assert len(back["t"]) > 0
    assert_prefix(back, whole.table)
    import pyarrow.parquet as pq

    pqt = pq.read_table(out_pq)
    assert tuple(pqt.column_names) == table.COLUMNS
    assert_prefix({c: pqt.column(c).to_numpy() for c in table.COLUMNS}, whole.table)
    # `--help` documents the exit codes.
    assert "1: written from a damaged recording" in " ".join(consensus("export", "--help").stdout.split())


def test_export_of_a_complete_file_exits_0_without_warning(full, tmp_path: Path) -> None:
    path, whole = full
    proc = consensus("export", str(path), "--csv", str(tmp_path / "all.csv"))
    assert proc.returncode == 0 and "warning" not in proc.stderr, proc.stderr
    back = table.read_csv(tmp_path / "all.csv")
    for col in table.COLUMNS:
        assert np.array_equal(back[col], whole.table[col], equal_nan=True)


def test_plot_of_a_damaged_file_draws_and_exits_1(full, tmp_path: Path) -> None:
    pytest.importorskip("matplotlib")
    path, _ = full
    data = path.read_bytes()
    cut = damaged_copy(path, "plot-cut50.rrd", data[: len(data) // 2])
    fig = tmp_path / "fig.png"
    proc = consensus("plot", str(cut), "-o", str(fig))
    assert proc.returncode == 1 and "warning:" in proc.stderr and "Traceback" not in proc.stderr
    assert fig.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    from viewer.plot import plot_outputs

    with pytest.raises(readback.DamagedRecordingError):
        plot_outputs([cut], tmp_path / "strict.png")


# --------------------------------------------------------------------------- one-line errors


def _bad_inputs(tmp: Path) -> dict[str, Path]:
    (tmp / "folder.rrd").mkdir()
    (tmp / "notes.rrd").write_text("these are notes, not a recording\n")
    (tmp / "empty.rrd").write_bytes(b"")
    return {"missing": tmp / "missing.rrd", "directory": tmp / "folder.rrd", "text": tmp / "notes.rrd",
            "empty": tmp / "empty.rrd"}


@pytest.mark.parametrize("case", ["missing", "directory", "text", "empty"])
@pytest.mark.parametrize("command", ["export", "plot"])
def test_a_bad_recording_path_is_one_line(tmp_path: Path, case: str, command: str) -> None:
    rec = _bad_inputs(tmp_path)[case]
    args = ("export", str(rec), "--csv", str(tmp_path / "out.csv")) if command == "export" else \
        ("plot", str(rec), "-o", str(tmp_path / "out.png"))
    proc = consensus(*args)
    assert proc.returncode == 2, proc.stderr
    assert "Traceback" not in proc.stderr
    lines = proc.stderr.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("error: ") and str(rec) in lines[0]
    expected = {"missing": "no such recording", "directory": "found a directory",
                "text": "found a file starting with", "empty": "found an empty file"}[case]
    assert expected in lines[0]
    assert not (tmp_path / "out.csv").exists() and not (tmp_path / "out.png").exists()


def test_the_python_errors_keep_their_families(tmp_path: Path) -> None:
    bad = _bad_inputs(tmp_path)
    with pytest.raises(FileNotFoundError):  # and a ConsensusError
        readback.read_events(bad["missing"])
    with pytest.raises(readback.NotARecordingError):
        readback.read_table(bad["text"])


def _bad_outputs(tmp: Path) -> dict[str, Path]:
    (tmp / "a-file").write_text("x")
    (tmp / "a-folder").mkdir()
    return {"under a file": tmp / "a-file" / "out", "a folder": tmp / "a-folder"}


@pytest.mark.parametrize("case", ["under a file", "a folder"])
@pytest.mark.parametrize("option", ["--csv", "--parquet", "plot -o", "simulate --csv"])
def test_an_unwritable_output_is_one_line_and_checked_first(tmp_path: Path, case: str, option: str) -> None:
    """Checked before reading: a missing recording is not what gets reported."""
    out = _bad_outputs(tmp_path)[case]
    missing = tmp_path / "never-written.rrd"
    if option == "plot -o":
        proc = consensus("plot", str(missing), "-o", str(out))
    elif option == "simulate --csv":
        proc = consensus("simulate", str(PAPER), "--t-final", "0.1", "--csv", str(out))
    else:
        proc = consensus("export", str(missing), option, str(out))
    assert proc.returncode == 2, proc.stderr
    assert "Traceback" not in proc.stderr
    lines = proc.stderr.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("error: ") and str(out) in lines[0], proc.stderr
    assert "found a file" in lines[0] if case == "under a file" else "found a directory" in lines[0]
    assert "never-written" not in proc.stderr
    if option == "simulate --csv":
        assert "in-process reference" not in proc.stdout  # refused before simulating


@pytest.mark.parametrize("out", ["/proc/x.out", "/sys/x.out", "/proc/new-folder/x.out"])
@pytest.mark.parametrize("option", ["--csv", "--parquet", "plot -o", "simulate --csv", "screenshot -o"])
def test_an_output_where_no_file_can_be_created_is_one_line_exit_2(full, out: str, option: str) -> None:
    """Tried for real (create and remove a file), so root is refused too; a real recording, so only the output
    can be wrong (the issue: `export --csv /proc/x.csv` was a FileNotFoundError traceback)."""
    path, _ = full
    if option == "plot -o":
        proc = consensus("plot", str(path), "-o", out.replace(".out", ".png"))
    elif option == "screenshot -o":
        proc = consensus("screenshot", str(path), "-o", out.replace(".out", ".png"))
    elif option == "simulate --csv":
        proc = consensus("simulate", str(PAPER), "--t-final", "0.1", "--csv", out)
    else:
        proc = consensus("export", str(path), option, out)
    assert proc.returncode == 2, (proc.stdout, proc.stderr)
    assert "Traceback" not in proc.stderr
    lines = proc.stderr.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("error: ") and "/x." in lines[0], proc.stderr
    assert "is not writable" in lines[0] or "cannot create its folder /proc/new-folder" in lines[0], lines[0]
    assert "wrote" not in proc.stdout and "in-process reference" not in proc.stdout


def test_the_output_probe_leaves_nothing_behind_and_never_truncates(tmp_path: Path) -> None:
    from agent_runtime.system.outputs import Output, output_problems

    kept = tmp_path / "kept.csv"
    kept.write_text("precious")
    deep = tmp_path / "a" / "b" / "c.csv"
    assert output_problems([Output(kept, "--csv"), Output(deep, "--parquet"),
                            Output(tmp_path / "runs" / "r1", "--runs-dir", folder=True)]) == []
    assert sorted(p.name for p in tmp_path.iterdir()) == ["kept.csv"], "the folders it made are removed"
    assert kept.read_text() == "precious"
    assert output_problems([Output(kept, "--out", keep="pass --force to overwrite it")]) == \
        [f"--out {kept}: exists; pass --force to overwrite it"]
    (problem,) = output_problems([Output("/dev/null", "--csv")])
    assert problem == "--csv /dev/null: expected a regular file to write, found a character device"
    (problem,) = output_problems([Output(kept, "--runs-dir", folder=True)])
    assert problem == f"--runs-dir {kept}: expected a folder, found a file"


@pytest.mark.skipif(os.geteuid() == 0, reason="root may write into a read-only folder")
def test_a_read_only_folder_is_refused(tmp_path: Path) -> None:
    ro = tmp_path / "ro"
    ro.mkdir()
    ro.chmod(0o500)
    try:
        proc = consensus("export", str(tmp_path / "missing.rrd"), "--csv", str(ro / "x.csv"))
    finally:
        ro.chmod(0o700)
    assert proc.returncode == 2 and "is not writable" in proc.stderr and "Traceback" not in proc.stderr


def test_export_refuses_to_overwrite_its_input_and_to_write_one_file_twice(full, tmp_path: Path) -> None:
    path, _ = full
    before = path.read_bytes()
    proc = consensus("export", str(path), "--csv", str(path))
    assert proc.returncode == 2 and "the recording that is to be read" in proc.stderr
    assert path.read_bytes() == before
    same = tmp_path / "t.out"
    proc = consensus("export", str(path), "--csv", str(same), "--parquet", str(same))
    assert proc.returncode == 2 and "the same file as --csv" in proc.stderr and not same.exists()


def test_plot_refuses_an_unknown_image_format_before_reading(tmp_path: Path) -> None:
    pytest.importorskip("matplotlib")
    proc = consensus("plot", str(tmp_path / "missing.rrd"), "-o", str(tmp_path / "fig.txt"))
    assert proc.returncode == 2 and "expected an image file name" in proc.stderr and ".png" in proc.stderr
    assert "Traceback" not in proc.stderr


# --------------------------------------------------------------------------- one schema for simulate and export


def _record_reference(path: Path, spec, res, dyn) -> None:
    """Write the reference run the way the monitor writes a run (telemetry batches, V where sent)."""
    infos = [AgentInfo(a.id, a.name, a.plant.m, a.controller, "") for a in spec.agents]
    rec = Recording(run_id="ref", scenario_name=spec.name, agents=infos, average=spec.target(),
                    average_label=spec.target_label, sinks=ViewerSinks(save=str(path), spawn=False, connect=None,
                                                                        serve=False), strict=True)
    every = spec.telemetry_every
    for n, i in enumerate(spec.ids):
        d = dyn[i]
        with_v = d.controller != "output"  # agent._TelemetryBuffer
        for k0 in range(0, len(res.t), every):
            ks = range(k0, min(k0 + every, len(res.t)))
            V = [d.simulation_value(res.states[i][k]) for k in ks] if with_v else None
            G = [d.gain_of(res.v[k, n]) for k in ks] if with_v else None
            rec.log_steps(i, np.array([k * spec.h for k in ks]), res.y[list(ks), n], res.z[list(ks), n],
                          res.u[list(ks), n], V, G)
    rec.close()


@pytest.fixture(scope="module")
def paper_short(tmp_path_factory: pytest.TempPathFactory):
    tmp = tmp_path_factory.mktemp("paper")
    spec = load_scenario(PAPER, t_final=1.0)
    dyn = {i: d for i, (d, _) in design_network(spec).items()}
    res = simulate(spec, dyn)
    sim_csv = tmp / "simulate.csv"
    proc = consensus("simulate", str(PAPER), "--t-final", "1", "--csv", str(sim_csv))
    assert proc.returncode == 0, proc.stderr
    return tmp, spec, dyn, res, sim_csv


def test_simulate_csv_holds_the_reference_result(paper_short) -> None:
    _, spec, dyn, res, sim_csv = paper_short
    with open(sim_csv) as f:
        assert f.readline().strip() == ",".join(table.COLUMNS)
    tab = table.read_csv(sim_csv)
    assert len(tab["t"]) == len(spec.ids) * (spec.n_steps + 1) * res.y.shape[2]
    assert set(np.unique(tab["channel"])) == {1}  # 1-based
    for n, i in enumerate(spec.ids):
        rows = tab["agent"] == i
        np.testing.assert_allclose(tab["t"][rows], res.t, rtol=0, atol=1e-12)
        for name, arr in (("y", res.y), ("z", res.z), ("u", res.u)):
            np.testing.assert_array_equal(tab[name][rows], arr[:, n, 0])  # exact, through the CSV text
        np.testing.assert_array_equal(tab["e"][rows], res.y[:, n, 0] - res.target[0])
        d = dyn[i]
        np.testing.assert_array_equal(tab["V"][rows], [d.simulation_value(s) for s in res.states[i]])
        np.testing.assert_array_equal(tab["gamma_v"][rows], [d.gain_of(v) for v in res.v[:, n]])


def test_simulate_and_export_write_the_same_csv(paper_short) -> None:
    tmp, spec, dyn, res, sim_csv = paper_short
    rrd = tmp / "paper.rrd"
    _record_reference(rrd, spec, res, dyn)
    exp_csv = tmp / "export.csv"
    proc = consensus("export", str(rrd), "--csv", str(exp_csv))
    assert proc.returncode == 0, proc.stderr
    sim_lines = sim_csv.read_text().splitlines()
    exp_lines = exp_csv.read_text().splitlines()
    assert sim_lines[0] == exp_lines[0] == ",".join(table.COLUMNS)
    assert sim_lines == exp_lines  # same rows, same order, same digits


@pytest.mark.processes
@pytest.mark.timeout(240)
@pytest.mark.parametrize("scenario, controller", [("static.toml", None), ("mimo.toml", "output")],
                         ids=["static-feedback", "mimo-output-feedback"])
def test_a_real_run_exports_what_simulate_writes(tmp_path: Path, scenario: str, controller: str | None) -> None:
    """Agents as processes over Zenoh: the export of their recording is simulate's CSV, byte for byte.

    static feedback: the agents send V and gamma (agent._TelemetryBuffer); mimo
    under ctr:output: two channels, no V.
    """
    path = ROOT / "scenarios" / scenario
    extra = ("--controller", controller) if controller else ()
    rrd = tmp_path / "run.rrd"
    proc = consensus("run", str(path), *extra, "--t-final", "0.5", "--runs-dir", str(tmp_path), "--run-id",
                     "csv-schema", "--out", str(rrd), cwd=tmp_path)
    assert proc.returncode == 0, proc.stdout + proc.stderr
    exp_csv, sim_csv = tmp_path / "export.csv", tmp_path / "simulate.csv"
    assert consensus("export", str(rrd), "--csv", str(exp_csv)).returncode == 0
    assert consensus("simulate", str(path), *extra, "--t-final", "0.5", "--csv", str(sim_csv)).returncode == 0
    assert sim_csv.read_text() == exp_csv.read_text()
    tab = table.read_csv(exp_csv)
    has_v = ~np.isnan(tab["V"])
    assert has_v.all() if controller is None else not has_v.any()
    if scenario == "mimo.toml":
        assert set(np.unique(tab["channel"])) == {1, 2}
